"""Board corners seen by every camera in every frame set, and the checks that explain bad input."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from appliance.errors import CalibrationError
from appliance.tools.calibrate.board import BoardDetector

# A camera whose markers show up in fewer frames than this saw stray blobs, not the board.
STRAY_MARKER_FRACTION = 0.1
# A foreign marker id in this fraction of a camera's frames is printed there, not misread.
REPEATED_ID_FRACTION = 0.25
GRID = (8, 6)      # image cells across, down, for coverage
WRONG_BOARD_HINT = "check columns/rows/dictionary/legacy_pattern of the board definition against the print"


@dataclass
class Observations:
    """Board corners per camera and frame set.

    names: (V,) cameras; sizes: (V,) (width, height) px; sync: (F,) frame-set indices;
    uv: (V, F, M, 2) distorted pixels of the M board corners, NaN = not seen.
    frames: (V,) frames each camera delivered; marker_frames: (V,) frames with
    any marker; foreign_ids: (V,) {marker id not on the board: frames it was found in}
    (noise and oblique views misread a few ids now and then; an id found again and
    again means the print has markers the definition does not).
    """

    names: tuple[str, ...]
    sizes: list[tuple[int, int]]
    sync: np.ndarray
    uv: np.ndarray
    frames: np.ndarray
    marker_frames: np.ndarray
    foreign_ids: list[dict[int, int]] = field(default_factory=list)

    @property
    def seen(self) -> np.ndarray:
        """(V, F, M) bool: corner m of frame f seen by camera v."""
        return np.isfinite(self.uv[..., 0])

    def counts(self) -> np.ndarray:
        """(V, F) corners seen."""
        return self.seen.sum(-1)

    def subset(self, frames: np.ndarray) -> "Observations":
        """These frame sets only (an index or bool mask over F)."""
        return Observations(self.names, self.sizes, self.sync[frames], self.uv[:, frames],
                            self.frames, self.marker_frames, self.foreign_ids)


def collect(sets: Iterable[tuple[int, list]], detector: BoardDetector, names: tuple[str, ...],
            progress=None) -> Observations:
    """Detect the board in every image of `sets` ((sync_index, [image or None] * V) pairs).

    Frame sets where no camera sees a corner are not kept. progress(sync_index,
    counts (V,)) is called after each set, e.g. to print how a recording goes.
    """
    V, M = len(names), detector.n_corners
    sizes: list[tuple[int, int] | None] = [None] * V
    frames, marker_frames = np.zeros(V, int), np.zeros(V, int)
    foreign: list[dict[int, int]] = [{} for _ in range(V)]
    board_ids = set(detector.marker_ids.tolist())
    sync, uvs = [], []
    for index, images in sets:
        uv = np.full((V, M, 2), np.nan)
        for v, image in enumerate(images):
            if image is None:
                continue
            frames[v] += 1
            sizes[v] = sizes[v] or (image.shape[1], image.shape[0])
            det = detector.detect(image)
            if len(det.marker_ids):
                marker_frames[v] += 1
                for i in set(det.marker_ids.tolist()) - board_ids if board_ids else ():
                    foreign[v][i] = foreign[v].get(i, 0) + 1
            uv[v, det.ids] = det.uv
        if progress is not None:
            progress(index, np.isfinite(uv[..., 0]).sum(-1))
        if np.isfinite(uv).any():
            sync.append(index)
            uvs.append(uv)
    uv = np.stack(uvs, 1) if uvs else np.full((V, 0, M, 2), np.nan)
    sizes_out = [s or (0, 0) for s in sizes]
    return Observations(tuple(names), sizes_out, np.asarray(sync, int), uv, frames, marker_frames, foreign)


def check(obs: Observations, board_desc: str = "the board") -> list[str]:
    """Raise CalibrationError for a camera that never sees the board (saying why it
    probably did not); return warnings for lesser problems."""
    problems, warnings = [], []
    counts = obs.counts() if obs.uv.shape[1] else np.zeros((len(obs.names), 0), int)
    for v, name in enumerate(obs.names):
        corners = int(counts[v].sum()) if counts.size else 0
        counts_v = obs.foreign_ids[v] if obs.foreign_ids else {}
        foreign = sorted(counts_v, key=lambda i: -counts_v[i])
        fids = ", ".join(map(str, foreign[:8])) + (" ..." if len(foreign) > 8 else "")
        often = max(3, REPEATED_ID_FRACTION * obs.marker_frames[v])
        repeated = [i for i in foreign if counts_v[i] >= often]
        if obs.frames[v] == 0:
            problems.append(f"camera {name}: no frames at all; check its video file")
        elif corners == 0 and obs.marker_frames[v] >= max(1, STRAY_MARKER_FRACTION * obs.frames[v]):
            why = (f"markers with ids not on the board ({fids})" if foreign
                   else "markers but no board corners")
            problems.append(f"camera {name}: {why} in {obs.marker_frames[v]} of {obs.frames[v]} "
                            f"frames; {WRONG_BOARD_HINT}")
        elif corners == 0:
            problems.append(f"camera {name}: never sees {board_desc} in {obs.frames[v]} frames; "
                            f"check that the board is in its view, lit and in focus, and the "
                            f"dictionary and inverted setting (white-on-black print: inverted = true)")
        elif repeated:
            warnings.append(f"camera {name}: keeps finding marker ids not on the board "
                            f"({', '.join(map(str, repeated[:8]))}); another board in view, or "
                            f"{WRONG_BOARD_HINT}")
    if problems:
        raise CalibrationError("board not found:\n  " + "\n  ".join(problems))
    return warnings


def coverage(uv: np.ndarray, size: tuple[int, int], grid: tuple[int, int] = GRID) -> np.ndarray:
    """(rows, cols) corner counts per image cell. uv: (F, M, 2) px, NaN = unseen."""
    p = uv.reshape(-1, 2)
    p = p[np.isfinite(p[:, 0])]
    w, h = size
    ix = np.clip((p[:, 0] / max(w, 1) * grid[0]).astype(int), 0, grid[0] - 1)
    iy = np.clip((p[:, 1] / max(h, 1) * grid[1]).astype(int), 0, grid[1] - 1)
    out = np.zeros((grid[1], grid[0]), int)
    np.add.at(out, (iy, ix), 1)
    return out
