"""The subhalo field and the refined rays' deflection model against direct sums (each
formula of which is checked against lenstronomy in test_render)."""
import numpy as np

from lens_tfds import cosmology, example, field, population, raytrace, render, sheet
from lens_tfds.config import get_config

CFG = get_config("fsub_p01")
N, D = CFG.num_pixels, CFG.pixel_scale
X0 = -(N - 1) / 2 * D


def _catalog(seed: int, m_high: float) -> dict:
    rng = np.random.default_rng(seed)
    masses = population.draw_masses(rng, CFG, m_high)
    x, y = population.uniform_positions(rng, len(masses), CFG.fov)
    return example.subhalo_lens_params(CFG, masses, x, y)


def test_field_matches_direct_sum_on_fsub_catalogs():
    """Hundreds of subhalos: the interpolated light part errs by a median 6e-5" (its cusps,
    smoothed, by up to 1e-3"), against deflections up to 1e-2"; the heavy ones are exact."""
    rng = np.random.default_rng(0)
    for seed, m_high in ((1, 3e8), (2, 5e9), (3, 5e10)):
        subs = _catalog(seed, m_high)
        f = field.build(subs, CFG.fov / 2, render.DEFAULT_NUMERICS.field_step * D, 1e8)
        assert len(f.light) > 100 and np.all(f.heavy[:, 0] == subs["x"][field.heavy_mask(subs["mass"], 1e8, 0)])
        x, y = rng.uniform(-2.5, 2.5, (2, 3000))
        fx, fy = field.deflection(x, y, f)
        ex, ey = render.nfw_deflection(x, y, subs["x"], subs["y"], subs["Rs"], subs["alpha_Rs"])
        err = np.hypot(fx - ex, fy - ey)
        assert np.median(err) < 1e-4 and err.max() < 2e-3, (np.median(err), err.max())
        # a wrong field (one component, or half the halos) is far outside those bounds
        assert np.median(np.abs(fx - ex + ey)) > 1e-3
        # off the grid the light halos are summed exactly
        far = np.array([3.4, -3.0]), np.array([0.1, 3.3])
        np.testing.assert_allclose(np.hstack(field.deflection(*far, f)),
                                   np.hstack(render.nfw_deflection(*far, subs["x"], subs["y"], subs["Rs"],
                                                                   subs["alpha_Rs"])), rtol=1e-12, atol=1e-16)


def test_sheet_and_einstein_radius_through_the_field_match_direct_sums():
    lens = dict(theta_E=1.0, center_x=0.1, center_y=-0.05, e1=0.05, e2=0.02)
    for seed, m_high in ((4, 2e8), (5, 3e10)):
        subs = _catalog(seed, m_high)
        f = field.build(subs, CFG.fov / 2, render.DEFAULT_NUMERICS.field_step * D, 1e8)
        exact = sheet.mean_subhalo_convergence(subs, CFG.fov)
        np.testing.assert_allclose(sheet.mean_subhalo_convergence(f, CFG.fov), exact, rtol=3e-3)
        lens["kappa_sheet"] = -exact
        np.testing.assert_allclose(sheet.effective_einstein_radius(lens, f),
                                   sheet.effective_einstein_radius(lens, subs), atol=5e-5)


def _refined_rays(lens, halos, exact_radius):
    """Source-plane positions of the 8 x 8 rays of pixels 0.5" - 2.4" from the lens centre, through
    `trace_pixels` and through the direct deflection; and the pixels' radii."""
    sie, empty = raytrace.sie_params(lens), np.zeros((0, 0))
    sx, sy, bx0, by0 = np.empty((N + 4, N + 4)), np.empty((N + 4, N + 4)), np.empty(N * N), np.empty(N * N)
    raytrace.trace_centres(N, X0, D, sie, halos, empty, empty, 0.0, 1.0, sx, sy, bx0, by0)
    c = X0 + D * np.arange(N)
    r = np.hypot(c[None, :] - lens["center_x"], c[:, None] - lens["center_y"]).ravel()
    pix = np.flatnonzero((r > 0.5) & (r < 2.4))
    bx, by = np.empty((len(pix), 64)), np.empty((len(pix), 64))
    raytrace.trace_pixels(pix, 8, N, X0, D, sie, halos, empty, empty, 0.0, 1.0, sx, sy, r <= exact_radius, bx, by)
    i, j = np.divmod(pix, N)
    off = ((np.arange(8) + 0.5) / 8 - 0.5) * D
    shape = (len(pix), 8, 8)  # rays row-major: [pixel, y offset, x offset]
    x = np.broadcast_to(c[j][:, None, None] + off[None, None, :], shape).reshape(len(pix), 64)
    y = np.broadcast_to(c[i][:, None, None] + off[None, :, None], shape).reshape(len(pix), 64)
    ax, ay = np.empty(x.size), np.empty(x.size)
    raytrace.deflect(x.ravel(), y.ravel(), sie, halos, ax, ay)
    return np.hypot(bx - (x - ax.reshape(x.shape)), by - (y - ay.reshape(x.shape))), r[pix]


def test_refined_rays_cubic_model_matches_direct_deflection():
    """Outside 0.5" of the SIE centre the cubic model of the smooth deflection errs by < 5e-5"
    (< 5e-6" beyond 0.8", where the arcs are); rays flagged exact are exact up to the NFW
    table (2e-7 of the halos' deflection)."""
    rng = np.random.default_rng(6)
    halos = raytrace.nfw_params([0.9, -0.4], [0.2, 1.0], *cosmology.nfw_angles(np.array([3e10, 2e9]), 15.0, 0.2, 0.6))
    for _ in range(3):
        lens = dict(theta_E=1.0, center_x=rng.uniform(-.25, .25), center_y=rng.uniform(-.25, .25),
                    e1=rng.uniform(0, .1), e2=rng.uniform(0, .1), kappa_sheet=-0.003)
        err, r = _refined_rays(lens, halos, 0.0)
        assert err.max() < 5e-5 and err[r > 0.8].max() < 5e-6, (err.max(), err[r > 0.8].max())
        err, _ = _refined_rays(lens, halos, 3.0)
        assert err.max() < 5e-9


def test_centre_pass_matches_pointwise_deflection():
    """`trace_centres` (numpy SIE on the grid, the field as W f W^T, halos vectorised) against the
    compiled pointwise SIE, Catmull-Rom and NFW sum at every padded centre, to 1e-14"."""
    cfg = get_config("fsub_p01")
    rng = np.random.default_rng(7)
    mass = np.concatenate([[3e10], 10 ** rng.uniform(6, 8, 300)])
    x, y = rng.uniform(-2.5, 2.5, (2, len(mass)))
    sub = render.subhalo_field(cfg, example.subhalo_lens_params(cfg, mass, x, y))
    lens = dict(theta_E=1.0, center_x=0.13, center_y=-0.2, e1=0.07, e2=0.02, kappa_sheet=-0.004)
    sie = raytrace.sie_params(lens)
    sx, sy, bx, by = np.empty((N + 4, N + 4)), np.empty((N + 4, N + 4)), np.empty(N * N), np.empty(N * N)
    raytrace.trace_centres(N, X0, D, sie, sub.heavy, sub.fx, sub.fy, sub.origin, sub.spacing, sx, sy, bx, by)
    g = X0 + D * np.arange(-2, N + 2)
    gx, gy = (np.ascontiguousarray(a.ravel()) for a in np.meshgrid(g, g))
    ax, ay = np.empty(gx.size), np.empty(gx.size)
    raytrace.deflect(gx, gy, sie, np.zeros((0, 4)), ax, ay)
    raytrace.catmull_rom(sub.fx, sub.fy, sub.origin, sub.spacing, gx, gy, ax, ay)
    np.testing.assert_allclose(sx.ravel(), ax, rtol=0, atol=1e-14)
    np.testing.assert_allclose(sy.ravel(), ay, rtol=0, atol=1e-14)
    inner = (slice(2, -2), slice(2, -2))
    cx, cy = gx.reshape(N + 4, N + 4)[inner].ravel(), gy.reshape(N + 4, N + 4)[inner].ravel()
    px, py = np.zeros(cx.size), np.zeros(cx.size)
    raytrace.nfw_sum(np.ascontiguousarray(cx), np.ascontiguousarray(cy), sub.heavy, px, py)
    np.testing.assert_allclose(bx, cx - ax.reshape(N + 4, N + 4)[inner].ravel() - px, rtol=0, atol=1e-14)
    np.testing.assert_allclose(by, cy - ay.reshape(N + 4, N + 4)[inner].ravel() - py, rtol=0, atol=1e-14)
