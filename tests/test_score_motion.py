"""Motion metrics of a tool tip path (score/motion.py) on paths whose answers are known."""
import numpy as np

from appliance.score import motion

FPS = 30.0


def _path(seconds, velocity_mm_s=(50.0, 0.0, 0.0), fps=FPS):
    t = np.arange(int(round(seconds * fps)) + 1) / fps
    return t, t[:, None] * np.asarray(velocity_mm_s)


def test_a_straight_line_is_its_length():
    t, p = _path(3.0)
    segs = motion.segments(t, p)
    assert abs(motion.path_length(segs) - 150.0) < 0.5
    assert len(segs) == 1 and abs(segs[0].speed_mm_s[5:-5].mean() - 50.0) < 0.5


def test_a_tool_out_of_view_adds_no_path():
    # 4 s along x at 50 mm/s; unseen from 1.5 to 2.5 s: the 50 mm it moved then are not counted,
    # and the two seen pieces are not joined across the gap
    t, p = _path(4.0)
    p[(t > 1.5) & (t < 2.5)] = np.nan
    segs = motion.segments(t, p, max_gap_s=0.25)
    assert len(segs) == 2
    seen_mm = 50.0 * (t[t <= 1.5][-1] + (4.0 - t[t >= 2.5][0]))
    assert abs(motion.path_length(segs) - seen_mm) < 1.0


def test_frame_sets_further_apart_than_max_gap_are_a_gap():
    t, p = _path(2.0)
    keep = (t < 0.8) | (t > 1.3)          # no sample at all in between (frame sets not processed)
    segs = motion.segments(t[keep], p[keep], max_gap_s=0.25)
    assert len(segs) == 2
    assert motion.path_length(segs) < 100.0 - 0.5 * 50.0 + 1.0


def test_a_jump_between_two_tools_is_cut_not_joined():
    t, p = _path(2.0)
    p[t >= 1.0] += (80.0, 0.0, 0.0)        # the track passed to the other tool, 80 mm away
    segs = motion.segments(t, p, max_speed_mm_s=1000.0)
    assert len(segs) == 2
    assert abs(motion.path_length(segs) - 100.0) < 4.0


def test_noise_at_rest_adds_little_path_once_low_passed():
    rng = np.random.default_rng(0)
    t = np.arange(300) / FPS                 # 10 s still, 0.3 mm noise per axis
    p = rng.normal(0, 0.3, (300, 3))
    raw = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    filtered = motion.path_length(motion.segments(t, p, cutoff_hz=6.0))
    assert raw > 100 and filtered < 0.5 * raw


def test_a_minimum_jerk_movement_has_normalised_jerk_720():
    fps, T, L = 200.0, 1.0, 100.0
    t = np.arange(int(T * fps) + 1) / fps
    tau = t / T
    x = L * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)
    # still before and after, so the derivatives at the movement's ends are the movement's
    pad = np.arange(1, 41) / fps
    tt = np.concatenate([-pad[::-1], t, T + pad])
    xx = np.concatenate([np.zeros(40), x, np.full(40, L)])
    p = np.stack([xx, np.zeros_like(xx), np.zeros_like(xx)], axis=1)
    seg = motion.segments(tt, p, cutoff_hz=80.0)[0]
    dj = motion.normalised_jerk(seg, 0.0, T)
    assert abs(dj - 720.0) / 720.0 < 0.05
    # a movement with a stop half way is less smooth
    x2 = np.where(tau < 0.5, 0.5 * L * (10 * (2 * tau) ** 3 - 15 * (2 * tau) ** 4 + 6 * (2 * tau) ** 5),
                  0.5 * L + 0.5 * L * (10 * (2 * tau - 1) ** 3 - 15 * (2 * tau - 1) ** 4 + 6 * (2 * tau - 1) ** 5))
    p2 = p.copy()
    p2[40:40 + len(t), 0] = x2
    assert motion.normalised_jerk(motion.segments(tt, p2, cutoff_hz=80.0)[0], 0.0, T) > 2 * dj


def test_idle_time_counts_slow_spells_only_when_long_enough():
    t = np.arange(181) / FPS                # 2 s still, 2 s at 50 mm/s, 0.3 s still, 1.7 s moving
    v = np.where((t < 2.0) | ((t >= 4.0) & (t < 4.3)), 0.0, 50.0)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] / FPS)])
    p = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    idle = motion.idle_time(motion.segments(t, p), speed_mm_s=10.0, min_s=0.5)
    assert 1.7 < idle < 2.2


def test_working_volume_is_the_box_around_the_path():
    t = np.arange(4) / FPS * 10
    p = np.array([[0, 0, 0], [100, 0, 0], [100, 50, 0], [100, 50, 20.0]])
    segs = motion.segments(np.repeat(t, 1), p, max_gap_s=10.0, cutoff_hz=1e3, dt_s=t[1])
    assert abs(motion.working_volume(segs) - 100 * 50 * 20 / 1000) < 1.0


def test_two_tools_moving_together_correlate():
    t = np.arange(301) / FPS
    speed = 40 + 30 * np.sin(2 * np.pi * 0.5 * t)
    x = np.concatenate([[0.0], np.cumsum(speed[:-1] / FPS)])
    a = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    b = a[:, [1, 0, 2]] + 30.0             # the same speeds along y
    m = motion.bimanual(motion.segments(t, a), motion.segments(t, b), 1 / FPS, 10.0)
    assert m.speed_correlation > 0.95
    assert abs(m.path_share[0] - 0.5) < 0.01 and abs(m.path_difference_mm) < 1.0
    assert m.simultaneous_motion_s > 9.0
