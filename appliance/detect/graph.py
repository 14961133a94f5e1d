"""The pose export's graph rewritten at load for ONNX Runtime's CPU kernels: the same detections, less work.

An Ultralytics YOLOv8-Pose export spends about a tenth of a CPU call outside its convolutions in
two places that this module takes out (profile and timings: docs/results.md, issue 23):

- **split_convs**: each C2f block ends its first convolution in a ``Split``. ONNX Runtime's
  blocked-channel (NCHWc) kernels have no Split, so the tensor leaves that layout and comes back
  (two reorders) eight times a call. One convolution per part, each with its own SiLU, computes
  the same numbers and stays in the layout.
- **raw_head**: the graph ends before the head's decode (the DFL softmax over every anchor, the
  anchor grid, the keypoint scaling) and returns one ``(B, 4R + nc + 3K, A)`` tensor: box
  distributions over R bins, the class scores (sigmoid-ed, as the export), raw keypoints.
  ``RawHead.decode`` does the rest in numpy for the few anchors over the confidence threshold.

``rewrite`` returns the new graph's bytes; the caller checks it against the export on one probe
batch (``RawHead.check``) before it uses it, so a head this does not know keeps the export.
"""
from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from appliance.cache import cache_dir
from appliance.detect.onnx_model import make_session

log = logging.getLogger("appliance.detect.model")

RAW_OUTPUT = "easyvis_raw"
LEVELS = (8, 16, 32)     # YOLOv8's P3-P5 strides (the check catches an export with other levels)


class NotRewritable(Exception):
    """The export is not the graph this module knows; the message says what differs."""


@dataclass(frozen=True)
class RawHead:
    """The raw head's layout: ``reg_max`` bins a box side, ``nc`` classes, ``nk`` keypoints."""

    reg_max: int
    nc: int
    nk: int

    @property
    def channels(self) -> int:
        return 4 * self.reg_max + self.nc + 3 * self.nk

    def decode(self, raw: np.ndarray, idx: np.ndarray, input_hw: tuple[int, int]) -> np.ndarray:
        """The export's columns for anchors ``idx``: raw (C', A) of one image -> (N, 4 + nc + 3K) float64,
        cx cy w h and keypoints in input px, as the export's ``output0[:, :, idx].T``."""
        r, nc, nk = self.reg_max, self.nc, self.nk
        xy, stride = anchors(*input_hw)
        a, s = xy[idx], stride[idx]                                    # (N, 2), (N,)
        cols = raw[:, idx].astype(np.float64)                          # (C', N)
        dist = cols[:4 * r].reshape(4, r, -1)
        p = np.exp(dist - dist.max(1, keepdims=True))
        ltrb = (p * np.arange(r)[None, :, None]).sum(1) / p.sum(1)     # (4, N) in strides
        out = np.empty((idx.size, 4 + nc + 3 * nk))
        x0, y0 = a[:, 0] - ltrb[0], a[:, 1] - ltrb[1]
        x1, y1 = a[:, 0] + ltrb[2], a[:, 1] + ltrb[3]
        out[:, 0], out[:, 1] = (x0 + x1) / 2 * s, (y0 + y1) / 2 * s
        out[:, 2], out[:, 3] = (x1 - x0) * s, (y1 - y0) * s
        out[:, 4:4 + nc] = cols[4 * r:4 * r + nc].T
        k = cols[4 * r + nc:].reshape(nk, 3, -1)
        kp = out[:, 4 + nc:].reshape(-1, nk, 3)
        # Ultralytics' kpts_decode: (2 raw + anchor - 0.5) * stride, the anchor at the cell's centre
        kp[..., 0] = ((k[:, 0] * 2 + a[None, :, 0] - 0.5) * s).T
        kp[..., 1] = ((k[:, 1] * 2 + a[None, :, 1] - 0.5) * s).T
        kp[..., 2] = (1 / (1 + np.exp(-k[:, 2]))).T
        return out

    def check(self, export_out: np.ndarray, raw: np.ndarray, input_hw: tuple[int, int],
              tol_px: float = 1e-2) -> str | None:
        """Why the raw graph's decode differs from the export's output on the same batch, or None.

        export_out (B, 4 + nc + 3K, A) and raw (B, C', A) from one input; every anchor compared."""
        if raw.shape[1] != self.channels or raw.shape[2] != export_out.shape[2]:
            return f"raw output {raw.shape} does not match the export's {export_out.shape}"
        if sum((input_hw[0] // s) * (input_hw[1] // s) for s in LEVELS) != raw.shape[2]:
            return f"{raw.shape[2]} anchors at {input_hw}: not the levels {LEVELS}"
        for b in range(raw.shape[0]):
            ours = self.decode(raw[b], np.arange(raw.shape[2]), input_hw)
            diff = float(np.abs(ours - export_out[b].T).max())
            if not diff <= tol_px:
                return f"decoded outputs differ from the export's by {diff:.3g} (tolerance {tol_px})"
        return None


@lru_cache(maxsize=8)
def anchors(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Anchor centres (A, 2) in strides of their level and the stride (A,) of each, level after level,
    row-major within a level: the export's anchor order for an (h, w) input."""
    xy, st = [], []
    for s in LEVELS:
        gy, gx = np.meshgrid(np.arange(h // s) + 0.5, np.arange(w // s) + 0.5, indexing="ij")
        xy.append(np.stack([gx.ravel(), gy.ravel()], 1))
        st.append(np.full(gx.size, float(s)))
    return np.concatenate(xy), np.concatenate(st)


def rewrite(path: Path, nc: int, nk: int) -> tuple[bytes, RawHead]:
    """The export at ``path`` with both rewrites, as bytes for an InferenceSession, and its head layout.

    Raises NotRewritable (the reason) for a graph that is not a YOLOv8-Pose export's."""
    import onnx

    model = onnx.load(str(path))
    g = model.graph
    if len(g.output) != 1:
        raise NotRewritable(f"{len(g.output)} outputs, the export has one")
    _split_convs(g)
    reg_max = _raw_head(g, nc, nk)
    _prune(g)
    model.metadata_props.add(key="easyvis_graph", value="cpu: split_convs, raw_head")
    return model.SerializeToString(), RawHead(reg_max, nc, nk)


def _index(g):
    prod = {o: n for n in g.node for o in n.output}
    cons: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            cons.setdefault(i, []).append(n)
    return prod, cons


def _split_convs(g) -> int:
    """Conv -> Sigmoid -> Mul (SiLU) -> Split on channels becomes one Conv -> SiLU per part."""
    from onnx import helper, numpy_helper

    init = {t.name: t for t in g.initializer}
    prod, cons = _index(g)
    replace: dict[int, list] = {}
    drop: set[int] = set()
    for n in g.node:
        if n.op_type != "Split" or len(n.input) < 2 or n.input[1] not in init:
            continue
        if next((a.i for a in n.attribute if a.name == "axis"), 0) != 1:
            continue
        mul = prod.get(n.input[0])
        conv = prod.get(mul.input[0]) if mul is not None and mul.op_type == "Mul" else None
        sig = prod.get(mul.input[1]) if conv is not None else None
        if (conv is None or sig is None or conv.op_type != "Conv" or sig.op_type != "Sigmoid"
                or sig.input[0] != conv.output[0] or len(conv.input) != 3 or conv.input[1] not in init
                or conv.input[2] not in init or len(cons[mul.output[0]]) != 1
                or len(cons[conv.output[0]]) != 2 or len(cons[sig.output[0]]) != 1):
            continue
        w = numpy_helper.to_array(init[conv.input[1]])
        b = numpy_helper.to_array(init[conv.input[2]])
        sizes = [int(x) for x in numpy_helper.to_array(init[n.input[1]])]
        if sum(sizes) != w.shape[0] or len(sizes) != len(n.output):
            continue
        parts, start = [], 0
        for k, (size, out) in enumerate(zip(sizes, n.output)):
            wn, bn = f"{conv.input[1]}.part{k}", f"{conv.input[2]}.part{k}"
            g.initializer.extend([numpy_helper.from_array(w[start:start + size].copy(), wn),
                                  numpy_helper.from_array(b[start:start + size].copy(), bn)])
            c, s = f"{conv.output[0]}.part{k}", f"{sig.output[0]}.part{k}"
            part = helper.make_node("Conv", [conv.input[0], wn, bn], [c], name=f"{conv.name}.part{k}")
            part.attribute.extend(conv.attribute)
            parts += [part, helper.make_node("Sigmoid", [c], [s], name=f"{sig.name}.part{k}"),
                      helper.make_node("Mul", [c, s], [out], name=f"{mul.name}.part{k}")]
            start += size
        replace[id(n)] = parts
        drop |= {id(conv), id(sig), id(mul)}
    nodes = [m for n in g.node if id(n) not in drop for m in replace.get(id(n), [n])]
    del g.node[:]
    g.node.extend(nodes)
    return len(replace)


def _level_concat(name: str, prod) -> str:
    """Walk back along first inputs from ``name`` to the Concat of the head's levels (a Concat of
    Reshapes of Convs): the tensor before any decode."""
    seen = 0
    while name in prod and seen < 32:
        n = prod[name]
        if n.op_type == "Concat" and all(i in prod and prod[i].op_type == "Reshape"
                                         and prod[i].input[0] in prod
                                         and prod[prod[i].input[0]].op_type == "Conv" for i in n.input):
            return n.output[0]
        name, seen = n.input[0], seen + 1
    raise NotRewritable(f"no concatenation of the head's levels behind {name!r}")


def _raw_head(g, nc: int, nk: int) -> int:
    """Make the graph's one output the head's tensors before their decode; returns R (bins a side)."""
    from onnx import TensorProto, helper

    prod, _ = _index(g)
    final = prod.get(g.output[0].name)
    if final is None or final.op_type != "Concat" or len(final.input) != 3:
        raise NotRewritable("the output is not the Concat of boxes, scores and keypoints")
    box, cls, kpt = final.input
    if prod.get(cls) is None or prod[cls].op_type != "Sigmoid":
        raise NotRewritable("the class scores are not a Sigmoid")
    softmax = [n for n in g.node if n.op_type == "Softmax"]
    if len(softmax) != 1:
        raise NotRewritable(f"{len(softmax)} Softmax nodes, the DFL has one")
    dist = _level_concat(softmax[0].input[0], prod)
    kraw = _level_concat(kpt, prod)
    init = {t.name: t for t in g.initializer}
    reshape = prod[prod[dist].input[0]]
    conv = prod[reshape.input[0]]
    if conv.input[1] not in init:
        raise NotRewritable("the head's box convolution has no constant weight")
    channels = int(init[conv.input[1]].dims[0])
    if channels % 4:
        raise NotRewritable(f"the box convolution has {channels} channels, not 4 sides of bins")
    g.node.append(helper.make_node("Concat", [dist, cls, kraw], [RAW_OUTPUT], name="easyvis/raw_head", axis=1))
    out = g.output[0]
    dims = [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim]
    del g.output[:]
    g.output.append(helper.make_tensor_value_info(
        RAW_OUTPUT, TensorProto.FLOAT, [dims[0], channels + nc + 3 * nk, dims[2]]))
    return channels // 4


def _prune(g) -> None:
    """Drop the nodes and constants no output needs (the cut-off decode, the split convolutions' parents)."""
    prod, _ = _index(g)
    need, todo = set(), [o.name for o in g.output]
    while todo:
        n = prod.get(todo.pop())
        if n is not None and id(n) not in need:
            need.add(id(n))
            todo.extend(i for i in n.input if i)
    nodes = [n for n in g.node if id(n) in need]
    used = {i for n in nodes for i in n.input}
    keep = [t for t in g.initializer if t.name in used]
    del g.node[:]
    g.node.extend(nodes)
    del g.initializer[:]
    g.initializer.extend(keep)
    del g.value_info[:]


def cpu_session(export, path: Path, nc: int, nk: int, input_hw: tuple[int, int], threads: int,
                spin: bool, batch: int | None):
    """The rewritten graph on a CPU session, checked against ``export`` (the export's session) on
    one random batch: ((session, graph bytes, RawHead), None), or (None, why the export's graph stays).

    The rewrite is kept in the cache (appliance/cache.py) under the export's hash: a later load
    takes it from there, without importing ``onnx`` (20 MB), and checks it all the same; one that
    fails its check is made again."""
    def checked(graph: bytes):
        session = make_session(path, ["CPUExecutionProvider"], threads, spin, graph=graph)
        head = RawHead((int(session.get_outputs()[0].shape[1]) - nc - 3 * nk) // 4, nc, nk)
        probe = np.random.default_rng(0).random((batch or 2, 3, *input_hw), dtype=np.float32)
        name = export.get_inputs()[0].name
        return session, head, head.check(export.run(None, {name: probe})[0],
                                         session.run(None, {name: probe})[0], input_hw)

    cached = _cache_file(path)
    graph = _read(cached)
    if graph is not None:
        try:
            session, head, why = checked(graph)
            if not why:
                return (session, graph, head), None
        except Exception:       # not a graph any more (truncated, overwritten): made again below
            pass
    try:
        graph, _ = rewrite(path, nc, nk)
        session, head, why = checked(graph)
    except ImportError:
        return None, "the onnx package is not installed"
    except NotRewritable as exc:
        return None, f"not a YOLOv8-Pose head: {exc}"
    except Exception as exc:    # a graph this module mis-reads must never keep a model from loading
        return None, f"the rewrite failed: {type(exc).__name__}: {str(exc).strip()[:200]}"
    if why:
        return None, f"the rewrite is not the export: {why}"
    _write(cached, graph)
    return (session, graph, head), None


def _cache_file(path: Path) -> Path | None:
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        return cache_dir() / "graphs" / f"{path.stem}-{digest}.onnx"
    except (OSError, RuntimeError):    # RuntimeError: no home to find a cache in
        return None


def _read(file: Path | None) -> bytes | None:
    try:
        return file.read_bytes() if file else None
    except OSError:
        return None


KEEP_PER_MODEL = 3      # rewrites of earlier exports of one model file name kept (a retrain, a rollback)


def _write(file: Path | None, data: bytes) -> None:
    """Into the cache if it can be written (a read-only one only costs the next load the rewrite);
    of one model name's rewrites only the newest KEEP_PER_MODEL stay."""
    if file is None:
        return
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        tmp = file.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, file)
        stem = file.name.rsplit("-", 1)[0]
        same = sorted(file.parent.glob(f"{stem}-{'[0-9a-f]' * 16}.onnx"), key=lambda f: f.stat().st_mtime,
                      reverse=True)
        for old in same[KEEP_PER_MODEL:]:
            old.unlink(missing_ok=True)
    except OSError as exc:
        log.debug("%s: not cached (%s)", file, exc)
