"""Scoring a training session: the cups of the bean-drop task and the rules that turn poses
into task events and motion metrics (appliance/score/, docs/scoring.md).

Every threshold here is ours, not a published one: docs/scoring.md says which definitions the
literature gives and which it leaves open.
"""
from __future__ import annotations

from pydantic import Field

from appliance.config.base import Strict


class Cup(Strict):
    """One cup of the bean-drop task, standing on the box floor."""

    center_mm: tuple[float, float, float] = Field(..., description=(
        "the centre of the cup's bottom [x, y, z], mm, rig frame (the simulated box's cups are "
        "at [55, 30, 0] and [-55, 35, 0])"))
    radius_mm: float = Field(18.0, gt=0, le=200, description=(
        "the cup's outer radius, mm: a bean lying within it (seen from above) is in the cup"))
    height_mm: float = Field(22.0, gt=0, le=200, description="the cup's height, mm (its rim)")


class Score(Strict):
    """Sessions: task events (bean picked up, dropped, placed in a cup) and motion metrics."""

    cups: list[Cup] = Field([], description=(
        "the task's cups; empty: beans are picked up and dropped, never placed"))
    grip_mm: float = Field(12.0, gt=0, le=50, description=(
        "a bean whose centre is this near the jaws (the segment from the wrist to the tips' "
        "midpoint) is between them: half a jaw's length and half a bean"))
    grip_gap_mm: float = Field(8.0, gt=0, le=50, description=(
        "jaw tips this close together are closed on a bean (a bean is about 5 mm across)"))
    open_gap_mm: float = Field(10.0, gt=0, le=60, description=(
        "a held bean is let go when the jaw tips open beyond this (above grip_gap_mm, so jitter "
        "in the tips does not let go and grip again)"))
    lift_mm: float = Field(5.0, gt=0, le=50, description=(
        "a gripped bean has been picked up once it has moved this far from where it lay, "
        "still between the jaws"))
    release_mm: float = Field(15.0, gt=0, le=100, description=(
        "a held bean seen this far from the jaws' midpoint has left them (slipped), "
        "even with the jaws closed"))
    fall_radius_mm: float = Field(40.0, gt=0, le=300, description=(
        "a bean that comes to rest within this (horizontally) of where one was let go is that "
        "bean, if it was not lying there before"))
    rest_mm: float = Field(2.0, gt=0, le=20, description=(
        "a bean that stays within this of one place for rest_s is at rest"))
    rest_s: float = Field(0.2, gt=0, le=5, description="how long a bean must stay put to be at rest, s")
    rest_max_z_mm: float = Field(15.0, gt=0, le=300, description=(
        "a bean higher than this above z = 0 is not lying anywhere: still falling, held, or a "
        "misplaced detection (a bean lies at 2.5 mm on the floor, 3.5 mm in a cup)"))
    settle_s: float = Field(1.0, gt=0, le=10, description=(
        "a bean let go and not seen at rest within this is decided by where it was let go: "
        "over a cup, placed (hidden by the cup's wall); elsewhere, dropped out of view, s"))
    rim_margin_mm: float = Field(4.0, ge=0, le=50, description=(
        "a bean let go this far outside a cup's radius still falls in it (half a bean)"))
    idle_speed_mm_s: float = Field(10.0, gt=0, le=1000, description=(
        "a tool tip slower than this is idle (no published threshold; PerkTutor counts motion "
        "above 50 mm/s)"))
    idle_min_s: float = Field(0.5, ge=0, le=60, description=(
        "idle only counts in spells at least this long, s"))
    lowpass_hz: float = Field(3.0, gt=0, le=100, description=(
        "zero-phase low-pass (Butterworth, 2nd order, forward and back) on the tip paths before "
        "path length, speed and jerk: voluntary hand motion is almost all below 2 Hz (Riviere "
        "1997), the tips' frame-to-frame noise is not; docs/results.md has 3 against 6 Hz. "
        "Clipped below half the frame rate"))
    max_gap_s: float = Field(0.25, gt=0, le=10, description=(
        "samples of a tool further apart than this are a gap: no path length across it"))
    max_speed_mm_s: float = Field(1000.0, gt=0, description=(
        "a tip that moved faster than this from one frame set to the next jumped (two tools' "
        "tracks crossed, or a phantom): the path is cut there, not joined"))
    min_tool_s: float = Field(1.0, ge=0, le=60, description=(
        "a tool seen for less than this in all, with no task event, is left out of the score "
        "(a track the tracker started and dropped, two tools crossing), s"))
    publish_interval_s: float = Field(1.0, gt=0, le=60, description=(
        "how often the running score goes out on <p>/<box>/session while a session runs, s"))
    max_duration_s: float = Field(1800.0, gt=0, description=(
        "a session still running after this stops itself and writes its summary, s"))
    state_dir: str = Field("", description=(
        "where session summaries are written (a folder per session under sessions/); empty: "
        "$STATE_DIRECTORY (the unit's StateDirectory=) or ~/.local/share/easyvis"))
