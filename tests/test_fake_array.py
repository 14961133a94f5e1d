"""The fake trocar array: rate, clock offsets, jitter, drops, hardware-synced mode."""
import time

import cv2
import numpy as np
import pytest

from drivers.fake import FakeTrocarArray
from drivers.source import CameraSource, SourceError

CAMS = ("c0", "c1", "c2")


def _clip(n=4):
    out = []
    for i in range(n):
        views = []
        for v in range(len(CAMS)):
            img = np.full((48, 64, 3), 10 * i + v, np.uint8)
            views.append(cv2.imencode(".png", img)[1].tobytes())
        out.append(views)
    return out


def test_protocol_and_replay_order():
    src = FakeTrocarArray(CAMS, _clip(), fps=200)
    assert isinstance(src, CameraSource)
    src.open()
    sets = [src.read() for _ in range(6)]
    src.close()
    assert [s.sequence for s in sets] == list(range(6))
    # frame n shows clip frame n % 4, views in camera order, decoded intact
    assert [int(s.frames[1].image[0, 0, 0]) for s in sets] == [1, 11, 21, 31, 1, 11]
    assert all(s.skew_ns == (0, 0, 0) for s in sets)


def test_rate_is_kept():
    src = FakeTrocarArray(CAMS, _clip(), fps=50)
    src.open()
    t0 = time.monotonic()
    for _ in range(15):
        src.read()
    dt = time.monotonic() - t0
    src.close()
    assert 14 / 50 * 0.9 < dt < 14 / 50 * 1.6


def test_offsets_and_jitter_show_as_skew():
    off = {"c0": 0, "c1": 4_000_000, "c2": -3_000_000}
    src = FakeTrocarArray(CAMS, _clip(), fps=500, synced=False, clock_offset_ns=off, jitter_ns=100_000, seed=1)
    src.open()
    skews = np.array([src.read().skew_ns for _ in range(50)])
    med = np.median(skews, axis=0) / 1e6
    np.testing.assert_allclose(med, [0.0, 4.0, -3.0], atol=0.2)
    assert skews.std(axis=0).max() > 50_000  # jitter is there


def test_drops_are_missing_views_not_held():
    src = FakeTrocarArray(CAMS, _clip(), fps=1000, drop_rate=0.3, seed=2)
    src.open()
    sets = [src.read() for _ in range(200)]
    missing = sum(len(s.missing) for s in sets)
    assert 0.2 * 600 < missing < 0.4 * 600
    assert len(sets) == 200  # every set delivered, with holes
    src.stalled = {"c2"}
    s = src.read()
    assert s.missing == ("c2",) or "c2" in s.missing


def test_read_before_open_and_empty_clip():
    with pytest.raises(SourceError, match="fake array: the clip is empty"):
        FakeTrocarArray(CAMS, [])
    with pytest.raises(SourceError, match=r"read\(\) before open\(\)"):
        FakeTrocarArray(CAMS, _clip()).read()


def test_frames_stay_encoded_until_used_and_bad_bytes_refuse_one_view():
    clip = _clip(2)
    clip[1][2] = b"\xff\xd8 not a jpeg"
    src = FakeTrocarArray(CAMS, clip, fps=200)
    src.open()
    a, b = src.read(), src.read()
    src.close()
    assert not any(f.decoded for f in a.frames)          # a stale set costs no decode
    ims = a.images()
    assert all(f.decoded for f in a.frames)
    assert [int(im[0, 0, 0]) for im in ims] == [0, 1, 2]
    assert a.images()[0] is ims[0]                        # decoded once
    ims = b.images()
    assert ims[2] is None and int(ims[1][0, 0, 0]) == 11
    assert "JPEG" in repr(b.frames[0]) and b.frames[0].camera == "c0"


def test_bounce_plays_the_clip_forward_and_back():
    """replay = "bounce": clip frames 0 1 2 3 2 1 0 1 ..., so a tool never jumps from the clip's
    last frame to its first; the oracle maps frame sets to truth through the same clip_frame."""
    from drivers.fake import clip_frame

    src = FakeTrocarArray(CAMS, _clip(), fps=200, bounce=True)
    src.open()
    shown = [int(src.read().frames[0].image[0, 0, 0]) // 10 for _ in range(9)]
    src.close()
    assert shown == [0, 1, 2, 3, 2, 1, 0, 1, 2]
    assert [clip_frame(s, 4, True) for s in range(9)] == shown
    assert [clip_frame(s, 4) for s in range(6)] == [0, 1, 2, 3, 0, 1]
    assert [clip_frame(s, 1, True) for s in range(3)] == [0, 0, 0]
