"""Calibration boards: reading a board definition, finding its corners, printing it.

Corner ids are OpenCV's: row-major over the (columns-1) x (rows-1) inner corners,
corner 0 one square in from the board's top-left outer corner. Object points are
in the board frame, mm: x along the columns, y down the rows, z = 0 on the board
(so +z points *into* the board, away from a camera that sees it).
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydantic import ValidationError

from appliance.config.board import Board
from appliance.errors import ConfigError
from appliance.tomlfile import read_toml

MM_PER_INCH = 25.4


def load_board(path: str | Path) -> Board:
    """A Board from our board TOML (a ``[board]`` table or top-level keys) or caliscope's charuco.toml."""
    path = Path(path)
    data = read_toml(path, ConfigError, "board file", "; write one (see appliance/config/board.py) or "
                     "use caliscope's charuco.toml")
    table = data.get("board", data.get("charuco", data))
    if "aruco_scale" in table or "square_size_override_cm" in table:
        table = _from_caliscope(table, path)
    try:
        return Board.model_validate(table)
    except ValidationError as exc:
        lines = [f"{path}: {'.'.join(map(str, e['loc'])) or 'board'}: {e['msg']}" for e in exc.errors()]
        raise ConfigError("\n".join(lines)) from None


def _from_caliscope(c: dict, path: Path) -> dict:
    """caliscope: square from square_size_override_cm, else fitted to the page size."""
    try:
        cols, rows = int(c["columns"]), int(c["rows"])
        if c.get("square_size_override_cm"):
            square = float(c["square_size_override_cm"]) * 10.0
        else:
            unit = {"inch": MM_PER_INCH, "cm": 10.0, "mm": 1.0}[c.get("units", "inch")]
            square = min(float(c["board_width"]) / cols, float(c["board_height"]) / rows) * unit
        return {"type": "charuco", "columns": cols, "rows": rows, "square_mm": square,
                "marker_mm": square * float(c.get("aruco_scale", 0.75)),
                "dictionary": c.get("dictionary", "DICT_4X4_50"),
                "inverted": bool(c.get("inverted", False))}
    except (KeyError, ValueError, TypeError) as exc:
        raise ConfigError(f"{path}: caliscope board: missing or malformed key {exc}") from None


@dataclass(frozen=True)
class Detection:
    """The board as one image shows it.

    ids: (n,) corner ids; uv: (n, 2) distorted pixels; marker_ids: (k,) every
    marker of the dictionary found (also ids not on this board: a sign of a wrong definition).
    """

    ids: np.ndarray
    uv: np.ndarray
    marker_ids: np.ndarray


class BoardDetector:
    """Finds a Board's corners in images. object_points: (M, 3) board frame, mm."""

    def __init__(self, board: Board):
        self.board = board
        cols, rows = board.columns, board.rows
        if board.type == "charuco":
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
            self._cv = cv2.aruco.CharucoBoard((cols, rows), board.square_mm, board.marker_mm, dictionary)
            self._cv.setLegacyPattern(board.legacy_pattern)
            self._detector = cv2.aruco.CharucoDetector(self._cv)
            self.object_points = np.asarray(self._cv.getChessboardCorners(), float).reshape(-1, 3)
            self.marker_ids = np.asarray(self._cv.getIds()).ravel()
        else:
            gx, gy = np.meshgrid(np.arange(1, cols), np.arange(1, rows))
            self.object_points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1) * board.square_mm
            self.marker_ids = np.zeros(0, int)

    @property
    def n_corners(self) -> int:
        return len(self.object_points)

    def detect(self, image: np.ndarray) -> Detection:
        """Corners in one image ((H, W) gray or (H, W, 3) BGR uint8)."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.board.inverted:
            gray = 255 - gray   # the detectors want black markers on white
        none = Detection(np.zeros(0, int), np.zeros((0, 2)), np.zeros(0, int))
        if self.board.type == "chessboard":
            ok, corners = cv2.findChessboardCornersSB(gray, self.board.corners_shape)
            if not ok:
                return none
            uv = corners.reshape(-1, 2).astype(float)
            return Detection(np.arange(self.n_corners), uv, none.marker_ids)
        corners, ids, _, marker_ids = self._detector.detectBoard(gray)
        markers = none.marker_ids if marker_ids is None else marker_ids.ravel().astype(int)
        if ids is None or len(ids) == 0:
            return Detection(none.ids, none.uv, markers)
        return Detection(ids.ravel().astype(int), corners.reshape(-1, 2).astype(float), markers)

    def image(self, dpi: float = 300.0, margin_mm: float = 10.0) -> np.ndarray:
        """The printable board, (H, W) uint8, at dpi pixels per inch (true scale when printed at 100%)."""
        b = self.board
        px_per_mm = dpi / MM_PER_INCH
        square_px = b.square_mm * px_per_mm
        if square_px < 20:
            raise ConfigError(f"board image: a {b.square_mm} mm square is only {square_px:.1f} px "
                              f"at {dpi} dpi; use a higher --dpi")
        margin = int(round(margin_mm * px_per_mm))
        w, h = int(round(b.columns * square_px)), int(round(b.rows * square_px))
        if b.type == "charuco":
            img = self._cv.generateImage((w, h), marginSize=0, borderBits=1)
        else:
            x = np.floor(np.arange(w) / square_px).astype(int)
            y = np.floor(np.arange(h) / square_px).astype(int)
            img = np.where((x[None, :] + y[:, None]) % 2 == 0, 0, 255).astype(np.uint8)
        img = cv2.copyMakeBorder(img, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
        if b.inverted:
            img = 255 - img
        return img

    def caption(self) -> str:
        b = self.board
        kind = (f"ChArUco {b.dictionary}, markers {b.marker_mm:g} mm" if b.type == "charuco"
                else "chessboard")
        return (f"{kind}, {b.columns} x {b.rows} squares of {b.square_mm:g} mm"
                f"{', inverted' if b.inverted else ''}. Print at 100% and measure a square.")


def write_png(path: str | Path, image: np.ndarray, dpi: float) -> None:
    """PNG with its pHYs chunk set, so printers and viewers know the true scale."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ConfigError(f"{path}: could not encode the board image")
    data = buf.tobytes()
    ppm = int(round(dpi / 0.0254))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    ihdr_end = 8 + 8 + 13 + 4   # signature, IHDR length+type, IHDR data, CRC
    Path(path).write_bytes(data[:ihdr_end] + chunk + data[ihdr_end:])
