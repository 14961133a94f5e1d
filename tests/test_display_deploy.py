"""deploy/easyvis-display.service: it verifies, it is sandboxed at least as tightly as the
appliance's unit, and install.sh installs it."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).parents[1]
UNIT = REPO / "deploy" / "easyvis-display.service"
APPLIANCE_UNIT = REPO / "deploy" / "easyvis-appliance.service"
EXEC = "/opt/easyvis/.venv/bin/appliance"


def settings(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def copy_that_verifies(tmp_path: Path) -> Path:
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed (apt install systemd)")
    text = UNIT.read_text()
    assert f"ExecStart={EXEC} " in text
    copy = tmp_path / UNIT.name
    copy.write_text(text.replace(f"ExecStart={EXEC} ", f"ExecStart={sys.executable} "))
    return copy


def test_display_unit_verifies_without_warnings(tmp_path):
    res = subprocess.run(["systemd-analyze", "verify", str(copy_that_verifies(tmp_path))],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert [line for line in res.stderr.splitlines() if UNIT.name in line] == []


def test_display_unit_is_sandboxed(tmp_path):
    s = settings(UNIT.read_text())
    assert s["Type"] == ["notify"] and s["Restart"] == ["on-failure"] and s["WatchdogSec"]
    assert s["ExecStart"] == [f"{EXEC} display --config /etc/easyvis/box.toml"]
    assert s["User"] == ["easyvis"] and "SupplementaryGroups" not in s        # no cameras, no video group
    ours, theirs = set(s), set(settings(APPLIANCE_UNIT.read_text()))
    hardening = {k for k in theirs if k.startswith(("Protect", "Restrict", "Private", "NoNew", "Capability",
                                                   "SystemCall", "Lock", "RemoveIPC", "DevicePolicy"))}
    assert hardening - ours == set(), "the display's unit drops sandboxing the appliance's has"
    assert s["PrivateDevices"] == ["yes"] and s["MemoryDenyWriteExecute"] == ["yes"]
    res = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(copy_that_verifies(tmp_path))],
                         capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", res.stdout)
    assert m and float(m.group(1)) <= 2.0, res.stdout[-400:]


def test_install_dry_run_installs_the_display_unit(tmp_path):
    prefix = tmp_path / "opt" / "easyvis"
    res = subprocess.run(["bash", str(REPO / "deploy" / "install.sh"), "--dry-run", "--prefix", str(prefix),
                          "--config", str(REPO / "config" / "box-5cam.toml")],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    assert (f"+ sed 's#/opt/easyvis#{prefix}#g' {UNIT} > /etc/systemd/system/easyvis-display.service"
            in res.stdout.splitlines())
