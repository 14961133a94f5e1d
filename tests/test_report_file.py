"""--out of the bench and eval commands: checked before the run, its folder made, errors that
name the path (appliance/report_file.py)."""
import json

import pytest

from appliance import report_file
from appliance.cli import main
from appliance.errors import ApplianceError


def test_prepare_makes_the_folder_and_leaves_no_file_behind(tmp_path):
    out = tmp_path / "new" / "deeper" / "r.json"
    assert report_file.prepare(out) == out
    assert out.parent.is_dir() and not out.exists()
    report_file.write(out, json.dumps({"a": 1}))
    assert json.loads(out.read_text()) == {"a": 1}
    assert report_file.prepare(out) == out and json.loads(out.read_text()) == {"a": 1}   # kept until written
    assert report_file.prepare(None) is None and report_file.prepare("") is None


def test_prepare_refuses_a_folder_and_a_path_under_a_file(tmp_path):
    with pytest.raises(ApplianceError, match=rf"--out {tmp_path}: is a folder; name a file, e.g. {tmp_path}/report.json"):
        report_file.prepare(tmp_path)
    f = tmp_path / "plain.txt"
    f.write_text("x")
    with pytest.raises(ApplianceError, match=rf"--out {f}/r.json: cannot write the report there \(.+\); "
                                             "name a file in a writable folder"):
        report_file.prepare(f / "r.json")


@pytest.mark.parametrize("cmd", [["eval", "detector", "--data", "nowhere"], ["bench", "pipeline", "--duration", "1"],
                                 ["eval", "reconstruction", "--frames", "1"]])
def test_a_bad_out_stops_the_command_before_it_runs(tmp_path, capsys, cmd):
    f = tmp_path / "plain.txt"
    f.write_text("x")
    assert main(cmd + ["--out", str(f / "r.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"appliance: error: --out {f}/r.json: cannot write the report there")
    assert "Traceback" not in err


def test_snapshot_writes_the_contact_sheet_and_refuses_a_name_it_cannot(tmp_path, capsys):
    import cv2

    out = tmp_path / "sheets" / "box.png"
    assert main(["snapshot", "--out", str(out), "--scale", "0.25"]) == 0
    sheet = cv2.imread(str(out))
    assert sheet.shape == (120, 800, 3) and sheet.std() > 5        # 5 views of 640x480 side by side
    assert main(["snapshot", "--out", str(tmp_path / "box.txt")]) == 2
    assert capsys.readouterr().err == f"appliance: error: --out {tmp_path / 'box.txt'}: name a .png or .jpg file for the contact sheet\n"
    f = tmp_path / "plain.txt"
    f.write_text("x")
    assert main(["snapshot", "--out", str(f / "box.png")]) == 2
    assert capsys.readouterr().err.startswith(f"appliance: error: --out {f}/box.png: cannot write the contact sheet there")
    assert main(["snapshot", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == (f"appliance: error: --out {tmp_path}: is a folder; name a file, "
                                       f"e.g. {tmp_path / 'snapshot.png'}\n")
