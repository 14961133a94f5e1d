"""Render quality (lab/render_quality.py): SSIM and PSNR against independent implementations,
and the leave-one-out table on the simulated box against its ground truth (real EGL)."""
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from appliance.config.background import Background
from appliance.lab import render_quality as rq
from appliance.render.renderer import Renderer
from appliance.sim.rigs import sim_rig


def _pair(seed=0):
    rng = np.random.default_rng(seed)
    a = (gaussian_filter(rng.random((90, 120, 3)), (2, 2, 0)) * 255 * 3).clip(0, 255).astype(np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-25, 25, a.shape), 0, 255).astype(np.uint8)
    return a, b


def _ssim_scipy(a, b):
    """Wang et al. 2004 with scipy's Gaussian (sigma 1.5, truncate 3.5: 11 taps), per channel."""
    out = []
    for c in range(3):
        x, y = a[..., c].astype(float), b[..., c].astype(float)
        g = lambda z: gaussian_filter(z, 1.5, truncate=3.5, mode="reflect")  # noqa: E731
        mx, my = g(x), g(y)
        vx, vy, cxy = g(x * x) - mx ** 2, g(y * y) - my ** 2, g(x * y) - mx * my
        c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
        out.append(s[5:-5, 5:-5].mean())
    return float(np.mean(out))


def test_ssim_is_wang_et_al():
    a, b = _pair()
    assert rq.ssim(a, a) == pytest.approx(1.0)
    assert rq.ssim(a, b) == pytest.approx(_ssim_scipy(a, b), abs=1e-6)
    assert rq.ssim(a, b) == pytest.approx(rq.ssim(b, a))
    assert 0.2 < rq.ssim(a, b) < 0.95


def test_ssim_matches_scikit_image_where_installed():
    metrics = pytest.importorskip("skimage.metrics")
    a, b = _pair(1)
    want = metrics.structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                         data_range=255, channel_axis=2)
    assert rq.ssim(a, b) == pytest.approx(want, abs=1e-6)


def test_psnr():
    a = np.full((10, 10, 3), 100, np.uint8)
    assert rq.psnr(a, a + 10) == pytest.approx(20 * np.log10(255 / 10))
    mask = np.zeros((10, 10), bool)
    mask[:5] = True
    b = a.copy()
    b[5:] = 0                                   # outside the mask: not counted
    assert rq.psnr(a, b, mask) == float("inf")


@pytest.mark.slow
def test_leave_one_out_on_the_simulated_box(gl_ctx):
    """At 320x240: each view left out of the capture is reproduced from the other four with
    SSIM >= 0.85 over the 90% and more of it they cover (0.87-0.88 measured; 0.92 at 640x480),
    and their floor is within 1 mm of the truth in it."""
    rig = sim_rig(["left"], 320, 240)
    renderer = Renderer(320, 240, ctx=gl_ctx)
    truth = rq.true_views(rig, renderer)
    rep = rq.leave_one_out(rig, [t.image for t in truth], None, Background(), ctx=gl_ctx, truth=truth)
    assert [r["view"] for r in rep["held_out"]] == rig.names
    for r in rep["held_out"]:
        assert r["ssim_covered"] >= 0.85 and r["covered"] > 0.9
        assert r["ssim"] >= 0.8
        assert r["floor"]["median_mm"] < 1.0 and r["floor"]["covered"] > 0.8
    assert "mean" in rq.format_row(rep["mean"]) and rep["mean"]["floor_median_mm"] < 1.0
    renderer.release()
