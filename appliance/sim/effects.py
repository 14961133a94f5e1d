"""What a real camera and box do to an image that the renderer does not: randomisation knobs
for renders harder to tell from the real.

The renderer's ``Look`` already varies the light's direction and intensity, the ambient
light and the tool's colours (the shaft is ``tool_color``). ``CameraEffects`` adds, applied to
the rendered image in this order: a texture over the box's own pixels (floor and walls, in
image space: the cameras do not move), the light's colour, the scope's vignette, motion blur,
sensor noise and JPEG artefacts. ``random_effects`` draws them for domain randomisation;
``UNSEEN_LOOK`` (or ``UNSEEN_SHAFT_LOOK``) with ``UNSEEN_EFFECTS`` is a box the shipped model never saw (the mining check,
bench/mine_unseen.py).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from appliance.render.renderer import ID_BOX
from appliance.render.scene import Look
from appliance.render.textures import texture


@dataclass(frozen=True)
class CameraEffects:
    """light_color: RGB gain of the light (1, 1, 1 white); vignette: how much darker the image's
    corners are than its centre (0 none, 1 black); blur_px, blur_deg: motion blur length and
    direction; noise: sensor noise sigma, grey levels; jpeg_quality: re-encoded at this quality
    (0: not); box_texture: a texture kind (textures.texture) laid over the box's pixels, -1 none,
    with box_seed and box_strength (0 to 1)."""

    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignette: float = 0.0
    blur_px: float = 0.0
    blur_deg: float = 0.0
    noise: float = 0.0
    jpeg_quality: int = 0
    box_texture: int = -1
    box_seed: int = 0
    box_strength: float = 0.8

    def apply(self, image: np.ndarray, ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``image`` (H, W, 3) uint8 BGR as this camera would give it; ids: the renderer's (H, W)."""
        out = image.astype(np.float32)
        h, w = ids.shape
        box = ids == ID_BOX
        if self.box_texture >= 0 and self.box_strength > 0 and box.any():
            tex = cv2.resize(texture(self.box_texture, 512, self.box_seed), (w, h))[..., ::-1].astype(np.float32)
            shade = out.mean(axis=2)
            shade = shade / max(float(shade[box].mean()), 1.0)      # the box's light and shadows stay
            a = self.box_strength
            out[box] = (1 - a) * out[box] + a * tex[box] * shade[box][:, None]
        if self.light_color != (1.0, 1.0, 1.0):
            out *= np.array(self.light_color[::-1], np.float32)               # RGB gain on BGR pixels
        if self.vignette > 0:
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
            out *= (1 - self.vignette * r2)[..., None]
        if self.blur_px >= 1:
            n = int(round(self.blur_px)) | 1
            k = np.zeros((n, n), np.float32)
            c = n // 2
            dx, dy = np.cos(np.radians(self.blur_deg)), np.sin(np.radians(self.blur_deg))
            cv2.line(k, (int(round(c - dx * c)), int(round(c - dy * c))),
                     (int(round(c + dx * c)), int(round(c + dy * c))), 1.0, 1)
            out = cv2.filter2D(out, -1, k / k.sum())
        if self.noise > 0:
            out += rng.normal(0, self.noise, out.shape).astype(np.float32)
        out = np.clip(out, 0, 255).astype(np.uint8)
        if self.jpeg_quality:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out


def random_effects(rng: np.random.Generator) -> CameraEffects:
    """Effects drawn for domain randomisation: a warm or cool light, some vignette, blur and
    noise, a compressed image, now and then a texture over the box."""
    tint = np.clip(1 + rng.normal(0, 0.12, 3), 0.6, 1.3)
    return CameraEffects(light_color=tuple(float(v) for v in tint / tint.max() * rng.uniform(0.85, 1.15)),
                         vignette=float(rng.uniform(0, 0.6)), blur_px=float(rng.choice([0, 0, rng.uniform(1, 6)])),
                         blur_deg=float(rng.uniform(0, 180)), noise=float(rng.uniform(0, 6)),
                         jpeg_quality=int(rng.choice([0, rng.integers(40, 95)])),
                         box_texture=int(rng.choice([-1, -1, rng.integers(0, 64)])),
                         box_seed=int(rng.integers(1 << 20)), box_strength=float(rng.uniform(0.5, 1.0)))


# A box the shipped model never saw: warm light from another side, a tissue-like texture over the
# floor and walls (texture family 3 with a seed no floor was drawn with), the scope's vignette, a
# little motion blur and noise, and a camera that compresses harder. UNSEEN_SHAFT_LOOK also gives
# the tool a bluish shaft and warmer jaws.
UNSEEN_LOOK = Look(floor_texture=3, light_dir=(-0.7, 0.6, 0.6), light_intensity=1.25, ambient=0.22,
                   wall_color=(0.35, 0.18, 0.15), cup_color=(0.95, 0.80, 0.70))
UNSEEN_SHAFT_LOOK = replace(UNSEEN_LOOK, tool_color=(0.17, 0.24, 0.42), jaw_color=(0.70, 0.66, 0.55))
UNSEEN_EFFECTS = CameraEffects(light_color=(1.0, 0.86, 0.68), vignette=0.45, blur_px=3.0, blur_deg=30.0,
                               noise=4.0, jpeg_quality=60, box_texture=7, box_seed=4242, box_strength=0.75)
