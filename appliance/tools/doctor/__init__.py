"""`appliance doctor`: checks a box end to end and says, per check, what to fix.

Every check gives ``pass``, ``warn`` or ``fail`` (``skip`` when a check it
needs failed first: it changes nothing), a one-line detail and a one-line fix.
Exit code: 0 all pass, 1 some warning, 2 some failure. The checks follow the
data: cameras -> frames -> exposure -> sync -> calibration -> model -> EGL ->
Zenoh (session, displays, security) -> disk, so the three ways a box goes dark
stay apart:

- no cameras:               ``cameras`` fails ("no cameras found");
- cameras but no frames:    ``cameras`` passes, ``frames`` fails;
- frames but a bad rig:     the camera lines pass, a ``calibration*`` line fails.

``diagnose(cfg)`` returns the checks; the command prints them as a table or,
with ``--json``, as a list of ``{check, status, detail, fix, data}``.
"""
from __future__ import annotations


from appliance.config import ApplianceConfig
from appliance.tools.doctor.calibration import SampleDetections, _bpe, _calibration, _ports
from appliance.tools.doctor.cameras import _cameras, _capture, _exposure, _frames, _sync
from appliance.tools.doctor.checks import (BLACK, BPE_FAIL_PX, BPE_SETS, BPE_WARN_PX, DISK_FAIL_BYTES, DISK_WARN_BYTES,
                     DISPLAY_WAIT_S, EXIT_CODES, FAIL, PASS, RATE_FAIL, RATE_WARN, SATURATED, SKIP,
                     SPEED_RUNS, WARN, Capture, Check)
from appliance.tools.doctor.model import _model
from appliance.tools.doctor.system import _disk, _egl, _security, _zenoh, recording_dir

__all__ = ["BLACK", "BPE_FAIL_PX", "BPE_SETS", "BPE_WARN_PX", "DISK_FAIL_BYTES", "DISK_WARN_BYTES",
           "DISPLAY_WAIT_S", "EXIT_CODES", "FAIL", "PASS", "RATE_FAIL", "RATE_WARN", "SATURATED", "SKIP",
           "SPEED_RUNS", "WARN", "Capture", "Check", "diagnose", "exit_code", "format_table",
           "recording_dir", "summary"]


def exit_code(checks: list[Check]) -> int:
    return max((EXIT_CODES[c.status] for c in checks), default=0)


# ---------------------------------------------------------------- the whole run

def _crashed(name: str, exc: Exception) -> Check:
    return Check(name, FAIL, f"the check itself failed: {type(exc).__name__}: {exc}",
                 "report this with the output of `appliance doctor --json`")


def _guard(name: str, fn, *args):
    """Run one check; a check that crashes is a failure of that line, not a traceback."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - the doctor must finish its report
        return _crashed(name, exc)


def diagnose(cfg: ApplianceConfig, frames: int = 30, source=None, clip=None) -> list[Check]:
    """Every check, in order. source/clip: use these instead of building them from cfg (tests)."""
    try:
        checks, source, clip = _cameras(cfg, source, clip, frames)
    except Exception as exc:  # noqa: BLE001
        checks, source = [_crashed("cameras", exc)], None
    cap = _guard("frames", _capture, source, frames) if source is not None else None
    if isinstance(cap, Capture):
        checks.append(_guard("frames", _frames, cap))
        if cap.stamps:
            checks += [_guard("exposure", _exposure, cap), _guard("sync", _sync, cap, cfg)]
        else:
            checks += [Check("exposure", SKIP, "no frames"), Check("sync", SKIP, "no frames")]
    else:
        checks += [cap] if isinstance(cap, Check) else []
        cap = None
        why = "no cameras" if source is None else "no frames"
        checks += [Check(n, SKIP, why) for n in ("frames", "exposure", "sync")
                   if not any(c.name == n for c in checks)]
    infos = cap.cameras if cap else []
    try:
        cal, rig = _calibration(cfg, infos, cap)
    except Exception as exc:  # noqa: BLE001
        cal, rig = [_crashed("calibration", exc)], None
    try:
        model, stage, note = _model(cfg, clip, cap, rig)
    except Exception as exc:  # noqa: BLE001
        model, stage, note = [_crashed("model", exc)], None, "the model check failed"
    detections = SampleDetections(stage, cap)
    checks += cal + [_guard("calibration.bpe", _bpe, cfg, rig, stage, note, cap, detections),
                     _guard("calibration.ports", _ports, cfg, rig, stage, cap, detections)] + model
    checks.append(_guard("egl", _egl))
    zen = _guard("zenoh", _zenoh, cfg)
    checks += zen if isinstance(zen, list) else [zen]
    checks.append(_guard("zenoh.security", _security, cfg))
    checks.append(_guard("disk", _disk))
    return checks


# ---------------------------------------------------------------- output

def format_table(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks) + 2
    lines = [f"{'CHECK':<{width}}{'STATUS':<8}DETAIL"]
    for c in checks:
        status = c.status if c.status in (PASS, SKIP) else c.status.upper()
        lines.append(f"{c.name:<{width}}{status:<8}{c.detail}")
        if c.fix and c.status in (WARN, FAIL):
            lines.append(f"{'':<{width + 8}}fix: {c.fix}")
    return "\n".join(lines)


def summary(checks: list[Check], seconds: float) -> str:
    counts = {s: sum(c.status == s for c in checks) for s in (PASS, WARN, FAIL, SKIP)}
    parts = [f"{counts[s]} {s}" for s in (PASS, WARN, FAIL, SKIP) if counts[s] or s == PASS]
    verdict = {0: "all good", 1: "works, with warnings", 2: "needs fixing"}[exit_code(checks)]
    return f"doctor: {', '.join(parts)} in {seconds:.1f} s: {verdict}"
