"""The skeleton: one vocabulary for classes and keypoints, shared by the model, the
reconstruction, the datasets and the simulator.

A grasper has four keypoints in this order (the pose model's outputs, the dataset's
labels, the reconstruction's (K, 3) arrays): the two jaw tips, the wrist (the jaws'
pivot) and a point on the shaft axis. A bean fills all four slots with its centre.
The jaws are symmetric, so a horizontal flip swaps slots 0 and 1 (``FLIP_IDX``).
"""
from __future__ import annotations

CLASSES = ("grasper", "bean")
GRASPER, BEAN = 0, 1

KEYPOINTS = ("jaw_a", "jaw_b", "wrist", "shaft")
JAW_A, JAW_B, WRIST, SHAFT = range(4)
JAWS = (JAW_A, JAW_B)
FLIP_IDX = (JAW_B, JAW_A, WRIST, SHAFT)

# The head model (detect/head.py) outputs three of them, in its own order: its heatmap n
# is skeleton slot HEAD_SLOTS[n].
HEAD_KEYPOINTS = ("wrist", "jaw_a", "jaw_b")
HEAD_SLOTS = tuple(KEYPOINTS.index(k) for k in HEAD_KEYPOINTS)

# The paper's coloured labelling band on the shaft is no class of its own: in a labelling tool
# it is a mask (or polygon) with this label, the dataset's marker mask (lab/labels_io.py).
MARKER = "marker"
