"""The head model following a tool alone (detect/follow.py): crops where the tool is expected,
the ones read again, and the wrists that are still the tool."""
from __future__ import annotations

import dataclasses

import numpy as np

from appliance.detect import follow
from appliance.skeleton import GRASPER, WRIST

FRAME = np.zeros((480, 640, 3), np.uint8)


def test_a_crop_per_followed_tool_and_view_at_its_wrist_and_shaft():
    axes = [np.array([[[100.0, 200.0], [150.0, 260.0]], [[300.0, 50.0], [320.0, 90.0]]])]
    out = follow.placed([FRAME, None], [(0, 0), (0, 1)], axes)     # view 1 has no frame
    assert len(out[0]) == 1 and out[1] == []
    d = out[0][0]
    assert d.cls == GRASPER and d.keypoints.tolist() == [[100, 200]] * 3 + [[150, 260]]
    assert d.box.tolist() == [60, 160, 140, 240]


def test_only_crops_whose_wrist_moved_beyond_settle_are_read_again():
    axes = [np.array([[[100.0, 200.0], [150.0, 260.0]]])] * 3
    dets = follow.placed([FRAME], [(0, 0), (1, 0), (2, 0)], axes)
    starts = [[d.keypoints[WRIST].copy() for d in dets[0]]]
    moved = [dataclasses.replace(d, keypoints=d.keypoints + (dx, 0)) for d, dx in zip(dets[0], (0.0, 5.9, 6.1))]
    assert follow.moved([moved], starts, 6.0) == [[2]]


def test_a_wrist_far_off_unsure_or_off_the_image_is_not_the_tool():
    axes = [np.array([[[100.0, 200.0], [150.0, 260.0]]])] * 3 + [np.array([[[30.0, 200.0], [80.0, 260.0]]])]
    dets = follow.placed([FRAME], [(t, 0) for t in range(4)], axes)[0]
    starts = [[d.keypoints[WRIST].copy() for d in dets]]
    found = [dataclasses.replace(dets[0], keypoints=dets[0].keypoints + (20, 0), head_peak=0.5),  # kept
             dataclasses.replace(dets[1], keypoints=dets[1].keypoints + (90, 0), head_peak=0.5),  # too far
             dataclasses.replace(dets[2], head_peak=0.1),                                         # unsure
             dataclasses.replace(dets[3], keypoints=dets[3].keypoints - (40, 0), head_peak=0.5)]  # x < 0
    kept = follow.kept([FRAME], [found], starts, reach_px=80.0, min_peak=0.15)[0]
    assert len(kept) == 1
    k = kept[0]
    assert k.keypoints[WRIST].tolist() == [120.0, 200.0] and k.kpt_conf.tolist() == [0.9, 0.9, 0.9, 0.0]
    assert k.box.tolist() == [112.0, 192.0, 128.0, 208.0]       # around the wrist and jaw tips only
