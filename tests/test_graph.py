"""The pose export rewritten for the CPU (detect/graph.py): the same detections as the export, and a
graph it does not know, or a rewrite that came out wrong, left as exported."""
from __future__ import annotations

import numpy as np
import pytest

from appliance.detect import graph
from appliance.detect.model import Detector
from test_detect import ANCHORS, POSE_META, _dataset_frames, fixed_output_model, real_model  # noqa: F401


@pytest.fixture(scope="module")
def pair(real_model):
    model = real_model
    return (Detector(model, threads=2, cpu_graph=False), Detector(model, threads=2, narrow_calls=2),
            Detector(model, threads=2, window_hw=(256, 320)))


def _same(a, b, atol=1e-3):
    assert [d.cls for d in a] == [d.cls for d in b]
    for x, y in zip(a, b):
        assert abs(x.score - y.score) < 1e-5
        np.testing.assert_allclose(x.box, y.box, atol=atol)
        np.testing.assert_allclose(x.keypoints, y.keypoints, atol=atol)
        np.testing.assert_allclose(x.kpt_conf, y.kpt_conf, atol=1e-5)


def test_the_rewritten_graph_finds_what_the_export_finds(pair):
    export, cpu, _ = pair
    assert export.raw_head is None and export.graph == "the export's"
    assert cpu.raw_head == graph.RawHead(16, 2, 4)
    assert cpu.graph == "rewritten for the CPU (split convolutions, raw head), checked"
    _, frames = _dataset_frames("S4", 5)
    a, b = export.detect(frames), cpu.detect(frames)
    assert sum(len(v) for v in a) >= 5          # the frames show graspers and beans
    for x, y in zip(a, b):
        _same(x, y)
    # the windows (native pixels, another input size on the same graph) and the narrow session
    centres = [(v, 320.0, 240.0) for v in range(5)]
    for (x0, y0, x), (u0, v0, y) in zip(export.detect_windows(frames, centres),
                                        cpu.detect_windows(frames, centres)):
        assert (x0, y0) == (u0, v0)
        _same(x, y)
    assert cpu._narrow is not None
    for x, y in zip(export.detect(frames[:1]), cpu.detect(frames[:1])):
        _same(x, y)


def test_windows_of_another_size_decode_on_their_own_anchor_grid(pair):
    export, _, wide = pair
    _, frames = _dataset_frames("S4", 3)
    ref = Detector(export.path, threads=2, window_hw=(256, 320), cpu_graph=False)
    centres = [(v, 300.0, 250.0) for v in range(3)]
    for (_, _, x), (_, _, y) in zip(ref.detect_windows(frames, centres), wide.detect_windows(frames, centres)):
        _same(x, y)
    assert graph.anchors(256, 320)[0].shape == (32 * 40 + 16 * 20 + 8 * 10, 2)


def test_the_rewrite_leaves_no_split_and_no_softmax(real_model):
    import onnx

    data, head = graph.rewrite(real_model, 2, 4)
    model = onnx.load_from_string(data)
    ops = [n.op_type for n in model.graph.node]
    assert "Split" not in ops and "Softmax" not in ops
    assert [o.name for o in model.graph.output] == [graph.RAW_OUTPUT] and head.channels == 78
    assert {p.key: p.value for p in model.metadata_props}["kpt_shape"] == "[4, 3]"   # still readable


def test_a_graph_it_does_not_know_runs_as_exported(tmp_path, caplog):
    path = fixed_output_model(tmp_path / "fixed.onnx", ANCHORS, POSE_META)
    with caplog.at_level("INFO", "appliance.detect.model"):
        det = Detector(path)
    why = "not a YOLOv8-Pose head: the output is not the Concat of boxes, scores and keypoints"
    assert det.raw_head is None and det.graph == f"the export's ({why})"
    assert f"{path}: the export's graph runs as it is: {why}" in caplog.text


def test_the_check_refuses_a_decode_that_differs(real_model):
    """What the load-time check stands on: a wrong anchor grid or a changed tensor is refused."""
    import onnxruntime as ort

    data, head = graph.rewrite(real_model, 2, 4)
    export = ort.InferenceSession(str(real_model), providers=["CPUExecutionProvider"])
    lean = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).random((1, 3, 192, 256), dtype=np.float32)
    out, raw = export.run(None, {"images": x})[0], lean.run(None, {"images": x})[0]
    assert head.check(out, raw, (192, 256)) is None
    assert head.check(out, raw, (160, 288)) == "1008 anchors at (160, 288): not the levels (8, 16, 32)"
    bent = raw.copy()
    bent[0, 3, 500] += 4.0                          # one bin of one anchor's bottom side
    assert head.check(out, bent, (192, 256)).startswith("decoded outputs differ from the export's by ")
    assert graph.RawHead(8, 2, 4).check(out, raw, (192, 256)) == (
        "raw output (1, 78, 1008) does not match the export's (1, 18, 1008)")


def test_a_rewrite_that_breaks_leaves_the_export_running(real_model, monkeypatch, tmp_path):
    """A graph the rewrite mis-reads (here: an error inside it) costs the speed, never the model."""
    def broken(g):
        raise IndexError("list index out of range")

    _empty_cache(monkeypatch, tmp_path)
    monkeypatch.setattr(graph, "_split_convs", broken)
    det = Detector(real_model)
    assert det.raw_head is None
    assert det.graph == "the export's (the rewrite failed: IndexError: list index out of range)"
    _, frames = _dataset_frames("S4", 1)
    assert det.detect(frames)[0]                                 # and it still finds what it sees


def _empty_cache(monkeypatch, tmp_path):
    monkeypatch.delenv("CACHE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path / "cache" / "easyvis" / "graphs"


def test_the_rewrite_is_cached_and_later_loads_take_it_without_onnx(real_model, tmp_path):
    """The first load rewrites and keeps the graph under the export's hash; the next process takes
    it from there, checked, without importing onnx (its 20 MB)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    env.pop("CACHE_DIRECTORY", None)
    code = ("import sys; from appliance.detect.model import Detector; "
            f"d = Detector({str(real_model)!r}); print(d.graph, '|', 'onnx' in sys.modules)")
    run = lambda: subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,  # noqa: E731
                                 text=True, timeout=120).stdout.strip()
    rewritten = "rewritten for the CPU (split convolutions, raw head), checked"
    assert run() == f"{rewritten} | True"
    assert [f.name.split("-")[0] for f in (tmp_path / "cache" / "easyvis" / "graphs").iterdir()] == ["easyvis"]
    assert run() == f"{rewritten} | False"


@pytest.mark.parametrize("bad", ["garbage", "the export"])
def test_a_cached_graph_that_is_not_the_rewrite_is_made_again(real_model, monkeypatch, tmp_path, bad):
    cache = _empty_cache(monkeypatch, tmp_path)
    Detector(real_model)
    (cached,) = cache.iterdir()
    good = cached.read_bytes()
    cached.write_bytes(b"not onnx" if bad == "garbage" else real_model.read_bytes())
    det = Detector(real_model)
    assert det.graph == "rewritten for the CPU (split convolutions, raw head), checked"
    assert cached.read_bytes() == good


def test_the_cache_keeps_the_newest_rewrites_of_a_model_name(real_model, monkeypatch, tmp_path):
    import os

    cache = _empty_cache(monkeypatch, tmp_path)
    cache.mkdir(parents=True)
    for i in range(4):           # rewrites of four earlier exports of this name, oldest first
        old = cache / f"{real_model.stem}-{i:016x}.onnx"
        old.write_bytes(b"old")
        os.utime(old, (1000 + i, 1000 + i))
    other = cache / f"{real_model.stem}-n-0000000000000000.onnx"    # another model whose name starts so
    other.write_bytes(b"other")
    Detector(real_model)
    names = sorted(f.name for f in cache.iterdir())
    assert len(names) == 4 and other.name in names              # another model's are not touched
    assert f"{real_model.stem}-{2:016x}.onnx" in names and f"{real_model.stem}-{3:016x}.onnx" in names
    assert f"{real_model.stem}-{0:016x}.onnx" not in names and f"{real_model.stem}-{1:016x}.onnx" not in names
