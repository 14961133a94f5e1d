import math
import tomllib

import pytest

from appliance.errors import ConfigError
from appliance.tomlfile import dumps_toml, read_toml, write_toml


def test_written_toml_reads_back_intact_with_matrices_one_row_a_line(tmp_path):
    data = {"units": "mm", "note": 'a "quoted" [bracket], 1.0', "ok": True,
            "cameras": {"left0": {"size": [640, 480], "K": [[612.5, 0.0, 319.5], [0.0, 612.5, 239.5], [0.0, 0.0, 1.0]],
                                  "t": [-1.25e-07, 3.0, -40.0]},
                        "array0/cam 1": {"size": [320, 240], "names": ["a", "b"]}},
            "viewpoints": [{"name": "side", "eye": [150.0, -170.0, 110.0]}, {"name": "top", "eye": [0.0, 0.0, 300.0]}],
            "limits": [math.inf, -math.inf]}
    text = dumps_toml(data)
    assert tomllib.loads(text) == data
    assert "size = [640, 480]" in text and "    [612.5, 0.0, 319.5],\n" in text
    assert "limits = [inf, -inf]" in text
    path = tmp_path / "rig.toml"
    write_toml(path, data, "first line\nsecond line")
    assert path.read_text().startswith("# first line\n# second line\n")
    assert read_toml(path, ConfigError, "rig", "") == data
    assert [p.name for p in tmp_path.iterdir()] == ["rig.toml"]     # no temporary left behind


def test_a_value_toml_cannot_hold_is_refused_before_the_file_is_touched(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('units = "mm"\n')
    with pytest.raises(TypeError):
        write_toml(path, {"units": object()})
    assert path.read_text() == 'units = "mm"\n'
