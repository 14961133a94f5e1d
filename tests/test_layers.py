"""The import direction of the paper's flow (pyproject's [tool.importlinter]), checked by import-linter."""
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(config: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT), "--config", str(config), "--no-cache"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_stages_import_downward_only_and_drivers_stand_alone():
    r = _lint(REPO / "pyproject.toml")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "appliance: stages import downward only KEPT" in r.stdout
    assert "drivers know nothing of the appliance KEPT" in r.stdout


def test_an_upward_import_breaks_the_contract(tmp_path):
    # the same contract upside down must break: the checker reads the real import graph
    text = (REPO / "pyproject.toml").read_text()
    start, end = text.index('layers = [\n  "cli",'), text.index("]", text.index('layers = [\n  "cli",'))
    layers = text[start + len("layers = [\n"):end].strip().rstrip(",").split(",\n")
    flipped = text[:start] + "layers = [\n" + ",\n".join(reversed(layers)) + ",\n" + text[end:]
    cfg = tmp_path / "pyproject.toml"
    cfg.write_text(flipped)
    r = _lint(cfg)
    assert r.returncode == 1, r.stdout
    assert "appliance: stages import downward only BROKEN" in r.stdout
    assert " -> " in r.stdout           # the offending import chain is named
