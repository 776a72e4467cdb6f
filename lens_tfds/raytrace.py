"""Compiled per-ray kernels: deflections (SIE, mass sheet, NFW sum, interpolated field) and the
Sersic surface brightness at the deflected positions, in one pass over the rays.

Each formula is lenstronomy's, term for term (the tests compare them on random inputs):
- SIE: `NIE` with lenstronomy's SIE smoothing (`s_scale` = 1e-10) and its `param_conv`;
- NFW: `NFW.derivatives`, summed over halos (exact in `deflect`; from a table of its g(u) / u^2
  within 2e-7 in `nfw_accumulate`, which the renderer, the field and the sheet use);
- SERSIC_ELLIPSE: `SersicElliptic.function` (the product-average radius or, with
  `sersic_major_axis`, the semi-major one; lenstronomy's inner smoothing, zero beyond 1000 R_sersic).
Parameters travel as small float arrays made by `sie_params`, `nfw_params` and `sersic_params`,
so one compiled function serves every truth. Units: arcsec, counts/s/arcsec^2.
"""
from __future__ import annotations

import functools

import numba
import numpy as np
from lenstronomy.LensModel.lens_model import LensModel
from lenstronomy.LightModel.light_model import LightModel
from lenstronomy.Util import param_util

_LN_HALF = np.log(0.5)


@functools.lru_cache(maxsize=None)
def _sie_profile():
    return LensModel(["SIE"]).lens_model.func_list[0]


@functools.lru_cache(maxsize=None)
def _sersic_profile():
    return LightModel(["SERSIC_ELLIPSE"]).func_list[0]


def sie_params(lens: dict) -> np.ndarray:
    """[center_x, center_y, b, s, q, cos phi, sin phi, kappa_sheet]: lenstronomy's NIE major-axis
    parameters of the SIE, and the sheet (0 when absent)."""
    sie = _sie_profile()
    b, s, q, phi = sie.profile.param_conv(lens["theta_E"], lens["e1"], lens["e2"], sie._s_scale)
    q = min(q, 0.99999999)  # lenstronomy's guard for the round case
    return np.array([lens["center_x"], lens["center_y"], b, s, q, np.cos(phi), np.sin(phi),
                     lens.get("kappa_sheet", 0.0)], dtype=np.float64)


def nfw_params(x, y, Rs, alpha_Rs) -> np.ndarray:
    """(K, 4) rows [center_x, center_y, Rs, norm] with norm = alpha_Rs / (Rs (1 + ln 1/2)), so that
    the deflection is norm * g(u) / u^2 * (dx, dy), u = r / Rs (lenstronomy's NFW)."""
    rs = np.maximum(np.asarray(Rs, dtype=np.float64).ravel(), 1e-7)
    norm = np.asarray(alpha_Rs, dtype=np.float64).ravel() / (rs * (1.0 + _LN_HALF))
    return np.ascontiguousarray(np.stack([np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel(),
                                          rs, norm], axis=1))


def sersic_params(source: dict, major_axis: bool = False) -> np.ndarray:
    """(C, 11) rows [center_x, center_y, a11, a12, a21, a22, R_sersic, b_n, 1/n, amp, smoothing]:
    the linear map to lenstronomy's elliptical coordinates (product average, or with
    `major_axis` the semi-major axis, as `sersic_major_axis=True`) and the profile constants
    (radii floored at lenstronomy's smoothing, arcsec)."""
    sersic = _sersic_profile()
    e1, e2 = np.asarray(source["e1"], np.float64), np.asarray(source["e2"], np.float64)
    norm = np.sqrt(np.maximum(np.abs(1 - e1**2 - e2**2), 0.000001))
    if major_axis:
        # lenstronomy's major-axis radius is the product-average one over sqrt(q)
        norm = norm * np.sqrt(param_util.ellipticity2phi_q(e1, e2)[1])
    n = np.asarray(source["n_sersic"], np.float64)
    out = np.empty((len(e1), 11))  # filled column by column, cheaper than np.stack (docs/BENCHMARKS.md)
    out[:, 0], out[:, 1] = source["center_x"], source["center_y"]
    out[:, 2], out[:, 3], out[:, 5] = (1 - e1) / norm, -e2 / norm, (1 + e1) / norm
    out[:, 4] = out[:, 3]
    out[:, 6] = np.maximum(sersic._smoothing, np.maximum(0, source["R_sersic"]))
    out[:, 7], out[:, 8], out[:, 9], out[:, 10] = sersic.b_n(n), 1.0 / n, source["amp"], sersic._smoothing
    return out


@numba.njit(cache=True, inline="always")
def _sie_deflection(x, y, p):
    dx, dy = x - p[0], y - p[1]
    b, s, q, c, sn = p[2], p[3], p[4], p[5], p[6]
    xr = dx * c + dy * sn
    yr = -dx * sn + dy * c
    psi = np.sqrt(q * q * (s * s + xr * xr) + yr * yr)
    e = np.sqrt(1.0 - q * q)
    fx = b / e * np.arctan(e * xr / (psi + s))
    fy = b / e * np.arctanh(e * yr / (psi + q * q * s))
    return fx * c - fy * sn + p[7] * dx, fx * sn + fy * c + p[7] * dy


@numba.njit(cache=True, inline="always")
def _nfw_g_over_u2(u):
    # lenstronomy's g(u) over u^2. Near u = 1 its arccos(1/u) / sqrt(u^2 - 1) loses its digits
    # to the rounding of 1/u (9% at u = 1 + 2e-16); arctan(w) / w is exact there but slower.
    if u < 1.0:
        w = np.sqrt(1.0 - u * u)  # arccosh(1/u) = log((1 + w) / u), well conditioned
        g = np.log(u / 2.0) + np.log((1.0 + w) / u) / w
    elif u > 1.001:
        g = np.log(u / 2.0) + np.arccos(1.0 / u) / np.sqrt(u * u - 1.0)
    elif u > 1.0:
        w = np.sqrt(u * u - 1.0)
        g = np.log(u / 2.0) + np.arctan(w) / w
    else:
        g = 1.0 + np.log(0.5)
    return g / (u * u)


@numba.njit(cache=True, inline="always")
def _nfw_deflection(x, y, halos):
    ax = 0.0
    ay = 0.0
    for j in range(halos.shape[0]):
        dx = x - halos[j, 0]
        dy = y - halos[j, 1]
        r = max(np.sqrt(dx * dx + dy * dy), 1e-8)
        u = max(r / halos[j, 2], 1e-6)
        f = halos[j, 3] * _nfw_g_over_u2(u)
        ax += f * dx
        ay += f * dy
    return ax, ay


# G(u) = g(u) / u^2 of the NFW sum, tabulated in v = sqrt(u) (fine where the log cusp is) and
# read with Catmull-Rom weights, so that the loop over points vectorises where lenstronomy's
# formula (three libm calls) keeps it scalar; < 2e-7 relative (tested). Outside the table's range
# the exact formula is used. Its speed and error profile: docs/BENCHMARKS.md.
_NFW_DV = 1.0 / 256
_NFW_V0 = 0.2  # below v = 0.2, u = 0.04: the cusp, exact
_NFW_VMAX = 16.0  # above, u = 256: beyond the field of view of any subhalo here, exact


@numba.njit(cache=True)
def _nfw_table(dv, vmax):
    table = np.empty(int(vmax / dv) + 4)
    for k in range(table.shape[0]):  # entry k at v = (k - 1) dv: one spare below for the stencil
        v = (k - 1) * dv
        table[k] = _nfw_g_over_u2(max(v * v, 1e-6))
    return table


_NFW_TABLE = _nfw_table(_NFW_DV, _NFW_VMAX)


@numba.njit(cache=True)
def nfw_accumulate(x, y, halos, sign, ax, ay):
    """Add sign x the summed NFW deflection (arcsec) of `halos` (`nfw_params`) at the points
    (x, y) to ax, ay. G(u) from the table where 0.2 <= sqrt(u) < 16, lenstronomy's formula
    (`_nfw_g_over_u2`) elsewhere; halos outer, points inner, so the inner loop vectorises and
    each point sums its halos in their order, as the scalar loop would."""
    table = _NFW_TABLE
    inv = 1.0 / _NFW_DV
    n = x.shape[0]
    for j in range(halos.shape[0]):
        hx = halos[j, 0]
        hy = halos[j, 1]
        irs = 1.0 / halos[j, 2]
        norm = sign * halos[j, 3]
        outside = 0
        for i in range(n):
            dx = x[i] - hx
            dy = y[i] - hy
            v = np.sqrt(np.sqrt(dx * dx + dy * dy) * irs)
            ok = (v >= _NFW_V0) & (v < _NFW_VMAX)
            t = min(max(v, _NFW_V0), _NFW_VMAX) * inv
            k = int(t)
            f = t - k
            p0 = table[k]
            p1 = table[k + 1]
            p2 = table[k + 2]
            p3 = table[k + 3]
            g = p1 + 0.5 * f * (p2 - p0 + f * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3
                                               + f * (3.0 * (p1 - p2) + p3 - p0)))
            c = norm * g if ok else 0.0
            ax[i] += c * dx
            ay[i] += c * dy
            outside += not ok
        if outside:
            for i in range(n):
                dx = x[i] - hx
                dy = y[i] - hy
                r = np.sqrt(dx * dx + dy * dy)
                v = np.sqrt(r * irs)
                if not (v >= _NFW_V0 and v < _NFW_VMAX):
                    c = norm * _nfw_g_over_u2(max(max(r, 1e-8) * irs, 1e-6))
                    ax[i] += c * dx
                    ay[i] += c * dy


def nfw_sum(x, y, halos, ax, ay):
    """Add the summed NFW deflection (arcsec) of `halos` (`nfw_params`) at the points to ax, ay."""
    nfw_accumulate(x, y, halos, 1.0, ax, ay)


@numba.njit(cache=True, inline="always")
def _cr_weights(t, w):
    t2 = t * t
    t3 = t2 * t
    w[0] = 0.5 * (-t3 + 2.0 * t2 - t)
    w[1] = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
    w[2] = 0.5 * (-3.0 * t3 + 4.0 * t2 + t)
    w[3] = 0.5 * (t3 - t2)


@numba.njit(cache=True, inline="always")
def _catmull_rom(fx, fy, x0, d, x, y, wu, wv):
    n0, n1 = fx.shape
    u = (x - x0) / d
    v = (y - x0) / d
    j = int(np.floor(u))
    i = int(np.floor(v))
    _cr_weights(u - j, wu)
    _cr_weights(v - i, wv)
    sx = 0.0
    sy = 0.0
    for a in range(4):
        ii = i - 1 + a
        if ii < 0 or ii >= n0:
            continue
        for b in range(4):
            jj = j - 1 + b
            if jj < 0 or jj >= n1:
                continue
            w = wv[a] * wu[b]
            sx += w * fx[ii, jj]
            sy += w * fy[ii, jj]
    return sx, sy


@numba.njit(cache=True)
def catmull_rom(fx, fy, x0, d, x, y, ax, ay):
    """Add the Catmull-Rom interpolation of the field (fx, fy), sampled on the square grid with
    origin x0 and spacing d (arcsec), at the points (x, y) to ax, ay."""
    wu = np.empty(4)
    wv = np.empty(4)
    for k in range(x.shape[0]):
        sx, sy = _catmull_rom(fx, fy, x0, d, x[k], y[k], wu, wv)
        ax[k] += sx
        ay[k] += sy


@numba.njit(cache=True)
def subhalo_deflection(x, y, heavy, light, fx, fy, fo, fd, ax, ay):
    """Write to ax, ay the subhalo deflection (arcsec) at the points (x, y): the `heavy` halos
    summed (`nfw_accumulate`), the `light` ones from their field (fx, fy) on nodes fd apart from
    (fo, fo) where the Catmull-Rom stencil lies on the grid, summed directly elsewhere."""
    ax[:] = 0.0
    ay[:] = 0.0
    nfw_accumulate(x, y, heavy, 1.0, ax, ay)
    if light.shape[0] == 0:
        return
    lo = fo + fd
    hi = fo + (fx.shape[0] - 2) * fd
    wu = np.empty(4)
    wv = np.empty(4)
    off = np.zeros(x.shape[0], np.bool_)
    for k in range(x.shape[0]):
        if x[k] >= lo and x[k] < hi and y[k] >= lo and y[k] < hi:
            sx, sy = _catmull_rom(fx, fy, fo, fd, x[k], y[k], wu, wv)
            ax[k] += sx
            ay[k] += sy
        else:
            off[k] = True
    idx = np.flatnonzero(off)
    if idx.shape[0]:
        ox = np.zeros(idx.shape[0])
        oy = np.zeros(idx.shape[0])
        nfw_accumulate(x[idx], y[idx], light, 1.0, ox, oy)
        for k in range(idx.shape[0]):
            ax[idx[k]] += ox[k]
            ay[idx[k]] += oy[k]


@numba.njit(cache=True, inline="always")
def _lens_deflection(x, y, sie, halos):
    sx, sy = _sie_deflection(x, y, sie)
    hx, hy = _nfw_deflection(x, y, halos)
    return sx + hx, sy + hy


@numba.njit(cache=True)
def deflect(x, y, sie, halos, ax, ay):
    """Deflection (arcsec) of the SIE and sheet (`sie_params`) plus the halos, written to ax, ay."""
    for i in range(x.shape[0]):
        ax[i], ay[i] = _lens_deflection(x[i], y[i], sie, halos)


@numba.njit(cache=True, inline="always")
def _smooth_deflection(x, y, sie, fx, fy, fo, fd, wu, wv):
    """SIE + sheet, plus the Catmull-Rom field (fx, fy) on nodes fd apart from (fo, fo) if any."""
    ax, ay = _sie_deflection(x, y, sie)
    if fx.shape[0] > 0:
        lx, ly = _catmull_rom(fx, fy, fo, fd, x, y, wu, wv)
        ax += lx
        ay += ly
    return ax, ay


@functools.lru_cache(maxsize=2)
def _sie_grid(n: int, x0: float, d: float, sie: tuple):
    """SIE deflection (arcsec), sheet excluded, at the padded pixel centres x0 + d * (-2 ... n + 1)
    as (n + 4) squared arrays [i, j], with the offsets dx, dy from the SIE centre: the formula of
    `_sie_deflection` through numpy's SIMD arctan and arctanh (faster than the compiled scalar
    loop: docs/BENCHMARKS.md). Kept: a twin and its substructure image differ only in the sheet,
    which is added to it (read-only arrays)."""
    g = x0 + d * np.arange(-2, n + 2)
    dx, dy = (g - sie[0])[None, :], (g - sie[1])[:, None]
    b, s, q, c, sn = sie[2:7]
    xr = dx * c + dy * sn
    yr = dy * c - dx * sn
    psi = np.sqrt(q * q * (s * s + xr * xr) + yr * yr)
    e = np.sqrt(1.0 - q * q)
    fx = np.arctan(e * xr / (psi + s))
    fx *= b / e
    fy = np.arctanh(e * yr / (psi + q * q * s))
    fy *= b / e
    out = fx * c - fy * sn, fx * sn + fy * c, dx, dy
    for a in out:
        a.flags.writeable = False
    return out


@functools.lru_cache(maxsize=16)
def _catmull_rom_matrix(n: int, x0: float, d: float, origin: float, spacing: float, m: int) -> np.ndarray:
    """(n + 4, m) Catmull-Rom weights of the m nodes origin + spacing * k at the padded pixel
    centres x0 + d * (-2 ... n + 1), as `_catmull_rom` takes them (nodes off the grid dropped):
    on a grid the 2-d interpolation is W f W^T."""
    w = np.zeros((n + 4, m))
    weights = np.empty(4)
    for row, x in enumerate(x0 + d * np.arange(-2, n + 2)):
        u = (x - origin) / spacing
        j = int(np.floor(u))
        _cr_weights(u - j, weights)
        for b in range(4):
            if 0 <= j - 1 + b < m:
                w[row, j - 1 + b] = weights[b]
    return w


@functools.lru_cache(maxsize=8)
def _centre_points(n: int, x0: float, d: float):
    c = x0 + d * np.arange(n)
    return (np.ascontiguousarray(np.broadcast_to(c[None, :], (n, n)).ravel()),
            np.ascontiguousarray(np.broadcast_to(c[:, None], (n, n)).ravel()))


def trace_centres(n, x0, d, sie, halos, fx, fy, fo, fd, sx, sy, bx, by):
    """Deflections at the pixel centres. sx, sy ((n + 4) squared, the grid padded by two pixels)
    get the smooth deflection: SIE + sheet, plus the field (fx, fy) sampled on nodes fd apart
    from (fo, fo) (none if empty); bx, by (n * n) the source-plane positions (arcsec) of the
    n * n centres, which also feel the halos. x0, d: centre of pixel 0 and pixel size.
    """
    ax, ay, dx, dy = _sie_grid(n, float(x0), float(d), tuple(float(v) for v in sie[:7]))
    np.add(ax, sie[7] * dx, out=sx)  # the sheet
    np.add(ay, sie[7] * dy, out=sy)
    if fx.shape[0]:
        w = _catmull_rom_matrix(n, float(x0), float(d), float(fo), float(fd), fx.shape[0])
        sx += w @ fx @ w.T
        sy += w @ fy @ w.T
    c = x0 + d * np.arange(n)
    bx[:] = (c[None, :] - sx[2:-2, 2:-2]).ravel()
    by[:] = (c[:, None] - sy[2:-2, 2:-2]).ravel()
    if len(halos):
        xs, ys = _centre_points(n, float(x0), float(d))
        nfw_accumulate(xs, ys, halos, -1.0, bx, by)


@numba.njit(cache=True, inline="always")
def _cubic(f, i, j, d):
    """Taylor coefficients to third order of the field sampled at pixel centres, at f[i, j], from
    the 5 x 5 samples around it: (f, f_x, f_y, f_xx / 2, f_xy, f_yy / 2, f_xxx / 6, f_xxy / 2,
    f_xyy / 2, f_yyy / 6). First and second derivatives are fourth-order central differences,
    third derivatives second order, so the model errs by O(d^4) over the pixel (x along j)."""
    c = f[i, j]
    xm2, xm1, xp1, xp2 = f[i, j - 2], f[i, j - 1], f[i, j + 1], f[i, j + 2]
    ym2, ym1, yp1, yp2 = f[i - 2, j], f[i - 1, j], f[i + 1, j], f[i + 2, j]
    fx = (xm2 - 8 * xm1 + 8 * xp1 - xp2) / (12 * d)
    fy = (ym2 - 8 * ym1 + 8 * yp1 - yp2) / (12 * d)
    fxx = (-xm2 + 16 * xm1 - 30 * c + 16 * xp1 - xp2) / (12 * d * d)
    fyy = (-ym2 + 16 * ym1 - 30 * c + 16 * yp1 - yp2) / (12 * d * d)
    fxxx = (-xm2 + 2 * xm1 - 2 * xp1 + xp2) / (2 * d**3)
    fyyy = (-ym2 + 2 * ym1 - 2 * yp1 + yp2) / (2 * d**3)
    w = (1.0, -8.0, 0.0, 8.0, -1.0)
    fxy = 0.0
    for a in range(5):
        for b in range(5):
            if a != 2 and b != 2:
                fxy += w[a] * w[b] * f[i - 2 + a, j - 2 + b]
    fxy /= 144 * d * d
    # f_xxy: [1, -2, 1] in x times [-1, 0, 1] / 2 in y
    fxxy = ((f[i + 1, j - 1] - 2 * f[i + 1, j] + f[i + 1, j + 1])
            - (f[i - 1, j - 1] - 2 * f[i - 1, j] + f[i - 1, j + 1])) / (2 * d**3)
    fxyy = ((f[i - 1, j + 1] - 2 * f[i, j + 1] + f[i + 1, j + 1])
            - (f[i - 1, j - 1] - 2 * f[i, j - 1] + f[i + 1, j - 1])) / (2 * d**3)
    return c, fx, fy, fxx / 2, fxy, fyy / 2, fxxx / 6, fxxy / 2, fxyy / 2, fyyy / 6


@numba.njit(cache=True, inline="always")
def _eval_cubic(k, u, v):
    return k[0] + u * (k[1] + u * (k[3] + u * k[6] + v * k[7]) + v * (k[4] + v * k[8])) + v * (
        k[2] + v * (k[5] + v * k[9]))


@numba.njit(cache=True)
def trace_pixels(pixels, s, n, x0, d, sie, halos, fx, fy, fo, fd, sx, sy, exact, bx, by):
    """Source-plane positions (arcsec) of the s x s rays of each flat pixel index, written to
    bx, by (len(pixels), s*s), rays row-major inside the pixel (x along the row).

    The halos deflect every ray exactly, in one vectorised pass after the smooth part
    (`nfw_accumulate`). The smooth part (SIE, sheet and field) comes from the cubic Taylor model
    of the pixel-centre samples sx, sy of `trace_centres` about each pixel centre, except in
    pixels with `exact` set (near the SIE centre, where it is not smooth), which evaluate it as
    `trace_centres` does.
    """
    wu = np.empty(4)
    wv = np.empty(4)
    xs = np.empty((pixels.shape[0], s * s))
    ys = np.empty((pixels.shape[0], s * s))
    for k in range(pixels.shape[0]):
        p = pixels[k]
        i = p // n
        j = p - i * n
        cx = x0 + j * d
        cy = x0 + i * d
        direct = exact[p]
        kx = _cubic(sx, i + 2, j + 2, d)
        ky = _cubic(sy, i + 2, j + 2, d)
        for a in range(s):
            v = ((a + 0.5) / s - 0.5) * d
            y = cy + v
            for b in range(s):
                u = ((b + 0.5) / s - 0.5) * d
                x = cx + u
                if direct:
                    ax, ay = _smooth_deflection(x, y, sie, fx, fy, fo, fd, wu, wv)
                else:
                    ax = _eval_cubic(kx, u, v)
                    ay = _eval_cubic(ky, u, v)
                xs[k, a * s + b] = x
                ys[k, a * s + b] = y
                bx[k, a * s + b] = x - ax
                by[k, a * s + b] = y - ay
    m = xs.size
    nfw_accumulate(xs.reshape(m), ys.reshape(m), halos, -1.0, bx.reshape(m), by.reshape(m))


@numba.njit(cache=True)
def _sersic_r2(bx, by, c, r2):
    """(R / R_sersic)^2 at the points (flat arrays) of the clump row c (`sersic_params`), R
    floored at lenstronomy's smoothing."""
    a0, a1, a2, a3 = c[2] / c[6], c[3] / c[6], c[4] / c[6], c[5] / c[6]
    floor = (c[10] / c[6]) ** 2
    for i in range(bx.shape[0]):
        dx = bx[i] - c[0]
        dy = by[i] - c[1]
        xe = dx * a0 + dy * a1
        ye = dx * a2 + dy * a3
        r2[i] = max(xe * xe + ye * ye, floor)


@numba.njit(cache=True)
def _sersic_add(total, value, r2, amp):
    """total += amp * value, zero beyond 1000 R_sersic (r2 > 1e6) as lenstronomy has it."""
    for i in range(total.shape[0]):
        if r2[i] <= 1e6:
            total[i] += amp * value[i]


def sersic(bx: np.ndarray, by: np.ndarray, src: np.ndarray) -> np.ndarray:
    """Surface brightness (counts/s/arcsec^2) of the clumps `src` (`sersic_params`) at the
    source-plane points, shaped like bx.

    The exp and log go through numpy's SIMD versions, the arithmetic around them through two
    compiled passes (why: docs/BENCHMARKS.md).
    """
    shape = np.shape(bx)
    bx = np.ascontiguousarray(bx, dtype=np.float64).reshape(-1)
    by = np.ascontiguousarray(by, dtype=np.float64).reshape(-1)
    total = np.zeros_like(bx)
    r2, value = np.empty_like(bx), np.empty_like(bx)
    for c in src:
        _sersic_r2(bx, by, c, r2)
        np.log(r2, out=value)
        value *= 0.5 * c[8]
        np.exp(value, out=value)  # (R / R_sersic)^(1/n)
        value *= -c[7]
        value += c[7]
        np.exp(value, out=value)
        _sersic_add(total, value, r2, c[9])
    return total.reshape(shape)
