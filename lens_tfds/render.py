"""Noiseless images: the renderer the datasets use, and the plain lenstronomy reference path.

Coordinates: arcsec, origin at the image centre, x along array columns and y along rows; the
pixel [i, j] has its centre at (x0 + j * dpix, y0 + i * dpix) with x0 = y0 = -(n - 1) / 2 * dpix.
Images are in counts/s per pixel: lenstronomy's surface brightness (counts/s/arcsec^2) times the
pixel area.

The fast path (`render`) makes the same physics as lenstronomy's `ImageModel` with the PSF on
the supersampled grid, but
- sums the NFW deflections of all subhalos in one compiled loop (`nfw_deflection`, checked
  against lenstronomy's `NFW`), instead of one Python-level profile call per subhalo;
- supersamples adaptively: every pixel at `low` x `low` rays, and the pixels that carry light
  (above `threshold` of the brightest, grown by `grow` pixels) at `high` x `high` rays;
- applies the PSF and the pixel integration as one separable linear map on the fine grid.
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
    """Ray-shooting settings of the fast renderer.

    low: supersampling factor of every pixel. high: factor of the pixels that carry light.
    threshold: a pixel carries light if its low-resolution value exceeds this fraction of the
    brightest pixel; grow: that mask is dilated by this many pixels.
    """

    low: int = 2
    high: int = 8
    threshold: float = 1e-3
    grow: int = 1

    def __post_init__(self):
        if self.low < 1 or self.high % self.low:
            raise ValueError(f"need low >= 1 and high a multiple of low, got {self.low}, {self.high}")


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
                g = np.log(u / 2.0) + np.arccosh(1.0 / u) / np.sqrt(1.0 - u * u)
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
    low_x: np.ndarray  # (n*low, n*low) ray positions
    low_y: np.ndarray
    sub_offsets: np.ndarray  # (high^2, 2) offsets of the high rays inside a pixel
    pix_x: np.ndarray  # (n, n) pixel centres
    pix_y: np.ndarray
    blur: np.ndarray  # (n, n*high): PSF on the fine grid, then the pixel average, along one axis


def _sub_centers(n: int, dpix: float, s: int) -> np.ndarray:
    """1-d centres of the s sub-pixels of each of n pixels (arcsec)."""
    x0 = -(n - 1) / 2 * dpix
    return (x0 + dpix * (np.arange(n * s) // s) + dpix * ((np.arange(n * s) % s) + 0.5) / s - dpix / 2)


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
    low = _sub_centers(n, dpix, numerics.low)
    lx, ly = np.meshgrid(low, low)
    h = numerics.high
    off = (np.arange(h) + 0.5) / h * dpix - dpix / 2
    ox, oy = np.meshgrid(off, off)
    centres = -(n - 1) / 2 * dpix + dpix * np.arange(n)
    px, py = np.meshgrid(centres, centres)
    return _Grid(n, dpix, lx, ly, np.stack([ox.ravel(), oy.ravel()], axis=1), px, py,
                 _psf_bin_matrix(n, dpix, h, fwhm))


def _lensed(x, y, lens, subhalos, source):
    ax, ay = deflection(x, y, lens, subhalos)
    return surface_brightness(x - ax, y - ay, source)


def render(config: VariantConfig, lens: dict, subhalos: dict | None, source: dict,
           numerics: Numerics = DEFAULT_NUMERICS) -> np.ndarray:
    """Noiseless, PSF-convolved image, (n, n) float64 in counts/s per pixel.

    lens: SIE keys plus optional `kappa_sheet`; subhalos: `x`, `y`, `Rs`, `alpha_Rs` arrays or
    None; source: SERSIC_ELLIPSE arrays (see `lens_tfds.source`).
    """
    n, dpix, lo, hi = config.num_pixels, config.pixel_scale, numerics.low, numerics.high
    g = _grid(n, dpix, config.psf_fwhm, numerics)
    sb_low = _lensed(g.low_x, g.low_y, lens, subhalos, source)  # (n*lo, n*lo)
    pix_low = sb_low.reshape(n, lo, n, lo).mean(axis=(1, 3))
    active = pix_low > numerics.threshold * pix_low.max()
    if numerics.grow:
        active = ndimage.binary_dilation(active, iterations=numerics.grow)
    r = hi // lo
    fine = np.repeat(np.repeat(sb_low, r, axis=0), r, axis=1)
    rows, cols = np.nonzero(active)
    if len(rows) and hi > lo:
        x = g.pix_x[rows, cols][:, None] + g.sub_offsets[None, :, 0]
        y = g.pix_y[rows, cols][:, None] + g.sub_offsets[None, :, 1]
        sb_high = _lensed(x, y, lens, subhalos, source).reshape(-1, hi, hi)
        blocks = fine.reshape(n, hi, n, hi).transpose(0, 2, 1, 3)
        blocks[rows, cols] = sb_high
        fine = blocks.transpose(0, 2, 1, 3).reshape(n * hi, n * hi)
    return g.blur @ fine @ g.blur.T * dpix**2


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
