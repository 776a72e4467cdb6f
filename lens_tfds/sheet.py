"""The negative mass sheet and the effective Einstein radius.

Both use Gauss's theorem for lensing, div(alpha) = 2 kappa, so areas of convergence become
line integrals of the deflection, which the renderer already computes exactly:
- the mean convergence in the square field of view is the flux of alpha through its edges;
- the mean convergence inside a circle of radius R is <alpha_r>(R) / R.
"""
from __future__ import annotations

import functools

import numpy as np
from scipy import optimize

from lens_tfds import field, render

_EDGE_SEGMENTS = 16  # composite Gauss-Legendre along each edge of the field of view
_EDGE_ORDER = 8
_RING_POINTS = 256


@functools.lru_cache(maxsize=None)
def _edge_rule(half: float):
    nodes, weights = np.polynomial.legendre.leggauss(_EDGE_ORDER)
    edges = np.linspace(-half, half, _EDGE_SEGMENTS + 1)
    mid, width = (edges[1:] + edges[:-1]) / 2, (edges[1:] - edges[:-1]) / 2
    t = (mid[:, None] + width[:, None] * nodes[None, :]).ravel()
    w = (width[:, None] * weights[None, :]).ravel()
    return t, w


def _subhalo_deflector(subhalos: dict | field.SubhaloField | None):
    """(x, y) -> subhalo deflection: the field as the renderer deflects, or each halo summed
    exactly; None if there are no subhalos."""
    if isinstance(subhalos, field.SubhaloField):
        return lambda x, y: field.deflection(x, y, subhalos)
    if subhalos is not None and len(subhalos["x"]):
        return lambda x, y: render.nfw_deflection(x, y, subhalos["x"], subhalos["y"], subhalos["Rs"],
                                                  subhalos["alpha_Rs"])
    return None


def mean_subhalo_convergence(subhalos: dict | field.SubhaloField, fov: float) -> float:
    """Mean convergence of the subhalos over the square field of view of side `fov` (arcsec).

    subhalos: arrays `x`, `y`, `Rs`, `alpha_Rs` (each halo summed exactly), or the
    `field.SubhaloField` the renderer deflects with. The integral of kappa over the square is
    half the outward flux of the subhalo deflection through its four edges.
    """
    deflect = _subhalo_deflector(subhalos)
    if deflect is None:
        return 0.0
    half = fov / 2
    t, w = _edge_rule(half)
    ones = np.full_like(t, half)
    xs = np.concatenate([ones, -ones, t, t])
    ys = np.concatenate([t, t, ones, -ones])
    ax, ay = deflect(xs, ys)
    k = len(t)
    flux = (w @ ax[:k]) - (w @ ax[k:2 * k]) + (w @ ay[2 * k:3 * k]) - (w @ ay[3 * k:])
    return float(flux / 2 / fov**2)


@functools.lru_cache(maxsize=None)
def _ring_directions():
    phi = (np.arange(_RING_POINTS) + 0.5) * 2 * np.pi / _RING_POINTS
    return np.cos(phi), np.sin(phi)


def _ring_mean_radial(radius, lens: dict, deflect) -> np.ndarray:
    """<alpha . r_hat> / r over rings of the given radii (arcsec) about the lens centre."""
    radius = np.atleast_1d(np.asarray(radius, dtype=np.float64))
    cos, sin = _ring_directions()
    ax, ay = deflect(lens["center_x"] + radius[:, None] * cos, lens["center_y"] + radius[:, None] * sin)
    return (ax * cos + ay * sin).mean(axis=1) / radius


def mean_enclosed_convergence(radius, lens: dict, subhalos: dict | field.SubhaloField | None):
    """Mean convergence of the full lens inside circles of the given radii (arcsec) about the
    lens centre: the azimuthal mean of the radial deflection divided by the radius. subhalos as
    `render.deflection` takes them."""
    return _ring_mean_radial(radius, lens, lambda x, y: render.deflection(x, y, lens, subhalos))


def effective_einstein_radius(lens: dict, subhalos: dict | field.SubhaloField | None, bracket=(0.2, 2.5),
                              xtol: float = 1e-6) -> float:
    """Radius (arcsec) about the lens centre where the mean enclosed convergence falls to 1;
    NaN if it does not fall to 1 inside `bracket`."""
    lo, hi = bracket
    if subhalos is None and not lens.get("kappa_sheet", 0.0):
        # The SIE's convergence is homogeneous of degree -1 (its core, 1e-10", aside), so its mean
        # inside r is <kappa>(1") / r and falls to 1 at r = <kappa>(1"): one ring, no search.
        r = float(mean_enclosed_convergence(1.0, lens, None)[0])
        return r if lo <= r <= hi else float("nan")
    known = {}

    def f(r):  # brentq asks again for the two ends, which are known by then
        if r not in known:
            known[r] = mean_enclosed_convergence(r, lens, subhalos)[0] - 1.0
        return known[r]

    if f(lo) < 0 or f(hi) > 0:
        return float("nan")
    return float(optimize.brentq(f, lo, hi, xtol=xtol))


def _inverse_quadratic(r, f) -> float:
    """Where the parabola in f through the three points (f_i, r_i) meets f = 0."""
    (r0, r1, r2), (f0, f1, f2) = r, f
    return (r0 * f1 * f2 / ((f0 - f1) * (f0 - f2)) + r1 * f0 * f2 / ((f1 - f0) * (f1 - f2))
            + r2 * f0 * f1 / ((f2 - f0) * (f2 - f1)))


def einstein_radius_near(lens: dict, subhalos: dict | field.SubhaloField | None, guess: float,
                         tolerance: float) -> float:
    """The effective Einstein radius if it lies within `tolerance` of `guess` (arcsec), else NaN.

    Inside so narrow a bracket the mean enclosed convergence is nearly linear, so three passes
    find the root: both ends at once, then the secant's root, then the inverse quadratic
    interpolation through those three; the answer is that interpolation again through the three
    points nearest the root (the tests hold it within 2e-8" of brentq's root; docs/BENCHMARKS.md).
    """
    # The SIE's mean convergence inside r is <kappa>(1") / r (homogeneous of degree -1, its
    # 1e-10" core aside) and the sheet's is kappa_sheet: only the subhalos are summed per pass.
    sie = float(mean_enclosed_convergence(1.0, {k: v for k, v in lens.items() if k != "kappa_sheet"}, None)[0])
    sheet, deflect = lens.get("kappa_sheet", 0.0), _subhalo_deflector(subhalos)

    def f(r):
        r = np.atleast_1d(np.asarray(r, dtype=np.float64))
        return sie / r + sheet + (_ring_mean_radial(r, lens, deflect) if deflect else 0.0) - 1.0

    lo, hi = guess - tolerance, guess + tolerance
    f_lo, f_hi = f(np.array([lo, hi]))
    if f_lo < 0 or f_hi > 0:
        return float("nan")
    r, fr = [lo, hi], [float(f_lo), float(f_hi)]
    estimate = lo + (hi - lo) * f_lo / (f_lo - f_hi) if f_lo != f_hi else guess
    for _ in range(2):
        r.append(float(estimate))
        fr.append(float(f(estimate)[0]))
        if fr[-1] == 0.0 or len(set(fr)) < len(fr):
            return float(estimate)
        nearest = np.argsort(np.abs(fr))[:3]
        r, fr = [r[k] for k in nearest], [fr[k] for k in nearest]
        estimate = min(max(_inverse_quadratic(r, fr), lo), hi)
    return float(estimate)
