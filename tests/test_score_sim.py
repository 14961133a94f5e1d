"""Scoring on the simulator, whose bean-drop motion is known: the real pipeline (fake array,
detect, reconstruct, track, score) on rendered clips, against the simulator's own event times
and true poses (lab/eval_scoring.py). Each session is 30 s: six beans per tool."""
import pytest

from appliance.config import load_config
from appliance.lab import eval_scoring as ev

TOLERANCE_S = 0.2
PATH_TOLERANCE = 0.03
# With the shipped models the seed-0 session's path error moves by a point or more when nothing
# but a last digit changes (follow_lead 0.499 / 0.5 / 0.501: 2.9 / 2.1 / 2.7 %; the pose graph
# rewritten for the CPU, detections equal to 1e-4 px: 3.4 %; docs/results.md, 2026-12-17), as
# one tracking decision flips and the frame sets the tool is had in change.
MODEL_PATH_TOLERANCE = 0.05


def _cfg(name: str, graspers: int = 1, oracle: bool = True):
    cfg = load_config(f"config/{name}")
    if oracle:
        cfg = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"type": "oracle"})})
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"graspers": graspers})})


def _check(r: ev.Result, tools: list[str]):
    for tool in tools:
        placed = [e for e in r.summary.events if e.kind == "placed" and e.tool == tool]
        truth = [e for e in r.truth_events if e[1] == "placed" and e[3] == tool]
        assert len(placed) == len(truth) >= 5, (tool, ev.report([r]))
    assert r.missed == [], ev.report([r])
    assert r.phantoms == [], ev.report([r])                # no phantom placement, pick-up or drop
    assert r.max_dt() <= TOLERANCE_S
    for tool, err in r.path_error().items():
        assert abs(err) <= PATH_TOLERANCE, (tool, ev.report([r]))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_tool_every_placement_counted_on_time_and_path_length_true(seed, tmp_path):
    r = ev.evaluate(_cfg("box-5cam.toml"), seed, 30.0, 15.0, tmp_path)
    _check(r, ["port0"])
    assert (tmp_path / "sessions" / f"sim-seed{seed}-1tools" / "paths.png").exists()


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_two_tools_scored_each(seed, tmp_path):
    r = ev.evaluate(_cfg("box-10cam.toml", graspers=2), seed, 30.0, 15.0, tmp_path)
    _check(r, ["port0", "port1"])
    assert [t.tool for t in r.summary.tools] == ["port0", "port1"]
    b = r.summary.bimanual
    assert b is not None and b.common_time_s > 5 and abs(sum(b.path_share) - 1) < 1e-3


@pytest.mark.slow
def test_dropouts_add_no_path_length(tmp_path):
    cfg = _cfg("box-5cam.toml")
    base = ev.evaluate(cfg, 0, 30.0, 15.0, tmp_path / "a")
    # every view dark for 0.6 s while the bean is carried to its cup (cycle 2, 12.1-12.7 s)
    dark = {f"left{i}": (12.1, 12.7) for i in range(5)}
    r = ev.evaluate(cfg, 0, 30.0, 15.0, tmp_path / "b", blank=dark)
    _check(r, ["port0"])                                    # the placement still counted
    got, was = r.summary.tools[0], base.summary.tools[0]
    # the frame sets unseen are not bridged: the path is the true path over the frame sets
    # seen (which leaves out what the tool moved in the dark), shorter than without the dropout
    assert abs(got.path_length_mm / r.truth_path_mm["port0"] - 1) <= PATH_TOLERANCE
    assert r.truth_path_mm["port0"] < base.truth_path_mm["port0"] - 10.0
    assert got.path_length_mm < was.path_length_mm - 10.0
    assert got.time_out_of_view_s > was.time_out_of_view_s + 0.5


@pytest.mark.slow
def test_the_shipped_model_session(tmp_path):
    """The shipped pose and head models at the fake array's 30 fps: five of the six beans
    (the tool is lost over the cup in the last transfer), no phantom, times and path true."""
    r = ev.evaluate(_cfg("box-5cam.toml", oracle=False), 0, 30.0, 30.0, tmp_path)
    placed = [e for e in r.summary.events if e.kind == "placed"]
    assert len(placed) >= 5 and r.phantoms == []
    assert r.max_dt() <= TOLERANCE_S
    assert abs(r.path_error()["port0"]) <= MODEL_PATH_TOLERANCE, ev.report([r])
