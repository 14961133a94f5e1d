"""Background capture: the box reconstructed from the array's own views (``appliance background capture``)."""
from __future__ import annotations

from pydantic import Field, model_validator

from appliance.config.base import Strict


class Background(Strict):
    """How ``appliance background capture`` reconstructs the box into the mesh ``render.background``
    names: a plane sweep over the calibrated views, refined per pixel, fused into one textured mesh."""

    frames: int = Field(5, ge=1, le=200, description=(
        "frame sets taken, spread over `spacing_s`; per view the median of the frames in which "
        "no tool covers a pixel, so a tool that moves uncovers the box behind it"))
    spacing_s: float = Field(0.4, ge=0, le=60, description=(
        "seconds between the frame sets taken (0: consecutive)"))
    tool_margin_px: int = Field(12, ge=0, le=200, description=(
        "a detected grasper's box, and the band along its shaft to the image's edge, grown by "
        "this many pixels before it is masked out"))
    depth_min_mm: float = Field(40.0, gt=0, description=(
        "nearest surface the sweep looks for, along a camera's axis"))
    depth_max_mm: float = Field(500.0, gt=0, description=(
        "farthest surface the sweep looks for; the box's far corner seen from the farthest camera"))
    sources: int = Field(4, ge=1, le=20, description=(
        "each view's depth is found from this many other views, the nearest ones (a trocar "
        "array's other four)"))
    planes: int = Field(128, ge=8, le=1024, description=(
        "depth planes of the coarse sweep (at half resolution, evenly in inverse depth); 128 step "
        "about 2 px over 40-500 mm at a 50 mm baseline, which the refinement then closes"))
    window_px: int = Field(11, ge=3, le=41, description=(
        "side of the square window the views are compared over (zero-mean normalised cross-"
        "correlation), at full resolution; the coarse sweep uses half of it"))
    refine_iterations: int = Field(6, ge=0, le=12, description=(
        "refinement steps at full resolution after the sweep, each halving the step; 6, where the "
        "simulated box's depth error stops falling (docs/results.md)"))
    min_score: float = Field(0.6, ge=-1, le=1, description=(
        "a pixel whose best correlation with the other views is below this gets no depth "
        "(textureless walls, glare, what only one view sees)"))
    min_texture: float = Field(0.002, ge=0, description=(
        "a pixel whose window's grey-level standard deviation (0-1 scale) is below this gets no "
        "depth: a flat wall matches at any depth"))
    consistent_views: int = Field(1, ge=1, le=9, description=(
        "a depth is kept where at least this many other views' depth maps agree with it "
        "(within `consistency`); the kept depth is their mean"))
    consistency: float = Field(0.01, gt=0, lt=0.5, description=(
        "two views' depths agree within this fraction of the depth (0.01: 1 mm at 100 mm)"))
    min_patch_px: int = Field(200, ge=0, description=(
        "after fusion, a patch of depth smaller than this many pixels in its view is dropped: "
        "views agree on it by chance"))
    max_hole_px: int = Field(400, ge=0, description=(
        "after fusion, a hole in a view's depth up to this many pixels is filled from its rim "
        "(a pixel that failed to match by chance, a speck of glare); larger ones stay open"))
    fill_unmatched: bool = Field(True, description=(
        "what no two views agree on (a flat wall, a cup's plain side) still gets a surface, "
        "guessed from around it and set back behind what was measured, with its own view's "
        "colours; false: it stays open"))
    fill_push: float = Field(0.03, ge=0, lt=0.5, description=(
        "how far behind, as a fraction of its depth, a guessed surface is set: a measured surface "
        "of another view in the same place is drawn in front of it"))
    grid_px: int = Field(2, ge=1, le=16, description=(
        "mesh vertex spacing in each view's image; the texture keeps the full resolution"))
    max_jump: float = Field(0.05, gt=0, lt=1, description=(
        "a mesh cell whose corners' depths differ by more than this fraction is a depth "
        "discontinuity (a cup's rim over the floor) and left open"))

    refresh_nice: int = Field(19, ge=0, le=19, description=(
        "niceness of the process that reconstructs a background asked of the running daemon "
        "(`appliance background refresh`); 19, the lowest priority: the loop keeps its rate and "
        "the reconstruction takes the CPU it leaves"))
    refresh_timeout_s: float = Field(600.0, gt=0, le=3600, description=(
        "a capture asked of the running daemon that has not been drawn within this long is "
        "stopped and reported failed; the previous background stays"))

    @model_validator(mode="after")
    def _range(self) -> "Background":
        if self.depth_max_mm <= self.depth_min_mm:
            raise ValueError(f"depth_max_mm ({self.depth_max_mm}) must be greater than "
                             f"depth_min_mm ({self.depth_min_mm})")
        return self
