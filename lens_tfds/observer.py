"""The marginal ideal observer: how much of a subhalo's signal no smooth lens and source explain.

The stored `delta_chi2` is the evidence of an observer who knows the macro model and the source:
chi^2 between the noiseless substructure image and its macro-only twin. A real observer does not
know them, and part of the signal is absorbed by a slightly different smooth lens and source.
`delta_chi2_marginal` fits the smooth model (SIE, a uniform convergence sheet and every Sersic
clump; no subhalos) to the noiseless substructure image by weighted least squares
(`scipy.optimize.least_squares`), starting at the truth, and returns the chi^2 of the best fit:
the evidence that no smooth model can explain.

- Images: the project's renderer (`lens_tfds.render`), the one the datasets and `delta_chi2`
  use; the target is `lens_tfds.render_noiseless(example)`. At the start point the smooth model
  renders the twin exactly, so the start chi^2 is the stored `delta_chi2` and the fit can only
  lower it.
- Noise variance: the one of `delta_chi2` (`lens_tfds.noise.variance`): I_sub / t + sigma^2 per
  pixel, I_sub the noiseless substructure image, t the exposure time and sigma the example's
  stored Gaussian sigma (for correlated noise, the marginal variance).
- Fitted parameters, in lenstronomy's names: the SIE's `theta_E`, `center_x`, `center_y`, `e1`,
  `e2`; the sheet's `kappa_sheet` (centred on the SIE centre, as the renderer has it); per clump
  `amp`, `R_sersic`, `n_sersic`, `e1`, `e2`, `center_x`, `center_y`. With C clumps, 6 + 7 C.
- The sheet is exactly degenerate with theta_E and the source's scale (the mass-sheet
  transformation: kappa -> lambda kappa + 1 - lambda, source plane scaled by lambda about the
  lens centre leaves every image unchanged). The fit is still well posed (trust-region least
  squares handles the flat direction); it only means the fitted `kappa_sheet` alone means little.
- The renderer supersamples adaptively, so it is smooth in the parameters only piecewise: a pixel
  that changes its supersampling level moves by a small step (about 1e-3 of the arc signal). The
  finite-difference steps are chosen so that this rarely spoils a Jacobian, and the trust region
  rejects a step that it does spoil.
- Cost: one render (a few ms) per evaluation, 6 + 7 C per Jacobian; from the truth a fit takes
  10 to 40 Jacobians, 200 to 1300 renders: about 1 to 10 s of CPU on one core.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.optimize
import threadpoolctl

from lens_tfds import render
from lens_tfds.config import CONFIGS, VariantConfig, get_config
from lens_tfds.example import render_noiseless

LENS_FIT_KEYS = ("theta_E", "center_x", "center_y", "e1", "e2", "kappa_sheet")
SOURCE_FIT_KEYS = ("amp", "R_sersic", "n_sersic", "e1", "e2", "center_x", "center_y")

# Unit of each fitted parameter in the optimiser's coordinates (arcsec for angles; for amp and
# R_sersic, a fraction of the start value): the fit moves x = x_start + scale * z.
LENS_SCALE = {"theta_E": 1e-2, "center_x": 1e-2, "center_y": 1e-2, "e1": 1e-2, "e2": 1e-2, "kappa_sheet": 1e-2}
SOURCE_SCALE = {"amp": 1e-2, "R_sersic": 1e-2, "n_sersic": 5e-2, "e1": 1e-2, "e2": 1e-2,
                "center_x": 1e-2, "center_y": 1e-2}
RELATIVE_SCALE = ("amp", "R_sersic")
# Physical bounds: lenstronomy's Sersic b_n is linear in n and floored at n ~ 0.16, radii and the
# Einstein radius stay positive, ellipticities below the guards of the SIE and Sersic formulae.
LENS_BOUNDS = {"theta_E": (0.1, 3.0), "center_x": (-2.5, 2.5), "center_y": (-2.5, 2.5), "e1": (-0.5, 0.5),
               "e2": (-0.5, 0.5), "kappa_sheet": (-0.5, 0.5)}
SOURCE_BOUNDS = {"amp": (0.0, np.inf), "R_sersic": (1e-3, 10.0), "n_sersic": (0.25, 10.0), "e1": (-0.9, 0.9),
                 "e2": (-0.9, 0.9), "center_x": (-2.5, 2.5), "center_y": (-2.5, 2.5)}

# Forward-difference step in the optimiser's coordinates: 1e-5 arcsec for angles. Small enough
# that the Jacobian is the tangent (the images change on 1e-2 arcsec scales), large enough that a
# renderer step (a pixel changing supersampling level) rarely falls inside it.
DIFF_STEP = 1e-3
FTOL = XTOL = GTOL = 1e-10
MAX_NFEV = 200  # objective evaluations outside the Jacobians


def smooth_truth(example: dict) -> tuple[dict, dict]:
    """The smooth model of an example's macro-only twin: (lens, source) as float64.

    lens: `LENS_FIT_KEYS` (arcsec; `kappa_sheet` = 0, the twin has no sheet); source: arrays of
    `SOURCE_FIT_KEYS`, one entry per clump (arcsec, amp in counts/s/arcsec^2).
    """
    lens = {k: float(np.asarray(example["lens"][k], np.float64)) for k in LENS_FIT_KEYS if k != "kappa_sheet"}
    lens["kappa_sheet"] = 0.0
    source = {k: np.array(example["source"][k], dtype=np.float64, ndmin=1) for k in SOURCE_FIT_KEYS}
    return lens, source


def noise_variance(example: dict, image: np.ndarray) -> np.ndarray:
    """Per-pixel noise variance (counts/s)^2 of `delta_chi2`: image / t + sigma^2, with the
    example's stored exposure time t (s) and Gaussian sigma (counts/s); image is the noiseless
    substructure image (counts/s per pixel)."""
    t = float(np.asarray(example["noise"]["exposure_time"], np.float64))
    sigma = float(np.asarray(example["noise"]["sigma"], np.float64))
    return np.clip(image, 0, None) / t + sigma**2


def _pack(lens: dict, source: dict):
    """Start vector, scales and bounds, in the order lens keys then clump by clump."""
    x0, scale, lo, hi = [], [], [], []
    for k in LENS_FIT_KEYS:
        x0.append(lens[k])
        scale.append(LENS_SCALE[k])
        lo.append(LENS_BOUNDS[k][0])
        hi.append(LENS_BOUNDS[k][1])
    for c in range(len(source["amp"])):
        for k in SOURCE_FIT_KEYS:
            v = float(source[k][c])
            x0.append(v)
            scale.append(SOURCE_SCALE[k] * (abs(v) if k in RELATIVE_SCALE and v else 1.0))
            lo.append(SOURCE_BOUNDS[k][0])
            hi.append(SOURCE_BOUNDS[k][1])
    x0, lo, hi = np.array(x0), np.array(lo), np.array(hi)
    x0 = np.clip(x0, lo, hi)
    return x0, np.array(scale), lo, hi


def _unpack(x: np.ndarray, n_clumps: int) -> tuple[dict, dict]:
    nl = len(LENS_FIT_KEYS)
    lens = {k: float(x[i]) for i, k in enumerate(LENS_FIT_KEYS)}
    clumps = x[nl:].reshape(n_clumps, len(SOURCE_FIT_KEYS))
    return lens, {k: np.ascontiguousarray(clumps[:, i]) for i, k in enumerate(SOURCE_FIT_KEYS)}


def _geometry(config_name: str | None) -> VariantConfig:
    # All variants share the frame, PSF and redshifts (the renderer reads nothing else).
    return get_config(config_name) if config_name else next(iter(CONFIGS.values()))


def fit_smooth(target: np.ndarray, variance: np.ndarray, lens: dict, source: dict,
               config_name: str | None = None, *, diff_step: float = DIFF_STEP, max_nfev: int = MAX_NFEV,
               ftol: float = FTOL, xtol: float = XTOL, gtol: float = GTOL, x_scale=1.0, method="trf") -> dict:
    """Weighted least-squares fit of the smooth model (SIE, sheet, Sersic clumps) to an image.

    target: (n, n) noiseless image, counts/s per pixel; variance: (n, n), (counts/s)^2; lens,
    source: the start point (`smooth_truth`'s layout). Residuals are (target - model) / sqrt(
    variance) per pixel, the model rendered by `lens_tfds.render.render` without subhalos.
    diff_step: forward-difference step in the optimiser's units (`LENS_SCALE`, `SOURCE_SCALE`);
    max_nfev, ftol, xtol, gtol, x_scale, method: `scipy.optimize.least_squares`'s (max_nfev
    counts its steps, not the Jacobians' renders; method "lm" ignores the bounds, which the
    model then only clips).

    Returns a dict: `chi2` (dimensionless, sum of squared residuals at the best fit),
    `chi2_start` (the same at the start), `lens` and `source` (the best fit, same layout as the
    start), `nfev` (renders of the model in all, Jacobians included), `njev` (Jacobians),
    `converged` (scipy's status > 0: a tolerance was met, not the evaluation limit), `status`,
    `message` (scipy's), `n_params`.
    """
    config = _geometry(config_name)
    n_clumps = len(source["amp"])
    x0, scale, lo, hi = _pack(lens, source)
    weight = 1.0 / np.sqrt(np.asarray(variance, np.float64)).ravel()
    target = np.asarray(target, np.float64).ravel()
    calls = [0]

    def residuals(z):
        calls[0] += 1
        fl, fs = _unpack(np.clip(x0 + scale * z, lo, hi), n_clumps)
        return (target - render.render(config, fl, None, fs).ravel()) * weight

    r0 = residuals(np.zeros_like(x0))
    chi2_start = float(r0 @ r0)
    if chi2_start == 0.0:  # the start is exact: nothing to fit
        fit = scipy.optimize.OptimizeResult(x=np.zeros_like(x0), fun=r0, nfev=1, njev=0, status=1,
                                            message="the start point fits exactly")
    else:
        fit = scipy.optimize.least_squares(
            residuals, np.zeros_like(x0), jac="2-point",
            bounds=(-np.inf, np.inf) if method == "lm" else ((lo - x0) / scale, (hi - x0) / scale),
            method=method, x_scale=x_scale, diff_step=diff_step, ftol=ftol, xtol=xtol, gtol=gtol, max_nfev=max_nfev)
    chi2 = float(fit.fun @ fit.fun)
    best = fit.x
    if chi2 > chi2_start:  # never worse than the start (a spoilt last step cannot do this, but be sure)
        chi2, best = chi2_start, np.zeros_like(x0)
    fl, fs = _unpack(np.clip(x0 + scale * best, lo, hi), n_clumps)
    return {"chi2": chi2, "chi2_start": chi2_start, "lens": fl, "source": fs, "nfev": calls[0],
            "njev": int(fit.njev or 0), "converged": bool(fit.status > 0), "status": int(fit.status),
            "message": str(fit.message), "n_params": len(x0)}


def delta_chi2_marginal(example: dict, config_name: str | None = None, *, start: tuple[dict, dict] | None = None,
                        threads: int | None = 1, **fit_options) -> dict:
    """The marginal ideal observer's chi^2 for one example (a dict as the dataset stores it or as
    `lens_tfds.generate_example` returns it).

    Renders the noiseless image of the example's truth (`render_noiseless`: subhalos and sheet
    included) and fits the smooth model to it, from `start` (a (lens, source) pair as
    `smooth_truth` gives; default: the truth, `smooth_truth(example)`), with the variance of
    `delta_chi2` (`noise_variance`). `threads`: BLAS threads during the fit (None: leave as is).
    `fit_options` go to `fit_smooth`.

    Returns `fit_smooth`'s dict plus `delta_chi2_marginal` (= its `chi2`: dimensionless, the chi^2
    of the best smooth fit against the noiseless substructure image; 0 for a macro-only example
    fitted from the truth), `delta_chi2` (the example's stored value) and `wall_s` (seconds).
    From the truth, `chi2_start` equals the stored `delta_chi2` (to float32 rounding) and
    `delta_chi2_marginal` <= `chi2_start`.
    """
    t0 = time.perf_counter()
    with threadpoolctl.threadpool_limits(limits=threads, user_api="blas"):
        target = render_noiseless(example, config_name)
        lens, source = start if start is not None else smooth_truth(example)
        out = fit_smooth(target, noise_variance(example, target), lens, source, config_name, **fit_options)
    out["delta_chi2_marginal"] = out["chi2"]
    out["delta_chi2"] = float(np.asarray(example["delta_chi2"], np.float64))
    out["wall_s"] = time.perf_counter() - t0
    return out
