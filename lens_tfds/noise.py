"""Instrument noise: exact Poisson shot noise, white Gaussian noise and separable
Gaussian-process (squared-exponential) correlated noise. Images are in counts/s per pixel."""
from __future__ import annotations

import functools

import numpy as np

from lens_tfds import placement
from lens_tfds.config import VariantConfig

JITTER = 1e-10  # relative diagonal jitter so the 1-d kernel's Cholesky factor exists


def arc_pixels(config: VariantConfig, lens: dict, image: np.ndarray) -> np.ndarray:
    """Arc pixels [choice]: inside the annulus theta_E +- mask_half_width and above
    arc_fraction of the annulus maximum of the noiseless image."""
    annulus = placement.annulus_mask(config, lens)
    return annulus & (image > config.arc_fraction * image[annulus].max())


def sigma_pixels(config: VariantConfig, lens: dict, image: np.ndarray) -> np.ndarray:
    """(n, n) bool: the pixels whose mean noiseless signal sets sigma, `config.sigma_region`:
    the whole annulus theta_E +- mask_half_width, or its arc pixels (`arc_pixels`)."""
    if config.sigma_region == "arc_pixels":
        return arc_pixels(config, lens, image)
    return placement.annulus_mask(config, lens)


def gaussian_sigma(config: VariantConfig, lens: dict, image: np.ndarray) -> float:
    """sigma = p * mean noiseless signal (counts/s) over `sigma_pixels`."""
    return float(config.p * image[sigma_pixels(config, lens, image)].mean())


def poisson(rng: np.random.Generator, image: np.ndarray, exposure_time: float) -> np.ndarray:
    """Exact Poisson realisation of the image (counts/s) for an exposure (s), in counts/s."""
    return rng.poisson(np.clip(image, 0, None) * exposure_time) / exposure_time


@functools.lru_cache(maxsize=16)
def kernel_cholesky(n: int, pixel_scale: float, correlation_length: float) -> np.ndarray:
    """Lower Cholesky factor C1 of the n x n 1-d kernel exp(-dx^2 / 2L^2) on the pixel grid.

    The 2-d squared-exponential kernel on the grid is the Kronecker product of two such kernels,
    so C1 Z C1^T (Z white, n x n) has exactly the covariance of the 2-d kernel with sigma = 1.
    """
    dx = pixel_scale * (np.arange(n)[:, None] - np.arange(n)[None, :])
    k = np.exp(-dx**2 / (2 * correlation_length**2))
    return np.linalg.cholesky(k + JITTER * np.eye(n))


def gaussian(rng: np.random.Generator, shape: tuple[int, int], sigma: float, correlation_length: float,
             pixel_scale: float) -> np.ndarray:
    """Gaussian noise (counts/s), white if correlation_length == 0, else the exact GP sample."""
    z = rng.standard_normal(shape)
    if correlation_length == 0:
        return sigma * z
    c1 = kernel_cholesky(shape[0], pixel_scale, correlation_length)
    return sigma * (c1 @ z @ c1.T)


def observe(rng: np.random.Generator, config: VariantConfig, image: np.ndarray, sigma: float) -> np.ndarray:
    """Observed image: Poisson(image * t) / t plus Gaussian noise of standard deviation sigma."""
    return poisson(rng, image, config.exposure_time) + gaussian(
        rng, image.shape, sigma, config.correlation_length, config.pixel_scale)


def variance(config: VariantConfig, image: np.ndarray, sigma: float) -> np.ndarray:
    """Per-pixel noise variance (counts/s)^2: image / t + sigma^2 (the marginal variance)."""
    return np.clip(image, 0, None) / config.exposure_time + sigma**2
