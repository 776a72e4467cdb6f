"""Where the most massive subhalo may sit: near the Einstein ring and on bright arcs.

Two conditions (simulation.md): |theta_E - r_high| <= ring_band about the lens centre, and the
macro-only twin at (x_high, y_high) (the pixel holding that point [choice]) at least as bright
as the brightest twin pixel outside the annulus theta_E +- mask_half_width.
"""
from __future__ import annotations

import functools

import numpy as np

from lens_tfds.config import VariantConfig, first_pixel_centre, pixel_centres

BATCH = 256
MAX_BATCHES = 64


def _radii(n: int, d: float, center_x: float, center_y: float) -> np.ndarray:
    c = pixel_centres(n, d)
    return np.sqrt(((c - center_x) ** 2)[None, :] + ((c - center_y) ** 2)[:, None])


@functools.lru_cache(maxsize=4)
def _annulus(n: int, d: float, center_x: float, center_y: float, theta_e: float, half_width: float) -> np.ndarray:
    mask = np.abs(_radii(n, d, center_x, center_y) - theta_e) <= half_width
    mask.flags.writeable = False  # shared by every caller of one lens
    return mask


def annulus_mask(config: VariantConfig, lens: dict) -> np.ndarray:
    """Pixels whose centre lies within theta_E +- mask_half_width of the lens centre (read-only).
    One lens asks for it five times (placement, the renderer's reference signal, the noise): kept."""
    return _annulus(config.num_pixels, config.pixel_scale, float(lens["center_x"]), float(lens["center_y"]),
                    float(lens["theta_E"]), config.mask_half_width)


def bright_pixels(config: VariantConfig, lens: dict, twin: np.ndarray) -> np.ndarray:
    """Pixels at least as bright as the brightest twin pixel outside the annulus."""
    outside = ~annulus_mask(config, lens)
    threshold = twin[outside].max() if outside.any() else 0.0
    return twin >= threshold


def _band_pixels(config: VariantConfig, lens: dict) -> np.ndarray:
    """Pixels whose square meets the ring band (closest point inside the outer circle and
    farthest point outside the inner one). Squared distances, from one axis at a time."""
    d = config.pixel_scale
    c = pixel_centres(config.num_pixels, d)
    dx, dy = np.abs(c - lens["center_x"]), np.abs(c - lens["center_y"])
    near = (np.maximum(dx - d / 2, 0) ** 2)[None, :] + (np.maximum(dy - d / 2, 0) ** 2)[:, None]
    far = ((dx + d / 2) ** 2)[None, :] + ((dy + d / 2) ** 2)[:, None]
    inner = max(lens["theta_E"] - config.ring_band, 0.0)
    return (near <= (lens["theta_E"] + config.ring_band) ** 2) & (far >= inner**2)


def place_most_massive(rng: np.random.Generator, config: VariantConfig, lens: dict,
                       twin: np.ndarray) -> tuple[float, float] | None:
    """A position (arcsec) uniform over the allowed region, or None if there is none.

    Candidates are uniform over the bright pixels that meet the band and are kept if they lie
    in the band: that is uniform over (bright pixels) & (band) by rejection.
    """
    eligible = np.flatnonzero(bright_pixels(config, lens, twin) & _band_pixels(config, lens))
    if not len(eligible):
        return None
    n, d = config.num_pixels, config.pixel_scale
    x0 = first_pixel_centre(n, d)
    for _ in range(MAX_BATCHES):
        pick = eligible[rng.integers(0, len(eligible), BATCH)]
        u = rng.uniform(-0.5, 0.5, size=(2, BATCH))
        x = x0 + d * (pick % n + u[0])
        y = x0 + d * (pick // n + u[1])
        ok = np.abs(np.hypot(x - lens["center_x"], y - lens["center_y"]) - lens["theta_E"]) <= config.ring_band
        if ok.any():
            k = int(np.argmax(ok))
            return float(x[k]), float(y[k])
    return None
