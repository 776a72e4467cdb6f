"""Noiseless images: the renderer the datasets use, and the plain lenstronomy reference path.

Coordinates: arcsec, origin at the image centre, x along array columns and y along rows; the
pixel [i, j] has its centre at (x0 + j * dpix, y0 + i * dpix) with x0 = y0 = -(n - 1) / 2 * dpix.
Images are in counts/s per pixel: lenstronomy's surface brightness (counts/s/arcsec^2) times the
pixel area.

The fast path (`render`) makes the same physics as lenstronomy's `ImageModel` at supersampling
8 with the PSF on the supersampled grid (the converged render), but
- supersamples adaptively: every pixel at 2 x 2 rays, then 4 x 4 and 8 x 8 only where an error
  estimate asks for it (`Numerics`);
- sums the NFW deflections of the heavy subhalos in one compiled loop (`nfw_deflection`, checked
  against lenstronomy's `NFW`) and interpolates the field of the light ones from pixel centres;
- shares the SIE deflections of the rays between an example's macro-only twin and its image;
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
from scipy import ndimage

from lens_tfds.config import VariantConfig

PSF_TRUNCATION = 5.0  # in PSF sigmas, lenstronomy's default


@dataclasses.dataclass(frozen=True, kw_only=True)
class Numerics:
    """Settings of the fast renderer.

    levels: supersampling factors. Every pixel is sampled at levels[0] x levels[0] rays; a pixel
        moves up one level while its mean changes by more than `tolerance` x the brightest
        pixel (from the first level to the second, the spread of its rays stands in for that
        change). The PSF acts on the grid of the last level.
    light_mass: subhalos below this mass (M_sun), except the most massive, deflect through a
        field computed at pixel centres near the arcs and interpolated (Catmull-Rom) to the rays.
    region_threshold: the light field is kept where the macro-only image exceeds this fraction of
        its maximum, grown by `region_grow` pixels; elsewhere there is no light to deflect.
    """

    levels: tuple[int, ...] = (2, 4, 8)
    tolerance: float = 2e-4
    light_mass: float = 1e8
    region_threshold: float = 1e-3
    region_grow: int = 2

    def __post_init__(self):
        if any(b % a for a, b in zip(self.levels, self.levels[1:])) or self.levels[0] < 1:
            raise ValueError(f"each supersampling level must divide the next, got {self.levels}")


DEFAULT_NUMERICS = Numerics()


# --------------------------------------------------------------------------- deflections

_LN_HALF = np.log(0.5)


@numba.njit(cache=True)
def _nfw_sum(x, y, cx, cy, rs, norm, ax, ay):
    for j in range(cx.shape[0]):
        for i in range(x.shape[0]):
            dx = x[i] - cx[j]
            dy = y[i] - cy[j]
            r = max(np.sqrt(dx * dx + dy * dy), 1e-8)
            u = max(r / rs[j], 1e-6)
            if u < 1.0:
                w = np.sqrt(1.0 - u * u)  # arccosh(1/u) = log((1 + w) / u)
                g = np.log(u / 2.0) + np.log((1.0 + w) / u) / w
            elif u > 1.0:
                g = np.log(u / 2.0) + np.arccos(1.0 / u) / np.sqrt(u * u - 1.0)
            else:
                g = 1.0 + np.log(0.5)
            f = norm[j] * g / (u * u)
            ax[i] += f * dx
            ay[i] += f * dy


def nfw_deflection(x, y, center_x, center_y, Rs, alpha_Rs):
    """Summed deflection (arcsec) of NFW halos at the points (x, y) (arcsec).

    Same formula as lenstronomy's `NFW.derivatives` (Rs and alpha_Rs as there), summed over the
    halos. Returns (alpha_x, alpha_y), arrays shaped like x.
    """
    x = np.asarray(x, dtype=np.float64)
    shape = x.shape
    xf = np.ascontiguousarray(x.ravel())
    yf = np.ascontiguousarray(np.asarray(y, dtype=np.float64).ravel())
    rs = np.maximum(np.asarray(Rs, dtype=np.float64).ravel(), 1e-7)
    # 4 rho0 Rs in lenstronomy's parametrisation: the deflection is norm * g(u) / u^2 * (dx, dy).
    norm = np.asarray(alpha_Rs, dtype=np.float64).ravel() / (rs * (1.0 + _LN_HALF))
    ax = np.zeros_like(xf)
    ay = np.zeros_like(xf)
    _nfw_sum(xf, yf, np.asarray(center_x, np.float64).ravel(), np.asarray(center_y, np.float64).ravel(),
             rs, norm, ax, ay)
    return ax.reshape(shape), ay.reshape(shape)


@functools.lru_cache(maxsize=None)
def _sie():
    return LensModel(["SIE"]).lens_model.func_list[0]


@functools.lru_cache(maxsize=None)
def _sersic():
    return LightModel(["SERSIC_ELLIPSE"]).func_list[0]


def deflection(x, y, lens: dict, subhalos: dict | None):
    """Total deflection (arcsec) at (x, y): SIE, the mass sheet and the subhalos.

    lens: SIE keys and `kappa_sheet`. subhalos: arrays `x`, `y`, `Rs`, `alpha_Rs` (or None).
    """
    ax, ay = _sie().derivatives(x, y, theta_E=lens["theta_E"], e1=lens["e1"], e2=lens["e2"],
                                center_x=lens["center_x"], center_y=lens["center_y"])
    kappa = lens.get("kappa_sheet", 0.0)
    if kappa:
        ax = ax + kappa * (x - lens["center_x"])
        ay = ay + kappa * (y - lens["center_y"])
    if subhalos is not None and len(subhalos["x"]):
        sx, sy = nfw_deflection(x, y, subhalos["x"], subhalos["y"], subhalos["Rs"], subhalos["alpha_Rs"])
        ax, ay = ax + sx, ay + sy
    return ax, ay


def surface_brightness(bx, by, source: dict):
    """Source surface brightness (counts/s/arcsec^2) at source-plane points (bx, by)."""
    sersic = _sersic()
    total = np.zeros_like(bx)
    for k in range(len(source["amp"])):
        total += sersic.function(bx, by, amp=source["amp"][k], R_sersic=source["R_sersic"][k],
                                 n_sersic=source["n_sersic"][k], e1=source["e1"][k], e2=source["e2"][k],
                                 center_x=source["center_x"][k], center_y=source["center_y"][k])
    return total


# --------------------------------------------------------------------------- fast renderer

@dataclasses.dataclass(frozen=True)
class _Grid:
    n: int
    dpix: float
    offsets: dict  # level -> (s*s, 2) offsets (arcsec) of the rays inside a pixel
    centres: np.ndarray  # (n*n, 2) pixel centres (arcsec), row-major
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
    offsets = {}
    for s in numerics.levels:
        off = (np.arange(s) + 0.5) / s * dpix - dpix / 2
        ox, oy = np.meshgrid(off, off)
        offsets[s] = np.stack([ox.ravel(), oy.ravel()], axis=1)
    c = -(n - 1) / 2 * dpix + dpix * np.arange(n)
    px, py = np.meshgrid(c, c)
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
    return _Grid(n, dpix, offsets, np.stack([px.ravel(), py.ravel()], axis=1), blur_low, blur_local, reach)


@numba.njit(cache=True)
def _catmull_rom(fx, fy, x0, d, xs, ys, ax, ay):
    n0, n1 = fx.shape
    wu = np.empty(4)
    wv = np.empty(4)
    for k in range(xs.shape[0]):
        u = (xs[k] - x0) / d
        v = (ys[k] - x0) / d
        j = int(np.floor(u))
        i = int(np.floor(v))
        for w, t in ((wu, u - j), (wv, v - i)):
            t2 = t * t
            t3 = t2 * t
            w[0] = 0.5 * (-t3 + 2.0 * t2 - t)
            w[1] = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
            w[2] = 0.5 * (-3.0 * t3 + 4.0 * t2 + t)
            w[3] = 0.5 * (t3 - t2)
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
        ax[k] += sx
        ay[k] += sy


class _Scene:
    """Deflections of one lens on the rays of any pixels at any level, computed once and reused:
    the macro-only twin and the substructure image of an example share the SIE part."""

    def __init__(self, grid: _Grid, lens: dict):
        self.grid, self.lens = grid, lens
        self._sie = {}  # level -> (alpha_x, alpha_y, done) over all pixels
        self.twins = {}  # source key -> macro-only image

    def rays(self, s: int, pixels: np.ndarray):
        """(len(pixels), s*s) ray positions (arcsec) of the given flat pixel indices."""
        c, off = self.grid.centres[pixels], self.grid.offsets[s]
        return c[:, None, 0] + off[None, :, 0], c[:, None, 1] + off[None, :, 1]

    def sie(self, s: int, pixels: np.ndarray):
        """SIE deflections (arcsec) on the rays of `pixels` at level s, computed once each."""
        n2 = self.grid.n ** 2
        if s not in self._sie:
            self._sie[s] = (np.empty((n2, s * s)), np.empty((n2, s * s)), np.zeros(n2, bool))
        ax, ay, done = self._sie[s]
        todo = pixels[~done[pixels]]
        if len(todo):
            done[todo] = True
            tx, ty = self.rays(s, todo)
            l = self.lens
            ax[todo], ay[todo] = _sie().derivatives(tx, ty, theta_E=l["theta_E"], e1=l["e1"], e2=l["e2"],
                                                    center_x=l["center_x"], center_y=l["center_y"])
        return ax[pixels], ay[pixels]


_SCENE_CACHE: list = []  # one entry: (key, scene)


def _scene(grid: _Grid, lens: dict) -> _Scene:
    key = (id(grid),) + tuple(float(lens[k]) for k in ("theta_E", "e1", "e2", "center_x", "center_y"))
    if _SCENE_CACHE and _SCENE_CACHE[0][0] == key:
        return _SCENE_CACHE[0][1]
    scene = _Scene(grid, lens)
    _SCENE_CACHE[:] = [(key, scene)]
    return scene


def _split_subhalos(subhalos: dict | None, light_mass: float):
    """(heavy, light) catalogs: the most massive (element 0) and all above light_mass are heavy."""
    if subhalos is None or not len(subhalos["x"]):
        return None, None
    mass = subhalos.get("mass")
    heavy = np.ones(len(subhalos["x"]), bool) if mass is None else np.asarray(mass) >= light_mass
    heavy[0] = True
    pick = lambda m: {k: np.asarray(subhalos[k])[m] for k in ("x", "y", "Rs", "alpha_Rs")}  # noqa: E731
    return pick(heavy), (pick(~heavy) if (~heavy).any() else None)


def _light_field(grid: _Grid, light: dict, region: np.ndarray):
    """Deflection (n, n) x 2 of the light subhalos at the pixel centres of `region` grown by the
    interpolation stencil; zero elsewhere."""
    n = grid.n
    nodes = np.flatnonzero(ndimage.binary_dilation(region, iterations=2))
    fx, fy = np.zeros(n * n), np.zeros(n * n)
    c = grid.centres[nodes]
    fx[nodes], fy[nodes] = nfw_deflection(c[:, 0], c[:, 1], light["x"], light["y"], light["Rs"], light["alpha_Rs"])
    return fx.reshape(n, n), fy.reshape(n, n)


def render(config: VariantConfig, lens: dict, subhalos: dict | None, source: dict,
           numerics: Numerics = DEFAULT_NUMERICS) -> np.ndarray:
    """Noiseless, PSF-convolved image, (n, n) float64 in counts/s per pixel.

    lens: SIE keys plus optional `kappa_sheet`; subhalos: `x`, `y`, `Rs`, `alpha_Rs` (and
    `mass`, M_sun, which selects the interpolated light subhalos) arrays, or None; source:
    SERSIC_ELLIPSE arrays (see `lens_tfds.source`).
    """
    n, levels = config.num_pixels, numerics.levels
    grid = _grid(n, config.pixel_scale, config.psf_fwhm, numerics)
    scene = _scene(grid, lens)
    heavy, light = _split_subhalos(subhalos, numerics.light_mass)
    kappa, cx, cy = lens.get("kappa_sheet", 0.0), lens["center_x"], lens["center_y"]
    field = region = None
    source_key = tuple(np.asarray(source[k], np.float64).tobytes() for k in sorted(source))
    if subhalos is None and not kappa and source_key in scene.twins:
        return scene.twins[source_key].copy()
    if light is not None:
        twin = scene.twins.get(source_key)
        if twin is None:
            twin = render(config, {k: v for k, v in lens.items() if k != "kappa_sheet"}, None, source, numerics)
        region = twin > numerics.region_threshold * twin.max()
        region = ndimage.binary_dilation(region, iterations=numerics.region_grow).ravel()
        field = _light_field(grid, light, region.reshape(n, n))

    def brightness(s, pixels):
        x, y = scene.rays(s, pixels)
        ax, ay = scene.sie(s, pixels)
        ax, ay = ax + kappa * (x - cx), ay + kappa * (y - cy)
        if heavy is not None:
            hx, hy = nfw_deflection(x, y, heavy["x"], heavy["y"], heavy["Rs"], heavy["alpha_Rs"])
            ax, ay = ax + hx, ay + hy
        if field is not None:
            inside = region[pixels]
            lx, ly = np.zeros(x[inside].size), np.zeros(x[inside].size)
            _catmull_rom(field[0], field[1], grid.centres[0, 0], grid.dpix, np.ascontiguousarray(x[inside].ravel()),
                         np.ascontiguousarray(y[inside].ravel()), lx, ly)
            ax[inside] += lx.reshape(-1, s * s)
            ay[inside] += ly.reshape(-1, s * s)
        return surface_brightness(x - ax, y - ay, source)

    low, top = levels[0], levels[-1]
    pixels = np.arange(n * n)
    sb0 = brightness(low, pixels)
    low_image = sb0.reshape(n, n, low, low).transpose(0, 2, 1, 3).reshape(n * low, n * low)
    image = grid.blur_low @ low_image @ grid.blur_low.T
    up = lambda b, s: np.repeat(np.repeat(b.reshape(-1, s, s), top // s, 1), top // s, 2)  # noqa: E731
    mean = sb0.mean(axis=1)
    scale = numerics.tolerance * mean.max()
    change = sb0.max(axis=1) - sb0.min(axis=1)
    refined, blocks = np.zeros(0, int), np.zeros((0, top, top))
    for s in levels[1:]:
        pixels = pixels[change > scale]
        if not len(pixels):
            break
        sb = brightness(s, pixels)
        keep = ~np.isin(refined, pixels)
        refined = np.concatenate([refined[keep], pixels])
        blocks = np.concatenate([blocks[keep], up(sb, s)])
        new_mean = sb.mean(axis=1)
        change = np.abs(new_mean - mean[pixels])
        mean[pixels] = new_mean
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
    if subhalos is None and not kappa:
        scene.twins[source_key] = image.copy()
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
