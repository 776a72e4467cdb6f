"""Negative mass sheet and effective Einstein radius against closed forms and lenstronomy."""
import numpy as np
import pytest
from lenstronomy.LensModel.lens_model import LensModel

from lens_tfds import cosmology, sheet


@pytest.mark.slow
def test_mean_subhalo_convergence_matches_lenstronomy_kappa_map():
    rng = np.random.default_rng(0)
    mass = 10 ** rng.uniform(7, 10, 6)
    x, y = rng.uniform(-2.2, 2.2, (2, 6))
    rs, alpha = cosmology.nfw_angles(mass, 15.0, 0.2, 0.6)
    subs = dict(x=x, y=y, Rs=rs, alpha_Rs=alpha)
    got = sheet.mean_subhalo_convergence(subs, 5.0)
    lm = LensModel(["NFW"] * 6)
    kw = [dict(Rs=rs[i], alpha_Rs=alpha[i], center_x=x[i], center_y=y[i]) for i in range(6)]
    n = 1500
    c = (np.arange(n) + 0.5) / n * 5 - 2.5
    gx, gy = np.meshgrid(c, c)
    want = lm.kappa(gx.ravel(), gy.ravel(), kw).mean()
    np.testing.assert_allclose(got, want, rtol=5e-3)


def test_einstein_radius_of_sis_with_sheet_closed_form():
    lens = dict(theta_E=1.0, center_x=0.1, center_y=-0.2, e1=0.0, e2=0.0)
    np.testing.assert_allclose(sheet.effective_einstein_radius(lens, None), 1.0, atol=1e-5)
    lens["kappa_sheet"] = -0.02  # mean kappa(<R) = theta_E / R + kappa_sheet = 1
    np.testing.assert_allclose(sheet.effective_einstein_radius(lens, None), 1 / 1.02, atol=1e-5)


def test_mean_enclosed_convergence_matches_lenstronomy_for_sie():
    lens = dict(theta_E=1.0, center_x=0.0, center_y=0.0, e1=0.08, e2=0.05)
    got = sheet.mean_enclosed_convergence([0.8], lens, None)[0]
    lm = LensModel(["SIE"])
    n = 1200
    c = (np.arange(n) + 0.5) / n * 1.6 - 0.8
    gx, gy = np.meshgrid(c, c)
    inside = np.hypot(gx, gy) <= 0.8
    kappa = lm.kappa(gx[inside], gy[inside], [dict(theta_E=1.0, e1=0.08, e2=0.05, center_x=0, center_y=0)])
    np.testing.assert_allclose(got, kappa.sum() * (1.6 / n) ** 2 / (np.pi * 0.64), rtol=3e-3)


def test_einstein_radius_near_finds_brentqs_root():
    """Three passes (ends, secant, inverse quadratic) against brentq at xtol 1e-12, with a
    heavy subhalo on the ring bending the profile; NaN when the root is outside the bracket."""
    rng = np.random.default_rng(4)
    for _ in range(8):
        lens = dict(theta_E=1.0, center_x=rng.uniform(-.25, .25), center_y=rng.uniform(-.25, .25),
                    e1=rng.uniform(0, .1), e2=rng.uniform(0, .1), kappa_sheet=-rng.uniform(0, 0.01))
        mass = 10 ** rng.uniform([9, 7, 7], [11, 8, 8])
        phi = rng.uniform(0, 2 * np.pi, 3)
        r = 1.0 + rng.uniform(-0.25, 0.25, 3)
        rs, alpha = cosmology.nfw_angles(mass, 15.0, 0.2, 0.6)
        subs = dict(x=lens["center_x"] + r * np.cos(phi), y=lens["center_y"] + r * np.sin(phi), Rs=rs, alpha_Rs=alpha)
        root = sheet.effective_einstein_radius(lens, subs, (0.5, 2.0), xtol=1e-12)
        guess = root + rng.uniform(-0.05, 0.05)
        np.testing.assert_allclose(sheet.einstein_radius_near(lens, subs, guess, 0.0633), root, rtol=0, atol=2e-8)
        assert np.isnan(sheet.einstein_radius_near(lens, subs, root + 0.1, 0.0633))
