"""deploy/ and udev/: the unit passes systemd-analyze verify, install.sh parses and dry-runs, the rules lint."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).parents[1]
UNIT = REPO / "deploy" / "easyvis-appliance.service"
INSTALL = REPO / "deploy" / "install.sh"
RULES = REPO / "udev" / "99-easyvis.rules"
EXEC = "/opt/easyvis/.venv/bin/appliance"


def unit_settings(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def verify(unit_text: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """systemd-analyze verify on a copy whose ExecStart binary exists (verify insists on it)."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed (apt install systemd)")
    assert f"ExecStart={EXEC} " in unit_text
    copy = tmp_path / UNIT.name
    copy.write_text(unit_text.replace(f"ExecStart={EXEC} ", f"ExecStart={sys.executable} "))
    return subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True,
                          text=True, timeout=60)


def test_unit_verifies_without_warnings(tmp_path: Path):
    res = verify(UNIT.read_text(), tmp_path)
    assert res.returncode == 0, res.stderr
    ours = [line for line in res.stderr.splitlines() if UNIT.name in line]
    assert ours == []


def test_verify_check_catches_a_typo(tmp_path: Path):
    """The check above can fail: a misspelt key only warns, and the warning names our unit."""
    bad = UNIT.read_text().replace("WatchdogSec=", "WatchDogSec=")
    res = verify(bad, tmp_path)
    assert any(UNIT.name in line and "Unknown key 'WatchDogSec'" in line
               for line in res.stderr.splitlines()), res.stderr


def test_unit_has_the_service_contract():
    s = unit_settings(UNIT.read_text())
    assert s["Type"] == ["notify"] and s["Restart"] == ["on-failure"]
    assert s["ExecStart"] == [f"{EXEC} run --config /etc/easyvis/box.toml"]
    assert s["User"] == ["easyvis"] and s["SupplementaryGroups"] == ["video"]
    assert s["WatchdogSec"] and s["StateDirectory"] == ["easyvis"]
    for key in ("ProtectSystem", "ProtectHome", "PrivateTmp", "NoNewPrivileges"):
        assert s[key] in (["strict"], ["yes"]), key
    assert s["DevicePolicy"] == ["closed"]
    # cameras by class (a replugged one comes back under another node); of USB only the arrays'
    # trigger devices, by the names the udev rules give them
    assert s["DeviceAllow"] == ["char-video4linux rw", "/dev/easyvis/array0/trigger rw",
                                "/dev/easyvis/array1/trigger rw", "char-drm rw"]
    rules = RULES.read_text()
    for dev in ("array0/trigger", "array1/trigger"):
        assert f'SYMLINK+="easyvis/{dev}"' in rules
    assert "PrivateDevices" not in s      # it would hide the cameras


def _size(value: str) -> int:
    return int(value[:-1]) << {"K": 10, "M": 20, "G": 30}[value[-1]]


def test_unit_limits_memory_and_tasks_and_stays_exposed_little(tmp_path: Path):
    s = unit_settings(UNIT.read_text())
    high, top = _size(s["MemoryHigh"][0]), _size(s["MemoryMax"][0])
    # the soaks' resident size is 313-415 MB (docs/results.md): at least twice that before reclaim
    assert 800 << 20 <= high < top <= 2 << 30
    assert 128 <= int(s["TasksMax"][0]) <= 1024
    assert s["Environment"].count("ORT_DISABLE_TELEMETRY=1") == 1
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed (apt install systemd)")
    copy = tmp_path / UNIT.name
    copy.write_text(UNIT.read_text().replace(f"ExecStart={EXEC} ", f"ExecStart={sys.executable} "))
    res = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(copy)],
                         capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", res.stdout)
    assert m and float(m.group(1)) <= 1.6, res.stdout[-600:]


def test_install_script_parses():
    res = subprocess.run(["bash", "-n", str(INSTALL)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def getent(db: str, name: str) -> bool:
    return subprocess.run(["getent", db, name], capture_output=True).returncode == 0


def test_install_dry_run_prints_steps_and_changes_nothing(tmp_path: Path):
    prefix = tmp_path / "opt" / "easyvis"
    config = tmp_path / "box.toml"
    config.write_text("[box]\n")
    res = subprocess.run(["bash", str(INSTALL), "--dry-run", "--prefix", str(prefix),
                          "--config", str(config)], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert not prefix.exists()
    assert ("+ groupadd --system easyvis" in lines) == (not getent("group", "easyvis"))
    if not getent("passwd", "easyvis"):
        assert ("+ useradd --system --gid easyvis --groups video --home-dir /var/lib/easyvis "
                "--no-create-home --shell /usr/sbin/nologin --comment EasyVis\\ appliance easyvis") in lines
    assert f"+ install -d -m 0755 {prefix}" in lines
    assert any(line.startswith(f"+ tar -C {REPO} --exclude=./.venv ") and
               line.endswith(f"-cf - . | tar -C {prefix} --no-same-owner -xf -") for line in lines)
    assert f"+ env PYTHON=/usr/bin/python3 {prefix}/deploy/bootstrap.sh" in lines     # Debian's
    assert "+ install -d -m 0750 -o root -g easyvis /etc/easyvis" in lines
    if not Path("/etc/easyvis/box.toml").exists():
        assert f"+ install -m 0640 -o root -g easyvis {config} /etc/easyvis/box.toml" in lines
    if not Path("/etc/udev/rules.d/99-easyvis.rules").exists():
        assert f"+ install -D -m 0644 {RULES} /etc/udev/rules.d/99-easyvis.rules" in lines
    # Another prefix: the unit is rewritten to point at it.
    assert (f"+ sed 's#/opt/easyvis#{prefix}#g' {UNIT} > "
            f"/etc/systemd/system/easyvis-appliance.service") in lines
    order = ["==> service user and group:", "==> project:", "==> virtual environment:",
             "==> configuration:", "==> udev rules:", "==> systemd unit:", "==> done;"]
    at = [next(i for i, line in enumerate(lines) if line.startswith(h)) for h in order]
    assert at == sorted(at)


def test_install_refuses_an_interpreter_the_service_user_cannot_run(tmp_path: Path):
    """root's pyenv python3 gave a venv `appliance` failed in with "Permission denied" for easyvis."""
    private = tmp_path / "root-home" / ".pyenv" / "bin"
    private.mkdir(parents=True)
    (private / "python3").symlink_to(Path(sys.executable).resolve())
    os.chmod(tmp_path / "root-home", 0o700)
    prefix = tmp_path / "opt"
    env = dict(os.environ, PYTHON=str(private / "python3"))
    res = subprocess.run(["bash", str(INSTALL), "--dry-run", "--prefix", str(prefix)], env=env,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 1 and res.stdout == "", res.stdout
    assert res.stderr.startswith(f"install.sh: {private / 'python3'} is ") and \
        "which the service user easyvis cannot run" in res.stderr and \
        "PYTHON=/usr/bin/python3" in res.stderr, res.stderr
    # a venv left in the prefix from such an interpreter: refused, with the fix
    (prefix / ".venv" / "bin").mkdir(parents=True)
    (prefix / ".venv" / "bin" / "python").symlink_to(private / "python3")
    res = subprocess.run(["bash", str(INSTALL), "--dry-run", "--prefix", str(prefix)],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 1 and f"remove the venv (rm -rf {prefix}/.venv)" in res.stderr, res.stderr
    os.chmod(tmp_path / "root-home", 0o755)


def test_install_rejects_bad_options():
    res = subprocess.run(["bash", str(INSTALL), "--dryrun"], capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr.startswith("install.sh: unknown option --dryrun\n")
    res = subprocess.run(["bash", str(INSTALL), "--dry-run", "--prefix", "/"], capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr == "install.sh: refusing --prefix /\n"


RULE_TOKEN = re.compile(r'^(?P<key>[A-Z]+)(\{(?P<attr>[A-Za-z0-9_]+)\})?(?P<op>==|!=|\+=|:=|=)"(?P<value>[^"]*)"$')
MATCH_KEYS = {"ACTION", "SUBSYSTEM", "KERNEL", "KERNELS", "ATTR", "ATTRS", "ENV"}
ASSIGN_KEYS = {"GROUP", "MODE", "SYMLINK", "GOTO", "LABEL", "TAG", "RUN"}


def test_udev_rules_lint():
    """udevadm verify is not in systemd 252: check the grammar of every rule line here."""
    lines = RULES.read_text().splitlines()
    rules = [l for l in lines if l.strip() and not l.startswith("#")]
    commented = [l[1:] for l in lines if l.startswith(("#SUBSYSTEM", "#ACTION"))]
    names = []
    labels, gotos = set(), set()
    for line in rules + commented:
        for token in re.split(r",\s*", line):
            m = RULE_TOKEN.match(token)
            assert m, f"bad token {token!r} in {line!r}"
            key, op, value = m["key"], m["op"], m["value"]
            assert key in MATCH_KEYS | ASSIGN_KEYS, key
            assert (op in ("==", "!=")) == (key in MATCH_KEYS), token
            if key == "SYMLINK":
                names.append(value)
            if key == "GOTO":
                gotos.add(value)
            if key == "LABEL":
                labels.add(value)
            if key == "MODE":
                assert value == "0660"
            if key == "GROUP":
                assert value == "easyvis"
            if key == "TAG":
                assert value == "systemd"
            if key == "RUN":                  # an array's trigger back: the service may open it again
                assert value == "/usr/bin/systemctl --no-block try-restart easyvis-appliance.service"
                assert 'ACTION=="add"' in line
    assert gotos == labels == {"easyvis_end"}
    assert names and all(re.fullmatch(r"easyvis/array\d+/(cam\d+|trigger)", n) for n in names)
    assert len(names) == len(set(names))
    # Every camera naming rule keeps to capture nodes; a trigger is a whole USB device.
    assert all('ATTR{index}=="0"' in l for l in rules + commented if "SYMLINK" in l and "/cam" in l)
    assert all('ENV{DEVTYPE}=="usb_device"' in l for l in rules + commented if "/trigger" in l)
    assert "udevadm info" in RULES.read_text()
