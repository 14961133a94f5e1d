"""Reconstruction -> wire messages (appliance/schema.py)."""
from __future__ import annotations

import numpy as np

from appliance.reconstruct.reconstructor import Reconstruction
from appliance.publish.schema import BeanPose, PoseMessage, ToolPose


def _vec(x) -> list[float] | None:
    x = np.asarray(x, float)
    return [round(float(v), 3) for v in x] if np.isfinite(x).all() else None


def _num(x) -> float | None:
    return round(float(x), 3) if np.isfinite(x) else None


def pose_message(box: str, fs, rec: Reconstruction, cameras: list[str]) -> PoseMessage:
    tools = [ToolPose(track_id=t.track_id, keypoints_mm=[_vec(k) for k in t.keypoints_mm],
                      views_used=[[cameras[v] for v in np.nonzero(u)[0]] for u in t.used],
                      bpe_px=[_num(b) for b in t.bpe_px], shaft_direction=_vec(t.shaft_dir),
                      jaw_angle_deg=_num(t.jaw_angle_deg), held=t.held,
                      port_mm=_vec(t.port_mm)) for t in rec.tools]
    beans = [BeanPose(track_id=b.track_id, position_mm=_vec(b.position_mm) or [],
                      views_used=[cameras[v] for v in np.nonzero(b.used)[0]], bpe_px=_num(b.bpe_px))
             for b in rec.beans]
    return PoseMessage(box=box, seq=fs.sequence, capture_ns=fs.capture_ns, tools=tools, beans=beans,
                       bpe_px=_num(rec.bpe_px))
