"""Appliance configuration: pydantic models split by domain, loaded from TOML.

``load_config(path)`` raises ConfigError naming the file, the key path and what
is allowed, e.g. ``box.toml: detector.providers.0: Input should be
'TensorrtExecutionProvider', 'CUDAExecutionProvider' or 'CPUExecutionProvider'``.
Relative paths in a config are relative to the config file's folder.
"""
from __future__ import annotations

from pathlib import Path

from pydantic import Field, ValidationError

from appliance.errors import ConfigError
from appliance.tomlfile import read_toml
from appliance.config.base import Strict
from appliance.config.cameras import Calibration, FakeSource, ReplaySource, Sim, Source, UsbArray, V4L2Camera, V4L2Source
from appliance.config.models import Detector, Pipeline, Reconstruct, Render, Viewpoint, Zenoh
from appliance.config.background import Background
from appliance.config.score import Cup, Score
from appliance.config.display import Display

REPO = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = REPO / "config" / "box-5cam.toml"


class ApplianceConfig(Strict):
    box: str = Field("box0", description=(
        "the box's name, the second part of every Zenoh key (`<prefix>/<box>/...`): one per box in a room"))
    source: Source = Field(Source(), description="the camera source, chosen by source.type")
    sim: Sim = Field(Sim(), description=(
        "the simulated box trainer: the fake source's cameras, and the rig when no calibration file is set"))
    calibration: Calibration = Field(Calibration(), description=(
        "the rig (cameras' intrinsics and poses) and the board it is calibrated with"))
    detector: Detector = Field(Detector(), description=(
        "the pose model, the head model and the guided detect stage"))
    reconstruct: Reconstruct = Field(Reconstruct(), description=(
        "triangulation across the views, the jaw fit, the trocar ports and tracking"))
    render: Render = Field(Render(), description="the novel views rendered and published")
    zenoh: Zenoh = Field(Zenoh(), description="the Zenoh session the views, poses and stats go out on")
    pipeline: Pipeline = Field(Pipeline(), description="the loop's budget, waits and statistics")
    background: Background = Field(Background(), description=(
        "`appliance background capture`: the box reconstructed from its own views into the mesh "
        "render.background names"))
    score: Score = Field(Score(), description=(
        "training sessions: the task's cups, the rules of its events, the motion metrics (docs/scoring.md)"))
    display: Display = Field(Display(), description=(
        "the operating-room display (appliance display): where its page is served, who may move the viewpoint"))

    def resolve(self, path: str) -> Path:
        """A path from the config, relative to the config file's folder (or the repo)."""
        p = Path(path)
        if p.is_absolute():
            return p
        base = Path(getattr(self, "_base_dir", REPO))
        cand = base / p
        return cand if cand.exists() or not (REPO / p).exists() else REPO / p


def _fmt_loc(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


def load_config(path: str | Path | None = None) -> ApplianceConfig:
    path = Path(path) if path else DEFAULT_CONFIG
    data = read_toml(path, ConfigError, "config file", f" (the default is {DEFAULT_CONFIG})")
    return parse_config(data, path)


def parse_config(data: dict, path: str | Path = "<config>") -> ApplianceConfig:
    try:
        cfg = ApplianceConfig.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                parent = err["loc"][:-1]
                allowed = _allowed_keys(parent)
                msg = f"unknown key; allowed here: {', '.join(allowed)}"
            lines.append(f"{path}: {_fmt_loc(err['loc'])}: {msg}")
        raise ConfigError("\n".join(lines)) from None
    object.__setattr__(cfg, "_base_dir", str(Path(path).resolve().parent) if Path(path).exists() else str(REPO))
    return cfg


def _allowed_keys(loc: tuple) -> list[str]:
    model: type[Strict] | None = ApplianceConfig
    for part in loc:
        if isinstance(part, int) or model is None:
            continue
        field = model.model_fields.get(part)
        if field is None:
            return []
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        model = next((a for a in (ann, *args) if isinstance(a, type) and issubclass(a, Strict)), None)
    return sorted(model.model_fields) if model else []


__all__ = ["ApplianceConfig", "load_config", "parse_config", "DEFAULT_CONFIG", "REPO",
           "Calibration", "FakeSource", "ReplaySource", "Sim", "Source", "UsbArray",
           "V4L2Camera", "V4L2Source", "Detector", "Pipeline", "Reconstruct", "Render",
           "Viewpoint", "Zenoh", "Display"]
