"""The background source: 1 to 4 elliptical Sersic clumps near the source-plane origin."""
from __future__ import annotations

import numpy as np

from lens_tfds import cosmology
from lens_tfds.config import VariantConfig

R_SERSIC_KPC = (0.1, 1.0)  # kpc at z_source
N_SERSIC = (0.5, 4.0)  # [choice]: the paper omits the range
E_MAX = 0.4  # |e| <= 0.4, with e1, e2 ~ U[-0.5, 0.5] redrawn until it holds
OFFSET_VARIANCE = 0.01  # arcsec^2
RHO_RANGE = 0.25  # correlation coefficient of the clump offsets ~ U[-0.25, 0.25] [choice]


def draw_ellipticities(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2) ellipticities, uniform in [-0.5, 0.5]^2 restricted to the disk |e| <= E_MAX."""
    out = np.empty((0, 2))
    while len(out) < n:
        e = rng.uniform(-0.5, 0.5, size=(2 * n, 2))
        out = np.concatenate([out, e[np.hypot(e[:, 0], e[:, 1]) <= E_MAX]])
    return out[:n]


def draw_source(rng: np.random.Generator, config: VariantConfig) -> dict[str, np.ndarray]:
    """Clump parameters, arrays of length N_clumps ~ U{1..4}.

    Keys (lenstronomy SERSIC_ELLIPSE names): R_sersic (arcsec), n_sersic, e1, e2, center_x and
    center_y (arcsec, source plane), amp (surface brightness at R_sersic, counts/s/arcsec^2).
    """
    n = int(rng.integers(1, 5))
    r_kpc = rng.uniform(*R_SERSIC_KPC, size=n)
    n_sersic = rng.uniform(*N_SERSIC, size=n)
    e = draw_ellipticities(rng, n)
    if n == 1:
        centers = np.zeros((1, 2))
    else:
        rho = rng.uniform(-RHO_RANGE, RHO_RANGE)
        cov = OFFSET_VARIANCE * np.array([[1.0, rho], [rho, 1.0]])
        centers = rng.multivariate_normal(np.zeros(2), cov, size=n, method="cholesky")
    return {
        "R_sersic": r_kpc * cosmology.arcsec_per_kpc(config.z_source),
        "n_sersic": n_sersic,
        "e1": e[:, 0],
        "e2": e[:, 1],
        "center_x": centers[:, 0],
        "center_y": centers[:, 1],
        "amp": np.full(n, config.lenstronomy_amp),
    }
