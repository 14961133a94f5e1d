"""ONNX Runtime as the appliance loads it (detect/runtime.py): no telemetry, a quiet logger.

ONNX Runtime 1.32's Linux wheel keeps a telemetry device id in $HOME/.cache/Microsoft/; as the
service user (no home) it printed "Failed to persist telemetry device ID" into doctor's table."""
from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "easyvis-pose.onnx"


def _session(home: Path, code: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """A fresh interpreter with HOME=home that opens the shipped model through ``code``."""
    e = {k: v for k, v in os.environ.items() if not k.startswith(("ORT_", "EASYVIS_ORT"))}
    e.update(HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"), **(env or {}))
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env=e, capture_output=True,
                          text=True, timeout=120)


def test_the_loaded_runtime_keeps_no_telemetry_id_and_prints_nothing(tmp_path):
    plain, ours = tmp_path / "plain", tmp_path / "ours"
    plain.mkdir(), ours.mkdir()
    r = _session(plain, f"import onnxruntime as o; o.InferenceSession({str(MODEL)!r}, "
                        f"providers=['CPUExecutionProvider'])")
    assert r.returncode == 0, r.stderr
    if not any(plain.rglob("*")):
        pytest.skip("this ONNX Runtime keeps no telemetry id under $HOME: nothing to turn off")
    r = _session(ours, "from pathlib import Path; from appliance.detect.onnx_model import make_session; "
                       f"make_session(Path({str(MODEL)!r}), ['CPUExecutionProvider'], 1, False)")
    assert r.returncode == 0, r.stderr
    assert list(ours.rglob("*")) == [] and "telemetry" not in r.stderr.lower(), r.stderr
    assert r.stderr == ""


def test_the_log_level_is_asked_for_by_name(monkeypatch, caplog):
    from appliance.detect.runtime import LOG_ENV, log_severity

    monkeypatch.delenv(LOG_ENV, raising=False)
    assert log_severity() == 3                         # errors only
    for name, level in (("verbose", 0), ("INFO", 1), ("warning", 2), ("fatal", 4)):
        monkeypatch.setenv(LOG_ENV, name)
        assert log_severity() == level
    monkeypatch.setenv(LOG_ENV, "loud")
    with caplog.at_level(logging.WARNING):
        assert log_severity() == 3
    assert "EASYVIS_ORT_LOG='loud': not one of verbose, info, warning, error, fatal" in caplog.text
