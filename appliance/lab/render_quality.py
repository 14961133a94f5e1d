"""`appliance eval render`: render quality as the paper measures it, leave one view out.

For each real camera v: the background is captured from the other views only, rendered from
v's viewpoint, and compared with v's own image: PSNR and SSIM over the whole image (where the
capture has no surface the render is black and counts against it) and over the pixels the
capture covers (both images black outside them, so a hole costs the covered fraction, printed
beside, and not every window at its edge as well). On the simulator, where the true box is
known, also the depth the capture gives each pixel against the truth, over the floor in view of
at least three capture cameras. The capture from every view is scored the same way in each of
its own views.

SSIM is Wang et al. (2004) as scikit-image computes it by default for uint8 images with
``gaussian_weights=True`` (an 11-tap Gaussian of sigma 1.5, K1 0.01, K2 0.03, the population
covariance), per colour channel and averaged, its map's 5-pixel rim left out; the test checks it
against scikit-image where that is installed. LPIPS is not computed: the ``lpips`` package ships
only its linear heads, and the AlexNet/VGG it runs them on comes from the PyTorch hub at run
time, which a box (and this project's CI) cannot reach. The paper's LPIPS 0.106 stays its anchor.

Images: (H, W, 3) uint8 BGR; masks (H, W) bool.
"""
from __future__ import annotations

import time
import warnings

import cv2
import numpy as np

from appliance.config.background import Background
from appliance.geometry.rig import Camera, Rig
from appliance.reconstruct.background import pinhole, reconstruct_background, undistort
from appliance.render.renderer import ID_BOX, Renderer
from appliance.render.scene import Scene

_C1, _C2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
_RIM = 5   # (11 - 1) // 2: the rim where the window leaves the image


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) SSIM of two (H, W) or (H, W, C) uint8 images, averaged over the channels."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]

    def blur(x: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(x, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    out = np.zeros(a.shape[:2])
    for c in range(a.shape[2]):
        x, y = a[..., c], b[..., c]
        mx, my = blur(x), blur(y)
        vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        out += ((2 * mx * my + _C1) * (2 * cxy + _C2)) / ((mx * mx + my * my + _C1) * (vx + vy + _C2))
    return out / a.shape[2]


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM of two uint8 images, over ``mask`` (H, W) bool if given, the rim left out."""
    m = ssim_map(a, b)
    keep = np.zeros(m.shape, bool)
    keep[_RIM:-_RIM, _RIM:-_RIM] = True
    if mask is not None:
        keep &= mask
    return float(m[keep].mean()) if keep.any() else float("nan")


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB, peak 255) of two uint8 images over ``mask`` (H, W) bool if given."""
    d = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    if mask is not None:
        d = d[mask]
    mse = float(d.mean()) if d.size else float("nan")
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def true_views(rig: Rig, renderer: Renderer, scene: Scene | None = None):
    """The simulated box with no tools, as each camera of ``rig`` sees it (depth included)."""
    scene = scene or Scene((), ())
    return [renderer.render(scene, cam, depth=True) for cam in rig.cameras]


def seen_by(rig: Rig, cam: Camera, depth: np.ndarray, true_depths: list[np.ndarray]) -> np.ndarray:
    """(H, W) how many cameras of ``rig`` see each pixel's true surface point of ``cam`` (its true
    ``depth``), unhidden: inside their image, and their own true depth there agrees within 0.5%."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T
    X = ((rays * depth[..., None]) - cam.t) @ cam.R
    n = np.zeros((h, w), np.int32)
    for c, d in zip(rig.cameras, true_depths):
        Xc = X @ c.R.T + c.t
        with np.errstate(invalid="ignore", divide="ignore"):
            x = (c.K[0, 0] * Xc[..., 0] / Xc[..., 2] + c.K[0, 2]).astype(np.float32)
            y = (c.K[1, 1] * Xc[..., 1] / Xc[..., 2] + c.K[1, 2]).astype(np.float32)
        there = cv2.remap(d, x, y, cv2.INTER_NEAREST, borderValue=np.nan)
        with np.errstate(invalid="ignore"):
            n += (np.abs(there - Xc[..., 2]) <= 0.005 * Xc[..., 2]) & (Xc[..., 2] > 0)
    return n


def floor_error(cam: Camera, rendered_depth: np.ndarray, true_view, seen: np.ndarray,
                min_views: int = 3) -> dict:
    """Depth of the capture against the truth over the floor (true surface at z = 0) seen by
    ``min_views`` or more capture cameras: median and p90 |error| mm, and the fraction covered."""
    d = true_view.depth
    u, v = np.meshgrid(np.arange(d.shape[1], dtype=float), np.arange(d.shape[0], dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T
    z_world = (((rays * d[..., None]) - cam.t) @ cam.R)[..., 2]
    with np.errstate(invalid="ignore"):
        floor = (true_view.ids == ID_BOX) & (np.abs(z_world) < 0.5) & (seen >= min_views)
    err = np.abs(rendered_depth - d)[floor]
    have = np.isfinite(err)
    return {"pixels": int(floor.sum()), "covered": float(have.mean()) if err.size else 0.0,
            "median_mm": float(np.median(err[have])) if have.any() else float("nan"),
            "p90_mm": float(np.percentile(err[have], 90)) if have.any() else float("nan")}


def score_view(renderer: Renderer, cam: Camera, image: np.ndarray, mask: np.ndarray) -> tuple[dict, object]:
    """Render the renderer's background from ``cam`` (pinhole) and compare with ``image`` there."""
    view = renderer.render(Scene((), ()), pinhole(cam), depth=True)
    covered = np.isfinite(view.depth) & mask
    # over what the capture covers, both images black elsewhere: a hole is the covered
    # fraction's to report, not an edge in every window beside it
    inside = np.where(covered[..., None], image, 0).astype(np.uint8)
    drawn = np.where(covered[..., None], view.image, 0).astype(np.uint8)
    return {"psnr_db": psnr(view.image, image, mask), "ssim": ssim(view.image, image, mask),
            "psnr_covered_db": psnr(drawn, inside, covered), "ssim_covered": ssim(drawn, inside, covered),
            "covered": float(covered.sum() / max(1, mask.sum()))}, view


def leave_one_out(rig: Rig, images: list[np.ndarray], masks: list[np.ndarray] | None, p: Background,
                  ctx=None, truth=None, progress=None, renders: list | None = None) -> dict:
    """Per camera of ``rig``: capture from the others, score its view (see the module's doc).
    ``truth``: the simulator's true views (``true_views``) for the depth figures; ``renders``:
    a list to append (camera name, its view rendered from the others, its image) to."""
    masks = masks if masks is not None else [np.ones(im.shape[:2], bool) for im in images]
    w, h = rig.cameras[0].size
    renderer = Renderer(w, h, ctx=ctx)
    true_depths = [t.depth for t in truth] if truth is not None else None
    rows = []
    for v, cam in enumerate(rig.cameras):
        keep = [i for i in range(len(rig)) if i != v]
        t0 = time.perf_counter()
        cap = reconstruct_background(rig.subset([rig.names[i] for i in keep]), [images[i] for i in keep],
                                     [masks[i] for i in keep], p)
        seconds = time.perf_counter() - t0
        renderer.set_background(cap.mesh)
        img, m = undistort(cam, images[v], masks[v])
        row, view = score_view(renderer, cam, img, m)
        row.update(view=cam.name, capture_s=seconds, triangles=int(len(cap.mesh.faces)))
        if renders is not None:
            renders.append((cam.name, view.image, img))
        if truth is not None:
            sub = rig.subset([rig.names[i] for i in keep])
            seen = seen_by(sub, cam, truth[v].depth, [true_depths[i] for i in keep])
            row["floor"] = floor_error(cam, view.depth, truth[v], seen)
        rows.append(row)
        if progress:
            progress(format_row(row))
    renderer.release()
    return {"held_out": rows, "mean": _mean(rows)}


def captured_all(rig: Rig, images: list[np.ndarray], masks: list[np.ndarray] | None, p: Background,
                 ctx=None, truth=None):
    """The capture from every view, scored in each of them; returns (report, capture)."""
    t0 = time.perf_counter()
    cap = reconstruct_background(rig, images, masks, p)
    seconds = time.perf_counter() - t0
    w, h = rig.cameras[0].size
    renderer = Renderer(w, h, ctx=ctx, background=cap.mesh)
    rows = []
    for v, cam in enumerate(rig.cameras):
        img, m = undistort(cam, images[v], masks[v] if masks is not None else np.ones(images[v].shape[:2], bool))
        row, view = score_view(renderer, cam, img, m)
        row["view"] = cam.name
        if truth is not None:
            seen = seen_by(rig, cam, truth[v].depth, [t.depth for t in truth])
            row["floor"] = floor_error(cam, view.depth, truth[v], seen)
        rows.append(row)
    renderer.release()
    return {"capture_s": seconds, "steps_s": cap.seconds, "triangles": int(len(cap.mesh.faces)),
            "views": rows, "mean": _mean(rows)}, cap


def _mean(rows: list[dict]) -> dict:
    keys = ["psnr_db", "ssim", "psnr_covered_db", "ssim_covered", "covered"]
    # a view the capture does not cover at all has no covered figures: the mean of the others
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)        # all NaN: NaN
        out = {k: float(np.nanmean([r[k] for r in rows])) if rows else float("nan") for k in keys}
        if rows and "floor" in rows[0]:
            out["floor_median_mm"] = float(np.nanmedian([r["floor"]["median_mm"] for r in rows]))
            out["floor_covered"] = float(np.mean([r["floor"]["covered"] for r in rows]))
    return out


def format_row(r: dict) -> str:
    s = (f"{r.get('view', 'mean'):>8}  PSNR {r['psnr_db']:5.2f} dB  SSIM {r['ssim']:.3f}  covered "
         f"{r['covered']:.3f}: PSNR {r['psnr_covered_db']:5.2f} dB  SSIM {r['ssim_covered']:.3f}")
    if "floor" in r:
        f = r["floor"]
        s += f"  floor depth median {f['median_mm']:.3f} mm, p90 {f['p90_mm']:.3f} ({f['covered']:.3f} covered)"
    elif "floor_median_mm" in r:
        s += f"  floor depth median {r['floor_median_mm']:.3f} mm ({r['floor_covered']:.3f} covered)"
    return s


def evaluate(cfg, from_source: bool = False, ctx=None, progress=None) -> tuple[dict, object]:
    """``appliance eval render``: the leave-one-out table and the capture from every view, on the
    simulated box with the tools out (default), or on the config's source with the tools
    masked (``from_source``; on the fake source the true box still scores the depth)."""
    from appliance.pipeline.build import build_rig
    from appliance.reconstruct.background.views import clean_views, take_framesets

    rig = build_rig(cfg)
    w, h = rig.cameras[0].size
    renderer = Renderer(w, h, ctx=ctx)
    truth = true_views(rig, renderer) if cfg.source.type == "fake" else None
    if from_source:
        from appliance.pipeline.build import build_detector, build_source

        source, clip = build_source(cfg)
        whole = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"full_every": 1})})
        detect = build_detector(whole, clip, rig)
        source.open()
        try:
            b = cfg.background
            frames, masks = take_framesets(source, detect, b.frames, b.spacing_s, b.tool_margin_px, progress=progress,
                                           cameras=rig.names)
        finally:
            source.close()
        images, masks = clean_views(frames, masks)
    else:
        images, masks = [t.image for t in truth], None
    renders: list = []
    report = {"views": rig.names, "images": "source, tools masked" if from_source else "simulated box, no tools",
              "leave_one_out": leave_one_out(rig, images, masks, cfg.background, ctx=renderer.ctx,
                                             truth=truth, progress=progress, renders=renders)}
    report["all_views"], cap = captured_all(rig, images, masks, cfg.background, ctx=renderer.ctx, truth=truth)
    renderer.release()
    return report, cap, renders


def figure(cfg, mesh, path, held=None, time_s: float = 2.0, ctx=None) -> None:
    """A novel view (the config's first viewpoint) of the bean drop at ``time_s`` over the
    captured background ``mesh``, beside the same over the true box; below, if ``held`` (a
    camera's name, its view rendered from the others' capture, its own image), those two. One
    PNG, half size."""
    from appliance.render.novel import viewpoint_camera
    from appliance.sim.motion import motion

    vp = cfg.render.viewpoints[0]
    cam = viewpoint_camera(vp)
    scene = motion(cfg.sim.graspers, cfg.sim.seed, cfg.sim.marker).scene(time_s)
    scene = Scene(scene.graspers, scene.beans, cups_mm=scene.cups_mm)
    shots = []
    for label, bg in (("captured background", mesh), ("true box", None)):
        r = Renderer(*cam.size, ctx=ctx, background=bg)
        img = r.render(scene, cam).image.copy()
        r.release()
        shots.append(_label(img, f"{vp.name} view over the {label}"))
    rows = [np.hstack(shots)]
    if held is not None:
        name, rendered, actual = held
        pair = [cv2.resize(im, cam.size, interpolation=cv2.INTER_AREA) for im in (rendered, actual)]
        rows.append(np.hstack([_label(pair[0], f"{name} from the other views' capture"),
                               _label(pair[1], f"{name}'s own image")]))
    sheet = cv2.resize(np.vstack(rows), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    if not cv2.imwrite(str(path), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"cannot write {path}")


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (12, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.85, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(img, text, (12, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.85, (255, 255, 255), 2, cv2.LINE_AA)
    return img
