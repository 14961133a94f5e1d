"""The calibration board: a ChArUco board (or a plain chessboard) as printed.

columns x rows count *squares* (OpenCV's CharucoBoard size), so a board has
(columns - 1) x (rows - 1) inner corners. Sizes are the printed sizes in mm:
measure a square on the print and put that here, or the whole rig's scale is off.
"""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from appliance.config.base import Strict

# The predefined ArUco dictionaries of OpenCV (cv2.aruco.DICT_*).
DICTIONARIES = tuple(
    [f"DICT_{b}X{b}_{n}" for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)]
    + ["DICT_ARUCO_ORIGINAL", "DICT_ARUCO_MIP_36h12", "DICT_APRILTAG_16h5",
       "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10", "DICT_APRILTAG_36h11"])


class Board(Strict):
    """A printed calibration board (square and marker sizes in mm)."""

    type: Literal["charuco", "chessboard"] = Field("charuco", description=(
        "charuco: chessboard squares with ArUco markers, found even when partly hidden; "
        "chessboard: plain squares, all corners in view"))
    columns: int = Field(5, ge=2, le=100, description=(
        "squares across (x), as printed (OpenCV's CharucoBoard size)"))
    rows: int = Field(7, ge=2, le=100, description="squares down (y)")
    square_mm: float = Field(12.0, gt=0, description=(
        "a square's side as printed, mm: measure the print, or the whole rig's scale is off"))
    marker_mm: float = Field(9.0, ge=0, description=(
        "an ArUco marker's side as printed, mm, under square_mm; ChArUco only"))
    dictionary: Literal[DICTIONARIES] = Field("DICT_4X4_1000", description=(  # type: ignore[valid-type]
        "the ArUco dictionary the markers are from (OpenCV's `cv2.aruco.DICT_*`); ChArUco only"))
    inverted: bool = Field(False, description=(
        "printed white-on-black: the images are inverted before detecting"))
    legacy_pattern: bool = Field(False, description=(
        "a board from OpenCV < 4.6 or calib.io with an even row count (the older marker layout)"))

    @model_validator(mode="after")
    def _check(self) -> "Board":
        if self.type == "charuco":
            if not 0 < self.marker_mm < self.square_mm:
                raise ValueError(f"marker_mm must be > 0 and < square_mm ({self.square_mm}), "
                                 f"got {self.marker_mm}")
            if self.columns * self.rows < 4 or min(self.columns, self.rows) < 2:
                raise ValueError("a ChArUco board needs at least 2 x 2 squares")
        elif min(self.columns, self.rows) < 3:
            raise ValueError("a chessboard needs at least 3 x 3 squares (2 x 2 inner corners)")
        return self

    @property
    def corners_shape(self) -> tuple[int, int]:
        """(columns - 1, rows - 1): inner corners across and down."""
        return self.columns - 1, self.rows - 1

    @property
    def n_corners(self) -> int:
        return (self.columns - 1) * (self.rows - 1)

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the squared area in mm."""
        return self.columns * self.square_mm, self.rows * self.square_mm
