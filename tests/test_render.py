"""The fast renderer against lenstronomy's plain path on the same truths."""
import numpy as np
import pytest
from lenstronomy.Data.imaging_data import ImageData
from lenstronomy.LensModel.Profiles.nfw import NFW

import lens_tfds
from lens_tfds import cosmology, render
from lens_tfds.config import CONFIGS, first_pixel_centre, pixel_centres


def test_pixel_centres_are_lenstronomys_pixel_grid():
    """The frame every module uses: centres d apart, symmetric about 0, and the same points as
    lenstronomy's ImageData with pixel 0 at x0 (the reference path's grid)."""
    cfg = CONFIGS["single_p01"]
    n, d = cfg.num_pixels, cfg.pixel_scale
    c = pixel_centres(n, d)
    assert c.shape == (79,) and c[39] == 0.0 and c[0] == first_pixel_centre(n, d) == pytest.approx(-39 * 5 / 79)
    np.testing.assert_allclose(np.diff(c), 5 / 79, rtol=1e-12)
    np.testing.assert_allclose(c + c[::-1], 0.0, atol=1e-15)
    assert c[-1] + d / 2 == pytest.approx(cfg.fov / 2, abs=1e-15)  # the outer pixel edge is the field edge
    x0 = first_pixel_centre(n, d)
    data = ImageData(image_data=np.zeros((n, n)), ra_at_xy_0=x0, dec_at_xy_0=x0, transform_pix2angle=np.eye(2) * d)
    x, y = data.pixel_coordinates
    np.testing.assert_array_equal(x, np.broadcast_to(c[None, :], (n, n)))  # x along columns
    np.testing.assert_array_equal(y, np.broadcast_to(c[:, None], (n, n)))  # y along rows
    assert pixel_centres(4, 0.5).tolist() == [-0.75, -0.25, 0.25, 0.75]  # even n: no pixel at 0


def test_nfw_deflection_matches_lenstronomy():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-2.5, 2.5, (2, 3000))
    mass = 10 ** rng.uniform(6, 11, 7)
    rs, alpha = cosmology.nfw_angles(mass, 15.0, 0.2, 0.6)
    cx, cy = rng.uniform(-2, 2, (2, 7))
    # include points exactly at u = 1 and very close to a centre
    cx[0] = 0.0
    x[:2], y[:2] = rs[0], cy[0]
    x[2], y[2] = cx[1] + 1e-9, cy[1]
    ax, ay = render.nfw_deflection(x, y, cx, cy, rs, alpha)
    each = [NFW().derivatives(x.copy(), y.copy(), rs[i], alpha[i], cx[i], cy[i]) for i in range(7)]
    # the tabulated G(u) errs by < 2e-7 of each halo's deflection: bound the sum by the sum of sizes
    scale = sum(np.hypot(*d) for d in each)
    assert np.all(np.abs(ax - sum(d[0] for d in each)) <= 2e-7 * scale + 1e-15)
    assert np.all(np.abs(ay - sum(d[1] for d in each)) <= 2e-7 * scale + 1e-15)


def test_nfw_table_matches_lenstronomy_along_the_profile():
    """One halo, r / Rs from 1e-5 to 400 on 200,000 radii against lenstronomy's NFW: the table
    (0.04 <= u < 256) and the exact formula beyond it at 2e-7 relative; inside u = 0.04 both
    formulas cancel two logs of about 12 to a g(u) of order u^2, so there they agree to 5e-12"
    (the deflection itself is 1e-6 of that at Rs)."""
    rs, alpha = cosmology.nfw_angles(np.array([3e9]), 15.0, 0.2, 0.6)
    u = np.linspace(np.sqrt(1e-5), 20.0, 200_000) ** 2
    x, y = u * rs[0] * 0.6, u * rs[0] * 0.8
    ax, ay = render.nfw_deflection(x, y, [0.0], [0.0], rs, alpha)
    lx, ly = NFW().derivatives(x, y, rs[0], alpha[0], 0.0, 0.0)
    cusp = u < 0.04
    for ours, theirs in ((ax, lx), (ay, ly)):
        np.testing.assert_allclose(ours[~cusp], theirs[~cusp], rtol=2e-7, atol=0)
        np.testing.assert_allclose(ours[cusp], theirs[cusp], rtol=0, atol=5e-12)


def test_nfw_deflection_is_continuous_through_the_scale_radius():
    """Across u = r / Rs = 1 the deflection is smooth. lenstronomy's arccos(1/u) form loses its
    digits just above 1 (by 9% at u = 1 + 2e-16); our exact formula (`raytrace.deflect`, here
    with a massless SIE) and the table must stay on the line through u = 1 +- 1e-4."""
    from lens_tfds import raytrace
    rs, alpha = cosmology.nfw_angles(np.array([1e8]), 15.0, 0.2, 0.6)
    u = 1 + np.array([-1e-4, -1e-9, -1e-15, 0.0, 2.2e-16, 1e-12, 1e-9, 1e-6, 1e-4])
    x = u * rs[0]
    halo = raytrace.nfw_params([0.0], [0.0], rs, alpha)
    exact, _ = np.zeros_like(u), np.zeros_like(u)
    raytrace.deflect(x, np.zeros_like(u), np.array([0, 0, 0, 1e-10, 0.5, 1, 0, 0.0]), halo, exact, _)
    table, _ = render.nfw_deflection(x, np.zeros_like(u), [0.0], [0.0], rs, alpha)
    for ax, rtol in ((exact, 1e-7), (table, 2e-7)):
        np.testing.assert_allclose(ax, np.interp(u, u[[0, -1]], ax[[0, -1]]), rtol=rtol)
    # and agrees with lenstronomy where lenstronomy is well conditioned
    far = [0, -1]
    lx = NFW().derivatives(x[far], np.zeros(2), rs[0], alpha[0], 0.0, 0.0)[0]
    np.testing.assert_allclose(exact[far], lx, rtol=1e-9)
    np.testing.assert_allclose(table[far], lx, rtol=2e-7)


def test_compiled_deflection_matches_lenstronomy_lensmodel():
    """SIE + sheet + 30 NFW through `raytrace.deflect` against one lenstronomy LensModel."""
    from lenstronomy.LensModel.lens_model import LensModel
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-2.5, 2.5, (2, 5000))
    for _ in range(4):
        lens = dict(theta_E=rng.uniform(0.8, 1.2), e1=rng.uniform(-0.3, 0.3), e2=rng.uniform(-0.3, 0.3),
                    center_x=rng.uniform(-0.1, 0.1), center_y=rng.uniform(-0.1, 0.1),
                    kappa_sheet=rng.uniform(-0.05, 0.0))
        mass = 10 ** rng.uniform(6, 10, 30)
        cx, cy = rng.uniform(-2, 2, (2, 30))
        rs, alpha = cosmology.nfw_angles(mass, 15.0, 0.2, 0.6)
        kwargs = [{k: lens[k] for k in ("theta_E", "e1", "e2", "center_x", "center_y")},
                  {"kappa": lens["kappa_sheet"], "ra_0": lens["center_x"], "dec_0": lens["center_y"]}]
        kwargs += [dict(Rs=rs[i], alpha_Rs=alpha[i], center_x=cx[i], center_y=cy[i]) for i in range(30)]
        lx, ly = LensModel(["SIE", "CONVERGENCE"] + ["NFW"] * 30).alpha(x, y, kwargs)
        ax, ay = render.deflection(x, y, lens, {"x": cx, "y": cy, "Rs": rs, "alpha_Rs": alpha})
        np.testing.assert_allclose(ax, lx, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ay, ly, rtol=0, atol=1e-12)


@pytest.mark.parametrize("major_axis", [False, True])
def test_sersic_matches_lenstronomy_lightmodel(major_axis):
    """Both radius conventions: the product average (lenstronomy's default) and the semi-major
    axis (`sersic_major_axis=True`, the paper's and builder 3.0.0's)."""
    from lenstronomy.LightModel.light_model import LightModel
    rng = np.random.default_rng(2)
    for k in (1, 4):
        src = dict(R_sersic=rng.uniform(0.015, 0.15, k), n_sersic=rng.uniform(0.5, 4, k), e1=rng.uniform(-0.3, 0.3, k),
                   e2=rng.uniform(-0.3, 0.3, k), center_x=rng.normal(0, 0.1, k), center_y=rng.normal(0, 0.1, k),
                   amp=rng.uniform(0.5, 2, k))
        bx, by = rng.normal(0, 0.3, (2, 4000))
        bx[:3], by[:3] = src["center_x"][0], src["center_y"][0]  # the smoothed centre
        bx[3] = 2e3 * src["R_sersic"][0]  # beyond lenstronomy's 1000 R_sersic cut
        kwargs = [{key: src[key][i] for key in src} for i in range(k)]
        model = LightModel(["SERSIC_ELLIPSE"] * k, profile_kwargs_list=[{"sersic_major_axis": major_axis}] * k)
        ref = model.surface_brightness(bx, by, kwargs)
        np.testing.assert_allclose(render.surface_brightness(bx, by, src, major_axis), ref, rtol=1e-12, atol=0)
    # the two conventions differ: along the major axis the profile is 1/sqrt(q) tighter
    other = render.surface_brightness(bx, by, src, not major_axis)
    lit = ref > 0
    assert np.median(np.abs(other[lit] / ref[lit] - 1)) > 0.05


def test_nfw_angles_match_lenscosmo_one_by_one():
    """The M^(1/3) and M^(2/3) scalings of Rs and alpha_Rs against lenstronomy at every mass."""
    masses = np.concatenate([[1e6, 1e8, 1e11], 10 ** np.random.default_rng(5).uniform(5, 12, 20)])
    for c, zl, zs in ((15.0, 0.2, 0.6), (8.0, 0.5, 2.0)):
        rs, alpha = cosmology.nfw_angles(masses, c, zl, zs)
        lc = cosmology.lens_cosmo(zl, zs)
        for m, r, a in zip(masses, rs, alpha):
            np.testing.assert_allclose((r, a), lc.nfw_physical2angle(m, c), rtol=1e-13)


def test_nfw_angles_2019_against_today_by_the_measured_ratios():
    """The paper's conversion (lenstronomy before 2020-12-12) gives, at z_l = 0.2 with Planck15,
    Rs 0.892 and alpha_Rs 1.122 times today's nfw_physical2angle, for every mass (simulation.md)."""
    lc = cosmology.lens_cosmo(0.2, 0.6)
    for m in (1e8, 3.7e9, 1e11):
        rs, alpha = cosmology.nfw_angles_2019(np.array([m]), 15.0, 0.2, 0.6)
        rs_now, alpha_now = lc.nfw_physical2angle(m, 15.0)
        np.testing.assert_allclose(rs[0] / rs_now, 0.892, atol=5e-4)
        np.testing.assert_allclose(alpha[0] / alpha_now, 1.122, atol=5e-4)
    np.testing.assert_array_equal(cosmology.nfw_angles_of("2019", [2e9], 15.0, 0.2, 0.6),
                                  cosmology.nfw_angles_2019([2e9], 15.0, 0.2, 0.6))
    with pytest.raises(ValueError, match="unknown NFW convention"):
        cosmology.nfw_angles_of("2018", [2e9], 15.0, 0.2, 0.6)


def test_nfw_angles_2019_enclose_200_rho_crit0_comoving():
    """Through lenstronomy's own NFW profile: the 3-d mass inside r200 = c Rs is M, and its mean
    density there is 200 x the z = 0 critical density in comoving units, 200 rho_c0 h^2 (1 + z)^3
    physical, as the 2019 formulas define it (not today's 200 rho_crit(z_l))."""
    from astropy.cosmology import Planck15
    from lenstronomy.LensModel.Profiles.nfw import NFW
    zl, zs, c = 0.2, 0.6, 15.0
    lc = cosmology.lens_cosmo(zl, zs)
    arcsec = np.pi / 180 / 3600
    for m in (1e8, 1e10):
        rs, alpha = cosmology.nfw_angles_2019(np.array([m]), c, zl, zs)
        r200 = c * rs[0]  # arcsec
        m3d = NFW().mass_3d_lens(r200, rs[0], alpha[0]) * lc.sigma_crit_angle  # M_sun
        np.testing.assert_allclose(m3d, m, rtol=1e-10)
        r200_mpc = r200 * arcsec * lc.dd
        h = Planck15.H0.value / 100
        np.testing.assert_allclose(m / (4 / 3 * np.pi * r200_mpc**3),
                                   200 * cosmology.RHO_CRIT0_2019 * h**2 * (1 + zl) ** 3, rtol=1e-10)


def test_host_mass_matches_numerical_sis_mass():
    m = cosmology.host_mass(1.0, 5.0, 0.2, 0.6)
    assert 3.8e11 < m < 3.9e11
    # midpoint rule on a grid that avoids r = 0
    n = 2000
    c = (np.arange(n) + 0.5) / n * 5 - 2.5
    x, y = np.meshgrid(c, c)
    kappa_sum = (1 / (2 * np.hypot(x, y))).sum() * (5 / n) ** 2
    np.testing.assert_allclose(m, kappa_sum * cosmology.sigma_crit_arcsec2(0.2, 0.6), rtol=2e-3)


@pytest.mark.parametrize("name,index", [("single_p01", 3), ("nsub_p01", 3), ("fsub_p01", 1), ("anywhere_p01", 1),
                                        ("single_p01", 0)])
@pytest.mark.slow
def test_fast_renderer_matches_converged_lenstronomy(name, index):
    """render_noiseless against lenstronomy at supersampling 8 with the PSF on the fine grid:
    the spec allows 0.25 of the 1%-noise sigma (RMS, builder 3.0.0's annulus sigma) on average;
    we ask it of each of these (the dataset card, "Numerics", gives the measured errors)."""
    ex = lens_tfds.generate_example(name, "train", index)
    fast = lens_tfds.render_noiseless(ex)
    ref = lens_tfds.render_reference(ex)
    assert np.isfinite(fast).all()
    sigma = float(ex["noise"]["sigma"]) / float(ex["noise"]["p"]) * 0.01
    rms = np.sqrt(np.mean((fast - ref) ** 2))
    assert rms <= 0.25 * sigma, (rms / sigma)
    # and the difference is a real check: the plain path at supersampling 2 is far worse
    coarse = lens_tfds.render_reference(ex, supersampling_factor=2, supersampling_convolution=False)
    assert np.sqrt(np.mean((coarse - ref) ** 2)) > 5 * rms


def test_units_counts_per_pixel():
    """Pixels hold counts/s: with a negligible lens, the image sums to the source's total flux
    (lenstronomy's closed form for a Sersic profile). The tolerances are in units of the arcs'
    signal, which here is the source's bright core, so they are tightened for a 1e-3 total."""
    cfg = CONFIGS["single_p01"]
    lens = dict(theta_E=1e-6, center_x=0.0, center_y=0.0, e1=0.0, e2=0.0)
    src = {k: np.array([v]) for k, v in dict(R_sersic=0.3, n_sersic=1.0, e1=0.0, e2=0.0, center_x=0.0,
                                             center_y=0.0, amp=1.0).items()}
    img = render.render(cfg, lens, None, src, render.Numerics(tolerance=(2e-4, 2e-4, 2e-4)))
    from lenstronomy.LightModel.Profiles.sersic import SersicElliptic
    total = SersicElliptic().total_flux(amp=1.0, R_sersic=0.3, n_sersic=1.0, e1=0.0, e2=0.0)
    np.testing.assert_allclose(img.sum(), total, rtol=1e-3)


def test_catmull_rom_field_reproduces_quadratics():
    """The light field's interpolation (the same inline code the ray tracer calls) is exact
    for a quadratic field away from the grid edge, and the field grid may be coarser than the pixels."""
    from lens_tfds import raytrace
    x0, d, m = -2.5, 0.13, 40
    g = x0 + d * np.arange(m)
    gx, gy = np.meshgrid(g, g)
    f = lambda x, y: 0.3 + 0.02 * x - 0.05 * y + 0.01 * x * x - 0.03 * x * y + 0.02 * y * y  # noqa: E731
    rng = np.random.default_rng(3)
    x, y = rng.uniform(x0 + 2 * d, x0 + (m - 3) * d, (2, 500))
    ax, ay = np.zeros(500), np.zeros(500)
    raytrace.catmull_rom(f(gx, gy), 2 * f(gx, gy), x0, d, x, y, ax, ay)
    np.testing.assert_allclose(ax, f(x, y), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ay, 2 * f(x, y), rtol=0, atol=1e-12)


def test_numerics_reject_mismatched_settings():
    with pytest.raises(ValueError, match="one tolerance per step up: 3"):
        render.Numerics(tolerance=(1e-3, 1e-3))
    with pytest.raises(ValueError, match="must start at 1"):
        render.Numerics(levels=(2, 4, 8))
