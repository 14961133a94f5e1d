"""docs/config.md is what the config models generate, and every key says what it does."""
from appliance.cli import main
from appliance.config.docs import COMMAND, DOCS, fields, render, sections


def test_docs_config_md_is_current():
    assert DOCS.is_file(), f"{DOCS} is missing; run `{COMMAND}`"
    assert DOCS.read_text() == render(), (
        f"{DOCS} is stale: a config field was added or changed without regenerating it; "
        f"run `{COMMAND}` (or `make config-docs`) and commit the result")


def test_every_field_has_a_description():
    missing = [key for key, field in fields() if not (field.description or "").strip()]
    assert not missing, f"config fields without a Field(description=...): {', '.join(missing)}"


def test_every_section_has_its_table_in_model_order():
    text = render()
    heads = [s.heading for s in sections()]
    assert heads[:3] == ["Top level", "`[source]`", "`[source.fake]`"]
    for nested in ("`[[source.v4l2.cameras]]`", "`[[source.v4l2.arrays]]`", "`[calibration.board]`",
                   "`[[render.viewpoints]]`", "`[detector]`", "`[pipeline]`"):
        assert f"## {nested}\n" in text, nested
    pos = [text.index(f"## {h}\n") for h in heads]
    assert pos == sorted(pos)
    viewpoints = text.split("## `[[render.viewpoints]]`")[1].split("\n## ")[0]
    assert "| `name` | str | required |" in viewpoints
    assert "| `fov_deg` | float, > 5, < 170 | `60.0` |" in viewpoints
    fake = text.split("## `[source.fake]`")[1].split("\n## ")[0]
    assert '| `replay` | "bounce" or "wrap" | `"bounce"` |' in fake


def test_check_names_the_file_and_the_fix(tmp_path, capsys):
    page = tmp_path / "config.md"
    assert main(["config", "docs", "--check", "--out", str(page)]) == 1
    assert f"{page} does not exist" in capsys.readouterr().err
    assert main(["config", "docs", "--out", str(page)]) == 0
    assert page.read_text() == render()
    assert main(["config", "docs", "--check", "--out", str(page)]) == 0
    page.write_text(page.read_text().replace("| `fps` |", "| `fps_typo` |", 1))
    assert main(["config", "docs", "--check", "--out", str(page)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"appliance: error: {page} is stale")
    assert f"run `{COMMAND} --out {page}`" in err
