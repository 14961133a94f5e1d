"""appliance bench chaos (appliance/lab/chaos.py): the chaos soak as a command."""
from __future__ import annotations

import json

import pytest

from appliance.cli import main
from appliance.lab.chaos import summary


def test_bad_arguments_are_one_line(capsys):
    assert main(["bench", "chaos", "--faults", "view_gone,meteor"]) == 2
    assert "--faults view_gone,meteor: the kinds are view_gone, array_gone, bad_control" in capsys.readouterr().err
    assert main(["bench", "chaos", "--minutes", "0"]) == 2
    assert main(["bench", "chaos", "--minutes", "1", "-c", "nope.toml"]) == 2
    assert "--config nope.toml: no such file" in capsys.readouterr().err


@pytest.mark.slow
def test_a_short_soak_on_the_oracle(tmp_path, capsys):
    out = tmp_path / "chaos.json"
    rc = main(["bench", "chaos", "--duration", "50", "--oracle", "--faults", "view_gone,bad_control",
               "--json", str(out)])
    report = json.loads(out.read_text())
    assert rc == 0, report
    assert report["crashed"] is None and report["exit_code_on_sigterm"] == 0
    assert sum(report["faults"].values()) >= 1 and set(report["faults"]) <= {"view_gone", "bad_control"}
    assert report["stderr"]["tracebacks"] == 0
    assert report["rss_mb"]["max"] < 768                      # the unit's MemoryHigh
    rss = report["rss_mb"]
    assert rss["every_minute"][0] == rss["first"] and min(rss["every_minute"]) >= rss["min"]
    assert summary(report).startswith("chaos soak, ")
