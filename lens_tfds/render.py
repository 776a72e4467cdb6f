"""Noiseless images: the renderer the datasets use, and the plain lenstronomy reference path.

Coordinates: arcsec, origin at the image centre, x along array columns and y along rows; the
pixel [i, j] has its centre at (x0 + j * dpix, y0 + i * dpix) with x0 = y0 = -(n - 1) / 2 * dpix.
Images are in counts/s per pixel: lenstronomy's surface brightness (counts/s/arcsec^2) times the
pixel area.

The fast path (`render`) makes the same physics as lenstronomy's `ImageModel` at supersampling
8 with the PSF on the supersampled grid (the converged render), but
- supersamples adaptively: every pixel at its centre first, then 2 x 2, 4 x 4 and 8 x 8 rays
  only where an error estimate asks for it (`Numerics`);
- traces each ray through the SIE, the sheet and the heavy subhalos in one compiled pass and
  evaluates the Sersic clumps with numpy (`lens_tfds.raytrace`, each formula checked against
  lenstronomy), and interpolates the field of the light subhalos from a coarse grid of nodes;
- keeps the last macro-only twin, which the light field's region and the example both need;
- applies the PSF and the pixel mean as a linear map: the first level through one separable
  matrix product, each refined pixel through a small local block.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
from lenstronomy.Data.imaging_data import ImageData
from lenstronomy.Data.psf import PSF
from lenstronomy.ImSim.image_model import ImageModel
from lenstronomy.LensModel.lens_model import LensModel
from lenstronomy.LightModel.light_model import LightModel
from lenstronomy.Util import kernel_util, util
from scipy import ndimage

from lens_tfds import raytrace
from lens_tfds.config import VariantConfig

PSF_TRUNCATION = 5.0  # in PSF sigmas, lenstronomy's default


@dataclasses.dataclass(frozen=True, kw_only=True)
class Numerics:
    """Settings of the fast renderer.

    levels: supersampling factors. Every pixel is sampled at levels[0] x levels[0] rays; a pixel
        moves up one level while its mean changes by more than `tolerance` x the brightest
        pixel. From the first level to the second an estimate stands in for that change: the
        midpoint rule's error (Laplacian / 24) for one ray a pixel, the spread of the rays for
        more. The PSF acts on the grid of the last level.
    light_mass: subhalos below this mass (M_sun), except the most massive, deflect through a
        field computed on nodes near the arcs and interpolated (Catmull-Rom) to the rays.
    field_step: spacing of the light field's nodes, in pixels.
    region_threshold: the light field is kept where the macro-only image exceeds this fraction of
        its maximum, grown by `region_grow` pixels; elsewhere there is no light to deflect.
    """

    levels: tuple[int, ...] = (1, 2, 4, 8)
    tolerance: float = 2e-4
    light_mass: float = 1e8
    region_threshold: float = 1e-3
    region_grow: int = 2
    field_step: int = 2

    def __post_init__(self):
        if any(b % a for a, b in zip(self.levels, self.levels[1:])) or self.levels[0] < 1:
            raise ValueError(f"each supersampling level must divide the next, got {self.levels}")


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


def deflection(x, y, lens: dict, subhalos: dict | None):
    """Total deflection (arcsec) at (x, y): SIE, the mass sheet and the subhalos.

    lens: SIE keys and `kappa_sheet`. subhalos: arrays `x`, `y`, `Rs`, `alpha_Rs` (or None).
    Returns (alpha_x, alpha_y) shaped like x.
    """
    x = np.asarray(x, dtype=np.float64)
    xf = np.ascontiguousarray(x.ravel())
    yf = np.ascontiguousarray(np.broadcast_to(np.asarray(y, dtype=np.float64), x.shape).ravel())
    ax, ay = np.empty_like(xf), np.empty_like(xf)
    raytrace.deflect(xf, yf, raytrace.sie_params(lens), _halos(subhalos), ax, ay)
    return ax.reshape(x.shape), ay.reshape(x.shape)


def surface_brightness(bx, by, source: dict):
    """Source surface brightness (counts/s/arcsec^2) at source-plane points (bx, by)."""
    return raytrace.sersic(np.asarray(bx, np.float64), np.asarray(by, np.float64), raytrace.sersic_params(source))


# --------------------------------------------------------------------------- fast renderer

@dataclasses.dataclass(frozen=True)
class _Grid:
    n: int
    dpix: float
    x0: float  # centre (arcsec) of pixel [0, 0] in x and in y; the ray tracer places the rays
    blur_low: np.ndarray  # (n, n*low): PSF and pixel mean of an image sampled at the first level
    blur_local: np.ndarray  # (2w+1, top): one top-level pixel block -> the 2w+1 pixels it reaches
    reach: int  # w, in pixels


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
    low, top = numerics.levels[0], numerics.levels[-1]
    blur = _psf_bin_matrix(n, dpix, top, fwhm)
    # The map is translation invariant: the column block of the centre pixel, cut to the rows it
    # reaches, is every pixel's. A block sampled at `low` is the top-level block repeated.
    centre = n // 2
    cols = blur[:, centre * top:(centre + 1) * top]
    rows = np.flatnonzero(np.abs(cols).sum(axis=1) > 0)
    reach = int(max(centre - rows.min(), rows.max() - centre))
    blur_local = blur[centre - reach:centre + reach + 1, centre * top:(centre + 1) * top]
    blur_low = blur.reshape(n, n * low, top // low).sum(axis=2)
    return _Grid(n, dpix, float(-(n - 1) / 2 * dpix), blur_low, blur_local, reach)


_TWIN_CACHE: list = []  # one entry: (key, macro-only image) of the last lens and source rendered


def _twin_key(grid: _Grid, lens: dict, source: dict):
    return (id(grid),) + tuple(float(lens[k]) for k in ("theta_E", "e1", "e2", "center_x", "center_y")) + tuple(
        np.asarray(source[k], np.float64).tobytes() for k in sorted(source))


def _split_subhalos(subhalos: dict | None, light_mass: float):
    """(heavy, light) catalogs: the most massive (element 0) and all above light_mass are heavy."""
    if subhalos is None or not len(subhalos["x"]):
        return None, None
    mass = subhalos.get("mass")
    heavy = np.ones(len(subhalos["x"]), bool) if mass is None else np.asarray(mass) >= light_mass
    heavy[0] = True
    pick = lambda m: {k: np.asarray(subhalos[k])[m] for k in ("x", "y", "Rs", "alpha_Rs")}  # noqa: E731
    return pick(heavy), (pick(~heavy) if (~heavy).any() else None)


def _light_field(grid: _Grid, light: dict, region: np.ndarray, step: int):
    """Deflection (arcsec) of the light subhalos on the nodes of a grid of `step` pixels from
    the centre of pixel 0 that the Catmull-Rom stencils of the `region` pixels reach; zero
    elsewhere. Returns (fx, fy), each (ceil(n / step) + 2) squared."""
    m = -(-grid.n // step) + 2
    coarse = np.zeros((m, m), bool)
    i, j = np.divmod(np.flatnonzero(region), grid.n)
    coarse[i // step, j // step] = True
    nodes = np.flatnonzero(ndimage.binary_dilation(coarse, np.ones((3, 3), bool), iterations=2))
    ni, nj = np.divmod(nodes, m)
    x0, d = grid.x0, grid.dpix * step
    fx, fy = np.zeros(m * m), np.zeros(m * m)
    fx[nodes], fy[nodes] = nfw_deflection(x0 + nj * d, x0 + ni * d, light["x"], light["y"], light["Rs"],
                                          light["alpha_Rs"])
    return fx.reshape(m, m), fy.reshape(m, m)


def _laplacian(sb: np.ndarray) -> np.ndarray:
    """5-point Laplacian (times the pixel area) of an image sampled at pixel centres."""
    p = np.pad(sb, 1, mode="edge")
    return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4 * sb


def _midpoint_error(sb: np.ndarray) -> np.ndarray:
    """Error estimate of pixel means taken from one ray per pixel: the midpoint rule misses
    d^2/24 of the Laplacian, here at its largest over each pixel's neighbours so that a feature
    between two centres flags both. (Adding that term back made the images worse: where it is
    large the image is not smooth on the pixel scale.)"""
    return ndimage.maximum_filter(np.abs(_laplacian(sb)) / 24, size=3, mode="nearest")


def render(config: VariantConfig, lens: dict, subhalos: dict | None, source: dict,
           numerics: Numerics = DEFAULT_NUMERICS) -> np.ndarray:
    """Noiseless, PSF-convolved image, (n, n) float64 in counts/s per pixel.

    lens: SIE keys plus optional `kappa_sheet`; subhalos: `x`, `y`, `Rs`, `alpha_Rs` (and
    `mass`, M_sun, which selects the interpolated light subhalos) arrays, or None; source:
    SERSIC_ELLIPSE arrays (see `lens_tfds.source`).
    """
    n, levels = config.num_pixels, numerics.levels
    grid = _grid(n, config.pixel_scale, config.psf_fwhm, numerics)
    heavy, light = _split_subhalos(subhalos, numerics.light_mass)
    smooth = subhalos is None and not lens.get("kappa_sheet", 0.0)
    key = _twin_key(grid, lens, source)
    cached = _TWIN_CACHE[0][1] if _TWIN_CACHE and _TWIN_CACHE[0][0] == key else None
    if smooth and cached is not None:
        return cached.copy()
    fx = fy = np.zeros((0, 0))
    region = np.zeros(n * n, bool)
    if light is not None:
        twin = cached if cached is not None else macro_image(config, lens, source, numerics)
        region = twin > numerics.region_threshold * twin.max()
        region = ndimage.binary_dilation(region, iterations=numerics.region_grow).ravel()
        fx, fy = _light_field(grid, light, region, numerics.field_step)
    sie, src = raytrace.sie_params(lens), raytrace.sersic_params(source)
    halos = _halos(heavy)

    def brightness(s, pixels):
        bx, by = np.empty((len(pixels), s * s)), np.empty((len(pixels), s * s))
        raytrace.trace_pixels(pixels, s, n, grid.x0, grid.dpix, sie, halos, fx, fy, grid.dpix * numerics.field_step,
                              region, bx, by)
        return raytrace.sersic(bx, by, src)

    low, top = levels[0], levels[-1]
    pixels = np.arange(n * n)
    sb0 = brightness(low, pixels)
    change = _midpoint_error(sb0.reshape(n, n)).ravel() if low == 1 else sb0.max(axis=1) - sb0.min(axis=1)
    low_image = sb0.reshape(n, n, low, low).transpose(0, 2, 1, 3).reshape(n * low, n * low)
    image = grid.blur_low @ low_image @ grid.blur_low.T
    up = lambda b, s: np.repeat(np.repeat(b.reshape(-1, s, s), top // s, 1), top // s, 2)  # noqa: E731
    mean = sb0.mean(axis=1)
    scale = numerics.tolerance * mean.max()
    # Each level refines a subset of the previous one, so the refined pixels are those of the
    # second level, and `where` points into them.
    refined = np.flatnonzero(change > scale)
    blocks = np.empty((len(refined), top, top))
    where = np.arange(len(refined))
    pixels = refined
    for s in levels[1:]:
        if not len(pixels):
            break
        sb = brightness(s, pixels)
        blocks[where] = up(sb, s)
        new_mean = sb.mean(axis=1)
        change = np.abs(new_mean - mean[pixels])
        mean[pixels] = new_mean
        keep = change > scale
        pixels, where = pixels[keep], where[keep]
    if len(refined):
        # Refined pixels add (their top-level block - their first-level block) through the
        # local PSF-and-bin map, into an image padded by its reach.
        k, w = grid.blur_local, grid.reach
        delta = k @ ((blocks - up(sb0[refined], low)) @ k.T)
        padded = np.zeros((n + 2 * w, n + 2 * w))
        i, j = np.divmod(refined, n)
        for a in range(2 * w + 1):  # refined pixels are distinct, so each shift adds without clashes
            for b in range(2 * w + 1):
                padded[i + a, j + b] += delta[:, a, b]
        image = image + padded[w:w + n, w:w + n]
    image = image * config.pixel_scale**2
    if smooth:
        _TWIN_CACHE[:] = [(key, image.copy())]
    return image


def macro_image(config: VariantConfig, lens: dict, source: dict,
                numerics: Numerics = DEFAULT_NUMERICS) -> np.ndarray:
    """The macro-only twin: the same lens without subhalos and sheet, counts/s per pixel."""
    smooth = {k: v for k, v in lens.items() if k != "kappa_sheet"}
    return render(config, smooth, None, source, numerics)


# --------------------------------------------------------------------------- reference path

def reference_image(config: VariantConfig, lens: dict, subhalos: dict | None, source: dict,
                    supersampling_factor: int = 8, supersampling_convolution: bool = True) -> np.ndarray:
    """The plain lenstronomy path: one LensModel with SIE, one NFW per subhalo and CONVERGENCE,
    and an ImageModel at uniform supersampling. Returns (n, n) counts/s per pixel."""
    n, dpix = config.num_pixels, config.pixel_scale
    x0 = -(n - 1) / 2 * dpix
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
                       source_model_class=LightModel(["SERSIC_ELLIPSE"] * k), kwargs_numerics=numerics)
    return model.image(kwargs_lens=kwargs, kwargs_source=kwargs_source)
