"""Subhalo populations: the mass function, m_high, the four populations and their positions.

Masses are M200 in M_sun. The most massive subhalo is always element 0 of a population.
"""
from __future__ import annotations

import numpy as np

from lens_tfds import cosmology
from lens_tfds.config import VariantConfig

MAX_FSUB_TRIES = 10_000


def sample_mass_function(rng: np.random.Generator, n: int, m_low: float, m_high: float,
                         slope: float) -> np.ndarray:
    """n masses (M_sun) from dN/dm ~ m^slope on [m_low, m_high], by the inverse CDF."""
    a = slope + 1.0
    u = rng.random(n)
    return (m_low**a + u * (m_high**a - m_low**a)) ** (1.0 / a)


def mass_function_mean(m_low: float, m_high: float, slope: float) -> float:
    """Mean mass (M_sun) of dN/dm ~ m^slope on [m_low, m_high], in closed form."""
    def integral(power):  # of m^(power - 1) over [m_low, m_high]
        return np.log(m_high / m_low) if power == 0 else (m_high**power - m_low**power) / power
    return float(integral(slope + 2.0) / integral(slope + 1.0))


def draw_m_high(rng: np.random.Generator, config: VariantConfig, half: int) -> float:
    """m_high (M_sun), log-uniform in the lower (half 0) or upper (half 1) m_high range."""
    edges = (config.m_range[0], config.m_split, config.m_range[1])
    return float(10 ** rng.uniform(np.log10(edges[half]), np.log10(edges[half + 1])))


def host_mass(config: VariantConfig) -> float:
    """M_host of the variant, M_sun (see `cosmology.host_mass`)."""
    return cosmology.host_mass(config.theta_E, config.fov, config.z_lens, config.z_source)


def _fill_band(rng, m_top: float, config: VariantConfig, low: float, high: float) -> np.ndarray:
    """m_top followed by draws of the mass function below m_top until the sum lies in
    [low, high]; a set that overshoots the band is discarded and drawn anew."""
    if low <= m_top <= high:
        return np.array([m_top])
    mean = mass_function_mean(config.m_min, m_top, config.mass_slope)  # sizes the batches
    for _ in range(MAX_FSUB_TRIES):
        masses, total = [np.array([m_top])], m_top
        while total < low:
            batch = sample_mass_function(rng, int(1.2 * (low - total) / mean) + 16, config.m_min, m_top,
                                         config.mass_slope)
            cum = total + np.cumsum(batch)
            stop = np.searchsorted(cum, low)
            if stop == len(batch):
                masses.append(batch)
                total = cum[-1]
                continue
            masses.append(batch[:stop + 1])
            total = cum[stop]
        if total <= high:
            return np.concatenate(masses)
    raise RuntimeError(f"no f_sub population in the band after {MAX_FSUB_TRIES} tries (m_top={m_top:g})")


def draw_masses(rng: np.random.Generator, config: VariantConfig, m_high: float) -> np.ndarray:
    """Subhalo masses (M_sun) of one image; element 0 is m_high, the most massive."""
    pop = config.population
    if pop in ("single", "anywhere"):
        return np.array([m_high])
    if pop == "nsub":
        n = max(1, int(np.rint(rng.normal(config.nsub_mean, config.nsub_std))))
        rest = sample_mass_function(rng, n - 1, config.m_min, m_high, config.mass_slope)
        return np.concatenate([[m_high], rest])
    if pop == "fsub":
        m_host = host_mass(config)
        low = (config.fsub_target - config.fsub_tolerance) * m_host
        high = (config.fsub_target + config.fsub_tolerance) * m_host
        if m_high < config.fsub_target * m_host:
            return _fill_band(rng, m_high, config, low, high)
        # Saturating m_high [choice]: a population below m_high' ~ logU[m_range[0], m_split]
        # fills the band on its own; m_high is appended on top of it.
        m_prime = draw_m_high(rng, config, 0)
        return np.concatenate([[m_high], _fill_band(rng, m_prime, config, low, high)])
    raise ValueError(f"unknown population {pop!r}")


def uniform_positions(rng: np.random.Generator, n: int, fov: float) -> tuple[np.ndarray, np.ndarray]:
    """n positions (arcsec) uniform over the square field of view."""
    xy = rng.uniform(-fov / 2, fov / 2, size=(2, n))
    return xy[0], xy[1]
