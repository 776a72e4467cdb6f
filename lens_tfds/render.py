"""Noiseless images: the renderer the datasets use, and the plain lenstronomy reference path.

Coordinates: the frame of `lens_tfds.config.pixel_centres` (arcsec, origin at the image centre,
x along array columns and y along rows). Images are in counts/s per pixel: lenstronomy's surface
brightness (counts/s/arcsec^2) times the pixel area.

The fast path (`render`) makes the same physics as lenstronomy's `ImageModel` at supersampling
8 with the PSF on the supersampled grid (the converged render), but
- supersamples adaptively: every pixel at its centre first, then 2 x 2, 4 x 4 and 8 x 8 rays
  only where an error estimate asks for it (`Numerics`);
- traces the pixel centres through the SIE, the sheet and the heavy subhalos in one compiled
  pass, with the light subhalos' field interpolated from coarse nodes (`lens_tfds.field`);
  the rays of refined pixels take the smooth part of that deflection from its cubic Taylor
  model on the neighbouring centres and only the heavy subhalos per ray; the Sersic clumps
  are evaluated with numpy (`lens_tfds.raytrace`, each formula checked against lenstronomy);
- applies the PSF and the pixel mean as a linear map: the first level through one separable
  matrix product, each refined pixel through a small local block.
"""
from __future__ import annotations

import dataclasses
import functools

import numba
import numpy as np
from lenstronomy.Data.imaging_data import ImageData
from lenstronomy.Data.psf import PSF
from lenstronomy.ImSim.image_model import ImageModel
from lenstronomy.LensModel.lens_model import LensModel
from lenstronomy.LightModel.light_model import LightModel
from lenstronomy.Util import kernel_util, util

from lens_tfds import field, noise, raytrace
from lens_tfds.config import VariantConfig, first_pixel_centre, pixel_centres

PSF_TRUNCATION = 5.0  # in PSF sigmas, lenstronomy's default


@dataclasses.dataclass(frozen=True, kw_only=True)
class Numerics:
    """Settings of the fast renderer (the dataset card, "Numerics", gives the reasons).

    levels: rays per pixel side, starting at 1 (the pixel centre); the PSF acts on the last grid.
    tolerance: one per step up, in units of the first-level image's mean over the pixels that
        set sigma (`noise.sigma_pixels`: the annulus, or the arc pixels for builder 2.x): a
        pixel moves up while its mean changes by more (for the first step, while the midpoint
        rule's error estimate, Laplacian / 24, exceeds it).
    subgrid_tolerance: below the last level, a pixel also moves up while the midpoint-rule error
        of its own rays exceeds this (same unit).
    light_mass: M_sun; lighter subhalos but the most massive deflect through `lens_tfds.field`.
    field_step: spacing of that field's nodes, pixels.
    exact_radius: pixels; within it of the SIE centre refined rays are traced in full, elsewhere
        their smooth deflection comes from a cubic Taylor model on the 5 x 5 pixel centres.
    """

    levels: tuple[int, ...] = (1, 2, 4, 8)
    tolerance: tuple[float, ...] = (2e-3, 2e-3, 4.8e-2)
    subgrid_tolerance: float = 1.2e-2
    light_mass: float = 1e8
    field_step: int = 2
    exact_radius: float = 8.0

    def __post_init__(self):
        if any(b % a for a, b in zip(self.levels, self.levels[1:])) or self.levels[0] != 1:
            raise ValueError(f"supersampling levels must start at 1 and each divide the next, got {self.levels}")
        if len(self.tolerance) != len(self.levels) - 1:
            raise ValueError(f"one tolerance per step up: {len(self.levels) - 1} for levels {self.levels}, "
                             f"got {self.tolerance}")


DEFAULT_NUMERICS = Numerics()


# --------------------------------------------------------------------------- deflections

_NO_HALOS = np.zeros((0, 4))


def nfw_deflection(x, y, center_x, center_y, Rs, alpha_Rs):
    """Summed deflection (arcsec) of NFW halos at the points (x, y) (arcsec).

    Same formula as lenstronomy's `NFW.derivatives` (Rs and alpha_Rs as there), summed over the
    halos. Returns (alpha_x, alpha_y), arrays shaped like x.
    """
    x = np.asarray(x, dtype=np.float64)
    xf = np.ascontiguousarray(x.ravel())
    yf = np.ascontiguousarray(np.asarray(y, dtype=np.float64).ravel())
    ax, ay = np.zeros_like(xf), np.zeros_like(xf)
    raytrace.nfw_sum(xf, yf, raytrace.nfw_params(center_x, center_y, Rs, alpha_Rs), ax, ay)
    return ax.reshape(x.shape), ay.reshape(x.shape)


def _halos(subhalos: dict | None) -> np.ndarray:
    if subhalos is None or not len(subhalos["x"]):
        return _NO_HALOS
    return raytrace.nfw_params(subhalos["x"], subhalos["y"], subhalos["Rs"], subhalos["alpha_Rs"])


def deflection(x, y, lens: dict, subhalos: dict | field.SubhaloField | None):
    """Total deflection (arcsec) at (x, y): SIE, the mass sheet and the subhalos.

    lens: SIE keys and `kappa_sheet`. subhalos: arrays `x`, `y`, `Rs`, `alpha_Rs`, each halo
    summed exactly; or their `SubhaloField` (`subhalo_field`), as the renderer deflects; or None.
    Returns (alpha_x, alpha_y) shaped like x.
    """
    x = np.asarray(x, dtype=np.float64)
    xf = np.ascontiguousarray(x.ravel())
    yf = np.ascontiguousarray(np.broadcast_to(np.asarray(y, dtype=np.float64), x.shape).ravel())
    ax, ay = np.empty_like(xf), np.empty_like(xf)
    if isinstance(subhalos, field.SubhaloField):
        raytrace.deflect(xf, yf, raytrace.sie_params(lens), _NO_HALOS, ax, ay)
        sx, sy = field.deflection(xf, yf, subhalos)
        ax, ay = ax + sx, ay + sy
    else:
        raytrace.deflect(xf, yf, raytrace.sie_params(lens), _halos(subhalos), ax, ay)
    return ax.reshape(x.shape), ay.reshape(x.shape)


_FIELD_CACHE: list = []  # one entry: (key, SubhaloField) of the last catalog


def subhalo_field(config: VariantConfig, subhalos: dict, numerics: Numerics = DEFAULT_NUMERICS) -> field.SubhaloField:
    """The `SubhaloField` the renderer deflects with, for a catalog with `x`, `y`, `Rs`,
    `alpha_Rs` (arcsec) and `mass` (M_sun). The last one is kept: the sheet, the Einstein radius
    and the image of one catalog share it."""
    key = (config.fov, config.pixel_scale, numerics.light_mass, numerics.field_step) + tuple(
        np.asarray(subhalos.get(k, ()), np.float64).tobytes() for k in ("x", "y", "Rs", "alpha_Rs", "mass"))
    if not _FIELD_CACHE or _FIELD_CACHE[0][0] != key:
        _FIELD_CACHE[:] = [(key, field.build(subhalos, config.fov / 2, numerics.field_step * config.pixel_scale,
                                             numerics.light_mass))]
    return _FIELD_CACHE[0][1]


def surface_brightness(bx, by, source: dict, major_axis: bool):
    """Source surface brightness (counts/s/arcsec^2) at source-plane points (bx, by), R_sersic
    along the semi-major axis if `major_axis` (`VariantConfig.sersic_major_axis`)."""
    return raytrace.sersic(np.asarray(bx, np.float64), np.asarray(by, np.float64),
                           raytrace.sersic_params(source, major_axis))


# --------------------------------------------------------------------------- fast renderer

@dataclasses.dataclass(frozen=True)
class _Grid:
    n: int
    dpix: float
    x0: float  # centre (arcsec) of pixel [0, 0] in x and in y; the ray tracer places the rays
    blur_low: np.ndarray  # (n, n): PSF and pixel mean of an image sampled at the pixel centres
    blur_local: dict  # level s -> (2w+1, s): one pixel's s x s rays -> the 2w+1 pixels it reaches


def _psf_bin_matrix(n: int, dpix: float, s: int, fwhm: float) -> np.ndarray:
    """(n, n*s) map: convolve a fine 1-d profile with lenstronomy's sampled Gaussian kernel
    (zero padding), then average each pixel's s sub-pixels."""
    kernel2d = kernel_util.kernel_gaussian(
        2 * max(round(PSF_TRUNCATION * util.fwhm2sigma(fwhm) / dpix * s), 1) + 1, dpix / s, fwhm)
    k1 = kernel2d.sum(axis=0)  # the sampled Gaussian is separable: its marginal is the 1-d kernel
    k1 = k1 / k1.sum()
    half = len(k1) // 2
    m = n * s
    conv = np.zeros((m, m))
    for offset in range(-half, half + 1):
        conv += np.eye(m, k=offset) * k1[half + offset]
    binning = np.kron(np.eye(n), np.full((1, s), 1.0 / s))
    return binning @ conv


@functools.lru_cache(maxsize=8)
def _grid(n: int, dpix: float, fwhm: float, numerics: Numerics) -> _Grid:
    top = numerics.levels[-1]
    blur = _psf_bin_matrix(n, dpix, top, fwhm)
    # The map is translation invariant: the column block of the centre pixel, cut to the rows it
    # reaches, is every pixel's.
    centre = n // 2
    cols = blur[:, centre * top:(centre + 1) * top]
    rows = np.flatnonzero(np.abs(cols).sum(axis=1) > 0)
    reach = int(max(centre - rows.min(), rows.max() - centre))
    local = blur[centre - reach:centre + reach + 1, centre * top:(centre + 1) * top]
    # s x s rays stand for the top-level block with each ray repeated: sum the columns it covers
    blur_local = {s: np.ascontiguousarray(local.reshape(len(local), s, top // s).sum(axis=2)) for s in numerics.levels}
    return _Grid(n, dpix, first_pixel_centre(n, dpix), blur.reshape(n, n, top).sum(axis=2), blur_local)


@numba.njit(cache=True, inline="always")
def _abs_laplacian(a, i, j):
    """|5-point Laplacian| of the 2-d array a at [i, j], edges repeated (unit spacing)."""
    n0, n1 = a.shape
    return abs(a[max(i - 1, 0), j] + a[min(i + 1, n0 - 1), j] + a[i, max(j - 1, 0)]
               + a[i, min(j + 1, n1 - 1)] - 4 * a[i, j])


@numba.njit(cache=True)
def _midpoint_error(sb: np.ndarray) -> np.ndarray:
    """Error estimate of pixel means taken from one ray per pixel: the midpoint rule misses
    d^2/24 of the Laplacian (5-point, edges repeated), here at its largest over each pixel's
    3 x 3 neighbours so that a feature between two centres flags both. (Adding that term back
    made the images worse: where it is large the image is not smooth on the pixel scale.)"""
    n0, n1 = sb.shape
    lap = np.empty_like(sb)
    for i in range(n0):
        for j in range(n1):
            lap[i, j] = _abs_laplacian(sb, i, j) / 24
    rows = np.empty_like(sb)  # the 3 x 3 maximum, one axis at a time
    for i in range(n0):
        for j in range(n1):
            rows[i, j] = max(lap[i, max(j - 1, 0)], lap[i, j], lap[i, min(j + 1, n1 - 1)])
    out = np.empty_like(sb)
    for i in range(n0):
        for j in range(n1):
            out[i, j] = max(rows[max(i - 1, 0), j], rows[i, j], rows[min(i + 1, n0 - 1), j])
    return out


@numba.njit(cache=True)
def _subgrid_error(sb, s):
    """Midpoint-rule error estimate of each pixel's mean from its s x s rays (rows of sb): the
    mean over its sub-cells of |5-point Laplacian| / 24 (edges repeated), as `_midpoint_error`
    does for the first level."""
    out = np.empty(sb.shape[0])
    for r in range(sb.shape[0]):
        rays = sb[r].reshape((s, s))
        acc = 0.0
        for a in range(s):
            for b in range(s):
                acc += _abs_laplacian(rays, a, b)
        out[r] = acc / (24 * s * s)
    return out


@numba.njit(cache=True)
def _add_refined(image, pixels, done, sb, first, k):
    """Add to the (n, n) image, for each flat pixel index with `done` set, k (its s x s rays sb
    - its first-level value first[pixel]) k^T: the change its refinement makes, spread over the
    2w+1 squared pixels the PSF reaches. k: (2w+1, s), the local PSF-and-bin map of one pixel
    sampled at s x s."""
    n = image.shape[0]
    w = (k.shape[0] - 1) // 2
    s = k.shape[1]
    tmp = np.empty((k.shape[0], s))
    for r in range(pixels.shape[0]):
        if not done[r]:
            continue
        i0 = pixels[r] // n - w
        j0 = pixels[r] % n - w
        f = first[pixels[r]]
        for a in range(k.shape[0]):
            for c in range(s):
                acc = 0.0
                for b in range(s):
                    acc += k[a, b] * (sb[r, b * s + c] - f)
                tmp[a, c] = acc
        for a in range(k.shape[0]):
            if not 0 <= i0 + a < n:
                continue
            for b in range(k.shape[0]):
                if not 0 <= j0 + b < n:
                    continue
                acc = 0.0
                for c in range(s):
                    acc += tmp[a, c] * k[b, c]
                image[i0 + a, j0 + b] += acc


@functools.lru_cache(maxsize=4)
def _exact_pixels(n: int, dpix: float, center_x: float, center_y: float, radius: float) -> np.ndarray:
    """Flat mask of the pixels whose centre lies within radius (arcsec) of the SIE centre; the
    twin and the substructure image of one lens share it (read-only)."""
    centre = pixel_centres(n, dpix)
    mask = (np.hypot(centre[None, :] - center_x, centre[:, None] - center_y) <= radius).ravel()
    mask.flags.writeable = False
    return mask


def render(config: VariantConfig, lens: dict, subhalos: dict | None, source: dict,
           numerics: Numerics = DEFAULT_NUMERICS) -> np.ndarray:
    """Noiseless, PSF-convolved image, (n, n) float64 in counts/s per pixel.

    lens: SIE keys plus optional `kappa_sheet`; subhalos: `x`, `y`, `Rs`, `alpha_Rs` (and
    `mass`, M_sun, which selects the interpolated light subhalos) arrays, or None; source:
    SERSIC_ELLIPSE arrays (see `lens_tfds.source`).
    """
    n, levels = config.num_pixels, numerics.levels
    grid = _grid(n, config.pixel_scale, config.psf_fwhm, numerics)
    fx = fy = np.zeros((0, 0))
    halos, fo, fd = _NO_HALOS, 0.0, 1.0
    if subhalos is not None and len(subhalos["x"]):
        sub = subhalo_field(config, subhalos, numerics)
        halos, fo, fd = sub.heavy, sub.origin, sub.spacing
        if len(sub.light):
            fx, fy = sub.fx, sub.fy
    sie, src = raytrace.sie_params(lens), raytrace.sersic_params(source, config.sersic_major_axis)
    smooth_x, smooth_y = np.empty((n + 4, n + 4)), np.empty((n + 4, n + 4))
    bx, by = np.empty(n * n), np.empty(n * n)
    raytrace.trace_centres(n, grid.x0, grid.dpix, sie, halos, fx, fy, fo, fd, smooth_x, smooth_y, bx, by)
    exact = _exact_pixels(n, grid.dpix, float(lens["center_x"]), float(lens["center_y"]),
                          numerics.exact_radius * grid.dpix)

    def brightness(s, pixels):
        bx, by = np.empty((len(pixels), s * s)), np.empty((len(pixels), s * s))
        raytrace.trace_pixels(pixels, s, n, grid.x0, grid.dpix, sie, halos, fx, fy, fo, fd, smooth_x, smooth_y,
                              exact, bx, by)
        return raytrace.sersic(bx, by, src)

    top = levels[-1]
    sb0 = raytrace.sersic(bx, by, src)
    change = _midpoint_error(sb0.reshape(n, n)).ravel()
    image = grid.blur_low @ sb0.reshape(n, n) @ grid.blur_low.T
    mean = sb0.copy()
    # tolerances in units of the signal that sets the noise, so the error stays a share of sigma
    region = image[noise.sigma_pixels(config, lens, image)]
    reference = region.mean() if len(region) and region.mean() > 0 else mean.max()
    pixels = np.flatnonzero(change > numerics.tolerance[0] * reference)
    for step, s in enumerate(levels[1:], start=1):
        if not len(pixels):
            break
        sb = brightness(s, pixels)
        new_mean = sb.mean(axis=1)
        # a pixel whose mean still moves goes on to the next level, which replaces these rays
        if s < top:
            keep = np.abs(new_mean - mean[pixels]) > numerics.tolerance[step] * reference
            keep |= _subgrid_error(sb, s) > numerics.subgrid_tolerance * reference
        else:
            keep = np.zeros(len(pixels), bool)
        mean[pixels] = new_mean
        _add_refined(image, pixels, ~keep, sb, sb0, grid.blur_local[s])
        pixels = pixels[keep]
    return image * config.pixel_scale**2


def macro_image(config: VariantConfig, lens: dict, source: dict,
                numerics: Numerics = DEFAULT_NUMERICS) -> np.ndarray:
    """The macro-only twin: the same lens without subhalos and sheet, counts/s per pixel."""
    smooth = {k: v for k, v in lens.items() if k != "kappa_sheet"}
    return render(config, smooth, None, source, numerics)


# --------------------------------------------------------------------------- reference path

def reference_image(config: VariantConfig, lens: dict, subhalos: dict | None, source: dict,
                    supersampling_factor: int = 8, supersampling_convolution: bool = True,
                    lens_light: dict | None = None) -> np.ndarray:
    """The plain lenstronomy path: one LensModel with SIE, one NFW per subhalo and CONVERGENCE,
    and an ImageModel at uniform supersampling. Returns (n, n) counts/s per pixel.

    `lens_light`: kwargs of one SERSIC_ELLIPSE, the deflector's own light (amp in counts/s/arcsec^2
    at R_sersic), added through the same ImageModel. The datasets hold none; real cutouts do."""
    n, dpix = config.num_pixels, config.pixel_scale
    x0 = first_pixel_centre(n, dpix)
    data = ImageData(image_data=np.zeros((n, n)), ra_at_xy_0=x0, dec_at_xy_0=x0,
                     transform_pix2angle=np.eye(2) * dpix)
    psf = PSF(psf_type="GAUSSIAN", fwhm=config.psf_fwhm, pixel_size=dpix, truncation=PSF_TRUNCATION)
    names = ["SIE"]
    kwargs = [{k: lens[k] for k in ("theta_E", "e1", "e2", "center_x", "center_y")}]
    nsub = 0 if subhalos is None else len(subhalos["x"])
    for i in range(nsub):
        names.append("NFW")
        kwargs.append({"Rs": subhalos["Rs"][i], "alpha_Rs": subhalos["alpha_Rs"][i],
                       "center_x": subhalos["x"][i], "center_y": subhalos["y"][i]})
    if lens.get("kappa_sheet", 0.0):
        names.append("CONVERGENCE")
        kwargs.append({"kappa": lens["kappa_sheet"], "ra_0": lens["center_x"], "dec_0": lens["center_y"]})
    k = len(source["amp"])
    kwargs_source = [{key: source[key][i] for key in ("amp", "R_sersic", "n_sersic", "e1", "e2",
                                                       "center_x", "center_y")} for i in range(k)]
    kernel_size = 2 * max(round(PSF_TRUNCATION * util.fwhm2sigma(config.psf_fwhm) / dpix), 1) + 1
    numerics = {"supersampling_factor": supersampling_factor,
                "supersampling_convolution": supersampling_convolution and supersampling_factor > 1,
                "supersampling_kernel_size": kernel_size}
    model = ImageModel(data, psf, lens_model_class=LensModel(names),
                       source_model_class=LightModel(["SERSIC_ELLIPSE"] * k, profile_kwargs_list=[
                           {"sersic_major_axis": config.sersic_major_axis}] * k),
                       lens_light_model_class=LightModel(["SERSIC_ELLIPSE"] if lens_light else []),
                       kwargs_numerics=numerics)
    return model.image(kwargs_lens=kwargs, kwargs_source=kwargs_source,
                       kwargs_lens_light=[lens_light] if lens_light else None,
                       lens_light_add=bool(lens_light))
