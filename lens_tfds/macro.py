"""The smooth host: an SIE with fixed Einstein radius and random centre and ellipticity."""
from __future__ import annotations

import numpy as np

from lens_tfds.config import VariantConfig

CENTER_RANGE = 0.25  # arcsec, centre ~ U[-0.25, 0.25]
E_RANGE = (0.0, 0.1)  # e1, e2 ~ U[0, 0.1]


def draw_macro(rng: np.random.Generator, config: VariantConfig) -> dict[str, float]:
    """SIE parameters (lenstronomy names): theta_E, center_x, center_y (arcsec), e1, e2."""
    cx, cy = rng.uniform(-CENTER_RANGE, CENTER_RANGE, size=2)
    e1, e2 = rng.uniform(*E_RANGE, size=2)
    return {"theta_E": config.theta_E, "center_x": cx, "center_y": cy, "e1": e1, "e2": e2}
