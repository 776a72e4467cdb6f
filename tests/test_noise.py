"""Noise statistics: exact Poisson, sigma = p x annulus mean, and the separable GP covariance."""
import dataclasses

import numpy as np

import lens_tfds
from lens_tfds import noise
from lens_tfds.config import CONFIGS


def test_residual_variance_is_poisson_plus_sigma2():
    cfg = CONFIGS["single_p10"]
    image = np.full((79, 79), 0.02)
    image[:, :40] = 0.005  # two flux levels, so a wrong Poisson scaling shows
    sigma = 3e-3
    rng = np.random.default_rng(0)
    res = np.stack([noise.observe(rng, cfg, image, sigma) - image for _ in range(400)])
    for cols, level in ((slice(0, 40), 0.005), (slice(40, 79), 0.02)):
        var = res[:, :, cols].var()
        np.testing.assert_allclose(var, level / cfg.exposure_time + sigma**2, rtol=0.01)
    assert abs(res.mean()) < 1e-5


def test_poisson_is_exact_counts():
    rng = np.random.default_rng(1)
    counts = noise.poisson(rng, np.full((50, 50), 0.003), 1000.0) * 1000.0
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    # P(0) for a mean of 3 counts is exp(-3): a Gaussian approximation would not give this
    np.testing.assert_allclose((counts == 0).mean(), np.exp(-3), atol=0.01)


def test_sigma_is_p_times_annulus_mean():
    """Builder 3.0.0: sigma = p x the noiseless mean over every pixel of theta_E +- 0.35"; the
    2.0.0 reading (arc pixels above 10% of the annulus maximum) stays selectable, and is larger."""
    ex = lens_tfds.generate_example("single_p33", "train", 2)
    cfg = CONFIGS["single_p33"]
    clean = lens_tfds.render_noiseless(ex)
    lens = {k: float(v) for k, v in ex["lens"].items()}
    r = np.hypot(*np.meshgrid((np.arange(79) - 39) * 5 / 79 - lens["center_x"],
                              (np.arange(79) - 39) * 5 / 79 - lens["center_y"]))
    annulus = np.abs(r - 1.0) <= 0.35
    assert cfg.sigma_region == "annulus" and annulus.sum() > 300
    np.testing.assert_allclose(ex["noise"]["sigma"], 0.33 * clean[annulus].mean(), rtol=1e-5)
    np.testing.assert_allclose(noise.gaussian_sigma(cfg, lens, clean), 0.33 * clean[annulus].mean(), rtol=1e-12)
    old = dataclasses.replace(cfg, sigma_region="arc_pixels")
    arcs = noise.arc_pixels(old, lens, clean)
    assert 10 < arcs.sum() < annulus.sum() and np.all(annulus[arcs])  # the bright part of the annulus
    np.testing.assert_allclose(noise.gaussian_sigma(old, lens, clean), 0.33 * clean[arcs].mean(), rtol=1e-12)
    assert noise.gaussian_sigma(old, lens, clean) > 1.5 * noise.gaussian_sigma(cfg, lens, clean)


def test_observed_image_residual_matches_stored_noise():
    """Over many examples, (observed - noiseless)^2 / (I/t + sigma^2) averages to 1."""
    chi2, n = 0.0, 0
    for i in range(16):
        ex = lens_tfds.generate_example("single_p10", "validation", i)
        clean = lens_tfds.render_noiseless(ex)
        var = noise.variance(CONFIGS["single_p10"], clean, float(ex["noise"]["sigma"]))
        chi2 += np.sum((ex["image"][..., 0] - clean) ** 2 / var)
        n += clean.size
    np.testing.assert_allclose(chi2 / n, 1.0, atol=0.01)


def test_correlated_noise_covariance_matches_kernel():
    for L in (0.05, 0.1):
        cfg = dataclasses.replace(CONFIGS["single_p10_l005"], correlation_length=L)
        rng = np.random.default_rng(2)
        z = np.stack([noise.gaussian(rng, (79, 79), 1.0, L, cfg.pixel_scale) for _ in range(600)])
        d = cfg.pixel_scale
        for dy, dx in [(0, 0), (0, 1), (1, 0), (1, 1), (0, 2), (2, 1), (0, 3)]:
            a = z[:, : 79 - dy, : 79 - dx]
            b = z[:, dy:, dx:]
            emp = np.mean(a * b)
            want = np.exp(-((dx * d) ** 2 + (dy * d) ** 2) / (2 * L**2))
            assert abs(emp - want) < 0.02, (L, dx, dy, emp, want)


def test_separable_factor_is_exact_for_the_dense_kernel():
    """C1 Z C1^T is the dense-Cholesky sample's law: kron(C1, C1) kron(C1, C1)^T = K_2d."""
    n, d, L = 12, 5 / 79, 0.1
    c1 = noise.kernel_cholesky(n, d, L)
    g = d * np.arange(n)
    x, y = np.meshgrid(g, g)
    pts = np.stack([y.ravel(), x.ravel()], 1)
    k2 = np.exp(-((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1) / (2 * L**2))
    kron = np.kron(c1, c1)
    np.testing.assert_allclose(kron @ kron.T, k2, atol=1e-8)
    z = np.random.default_rng(3).standard_normal((n, n))
    np.testing.assert_allclose((c1 @ z @ c1.T).ravel(), kron @ z.ravel(), atol=1e-12)
