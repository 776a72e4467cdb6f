"""Figures of the paper for the `substructure` data (console script `lens-plots`).

Three figures after Diaz Rivero & Dvorkin (arXiv:1910.00015):

- ``fig1``: the simulation pipeline for one substructure example (paper Fig. 1): source surface
  brightness in the source plane, smooth (SIE) convergence and subhalo convergence in log10
  units, the noiseless lensed image and the observed (PSF, Poisson and Gaussian noise) image.
- ``grid``: a grid of observed images (paper Fig. 2), alternating macro-only and substructure
  examples, each titled with its label, m_high and delta_chi2.
- ``appendix``: the population statistics of Appendix A for a built config: f_sub against
  m_high (with the "reduced" f_sub, most massive subhalo removed), the number of subhalos in the
  0.6"-wide annulus about the Einstein ring (all, and 4e6 - 4e9 M_sun), and |r_high - theta_E|.

Each figure is a small function on numpy / dict inputs (examples as `lens_tfds.generate_example`
returns them or as `tfds.as_numpy` yields them); `main` is a thin argparse front end. TensorFlow
Datasets is imported only inside `load_examples`, which reads a built config.

Frame: `lens_tfds.config.pixel_centres` (arcsec, origin at the image centre, x along columns, y
along rows). Images are drawn with ``origin="lower"`` so that y increases upwards.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from lens_common.cli import UsageError, fail  # noqa: E402  (one usage error for every tool)

ANNULUS_HALF_WIDTH = 0.3  # arcsec: the paper's 0.6"-wide annulus about the Einstein ring
ANNULUS_MASS_RANGE = (4e6, 4e9)  # M_sun: the paper's grey histogram
SOURCE_HALF_WIDTH = 0.75  # arcsec: half side of the source-plane panel (holds source and caustic)
SOURCE_DECADES = 3.0  # the source panel is log-scaled over this many decades below its peak
SOURCE_PIXELS = 250
PERCENTILES = (2.5, 16.0, 50.0, 84.0, 97.5)




# --------------------------------------------------------------------------- helpers

def _config(config):
    from lens_tfds.config import get_config
    return get_config(config) if isinstance(config, str) else config


def _extent(config):
    half = config.fov / 2
    return [-half, half, -half, half]


def _lenstronomy_lens_kwargs(lens: dict) -> dict:
    return {k: float(lens[k]) for k in ("theta_E", "e1", "e2", "center_x", "center_y")}


def convergence_maps(example: dict, config) -> tuple[np.ndarray, np.ndarray]:
    """(smooth, subhalos): convergence on the pixel centres, (n, n) each, by lenstronomy.

    smooth is the SIE alone; subhalos is the sum of the NFW subhalos, without the negative mass
    sheet (a uniform -kappa_sheet, as in the paper's Fig. 1, which omits it too).
    """
    from lenstronomy.LensModel.lens_model import LensModel

    from lens_tfds.config import pixel_centres
    from lens_tfds.example import _truth, subhalo_lens_params

    config = _config(config)
    c = pixel_centres(config.num_pixels, config.pixel_scale)
    x, y = np.meshgrid(c, c)
    lens, _, _ = _truth(example, config)
    smooth = LensModel(["SIE"]).kappa(x, y, [_lenstronomy_lens_kwargs(lens)])
    sub = np.zeros_like(x)
    cat = example["subhalos"]
    if len(cat["mass"]):
        p = subhalo_lens_params(config, np.asarray(cat["mass"], np.float64), cat["x"], cat["y"])
        nfw = LensModel(["NFW"])
        for rs, a, cx, cy in zip(p["Rs"], p["alpha_Rs"], p["x"], p["y"]):
            sub += nfw.kappa(x, y, [{"Rs": rs, "alpha_Rs": a, "center_x": cx, "center_y": cy}])
    return smooth, sub


def source_map(example: dict, config, half_width: float = SOURCE_HALF_WIDTH,
               n: int = SOURCE_PIXELS) -> tuple[np.ndarray, list]:
    """Source surface brightness (counts/s/arcsec^2) on an n x n source-plane grid of half side
    `half_width` (arcsec) about the source-plane origin; returns (map, extent)."""
    from lens_tfds import render
    from lens_tfds.example import _truth

    config = _config(config)
    c = (np.arange(n) + 0.5) / n * 2 * half_width - half_width
    bx, by = np.meshgrid(c, c)
    _, _, src = _truth(example, config)
    return (render.surface_brightness(bx, by, src, config.sersic_major_axis),
            [-half_width, half_width, -half_width, half_width])


def smooth_caustics(example: dict, config):
    """Critical curves and caustics (lists of (x, y) arrays) of the smooth SIE, or [] if
    lenstronomy cannot trace them."""
    try:
        from lenstronomy.LensModel.lens_model import LensModel
        from lenstronomy.LensModel.lens_model_extensions import LensModelExtensions

        from lens_tfds.example import _truth

        config = _config(config)
        lens, _, _ = _truth(example, config)
        ext = LensModelExtensions(LensModel(["SIE"]))
        ra_crit, dec_crit, ra_caus, dec_caus = ext.critical_curve_caustics(
            [_lenstronomy_lens_kwargs(lens)], compute_window=config.fov, grid_scale=config.pixel_scale / 4,
            center_x=float(lens["center_x"]), center_y=float(lens["center_y"]))
        return list(zip(ra_caus, dec_caus))
    except Exception:  # pragma: no cover - the caustics are decoration only
        return []


def _colorbar(fig, ax, im, label):
    cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    cb.set_label(label, fontsize=8)
    cb.ax.tick_params(labelsize=7)
    return cb


def _robust_limits(image, lo=0.5, hi=99.8):
    a = np.asarray(image, np.float64)
    vmin, vmax = np.percentile(a, [lo, hi])
    if vmax <= vmin:
        vmax = vmin + 1e-12
    return float(vmin), float(vmax)


def _mark(ax, example, config, band: bool = True, high: bool = True):
    """Dashed circles theta_E +- ring_band about the lens centre, and a circle on the most
    massive subhalo."""
    lens = example["lens"]
    cx, cy, te = float(lens["center_x"]), float(lens["center_y"]), float(lens["theta_E"])
    if band:
        for r in (te - config.ring_band, te + config.ring_band):
            ax.add_patch(Circle((cx, cy), r, fill=False, ls="--", lw=0.8, color="white", alpha=0.8))
        ax.plot([cx], [cy], marker="+", color="white", ms=6, mew=1)
    if high and int(example["label"]):
        ax.add_patch(Circle((float(example["x_high"]), float(example["y_high"])), 0.15, fill=False,
                            lw=1.3, color="cyan"))


def _fmt_mass(m: float) -> str:
    if m <= 0:
        return "0"
    e = int(np.floor(np.log10(m)))
    return f"{m / 10**e:.1f}e{e}"


# --------------------------------------------------------------------------- Fig. 1

def plot_pipeline(example: dict, config, out: str, dpi: int = 110) -> str:
    """Paper Fig. 1 for one substructure example: five panels in a row, written to `out` (PNG).

    Panels: source surface brightness (source plane, with the smooth caustics), log10 smooth
    convergence, log10 subhalo convergence (sheet omitted), noiseless lensed image and observed
    image. The dashed circles are theta_E +- ring_band (0.25") about the lens centre, the cyan
    circle the most massive subhalo.
    """
    from lens_tfds import render_noiseless

    config = _config(config)
    smooth, sub = convergence_maps(example, config)
    sb, sb_extent = source_map(example, config)
    noiseless = render_noiseless(example, config.name)
    observed = np.asarray(example["image"])[..., 0]
    ext = _extent(config)

    fig, axes = plt.subplots(1, 5, figsize=(21, 4.4), constrained_layout=True)
    # 1. source
    ax = axes[0]
    peak = float(sb.max())
    im = ax.imshow(np.maximum(sb, peak * 10**-SOURCE_DECADES), origin="lower", extent=sb_extent, cmap="inferno",
                   norm=LogNorm(vmin=peak * 10**-SOURCE_DECADES, vmax=peak))
    for xc, yc in smooth_caustics(example, config):
        ax.plot(xc, yc, color="white", lw=0.6, alpha=0.7)
    ax.set_xlim(sb_extent[:2])
    ax.set_ylim(sb_extent[2:])
    n_clumps = len(example["source"]["amp"])
    ax.set_title(f"source: {n_clumps} Sersic clump{'s' if n_clumps > 1 else ''} (source plane, log)\n"
                 "white: caustic of the smooth SIE", fontsize=9)
    _colorbar(fig, ax, im, r"surface brightness [counts s$^{-1}$ arcsec$^{-2}$]")
    # 2. smooth convergence
    ax = axes[1]
    log_s = np.log10(np.maximum(smooth, 1e-12))
    im = ax.imshow(log_s, origin="lower", extent=ext, cmap="viridis",
                   vmin=np.floor(10 * log_s.min()) / 10, vmax=min(log_s.max(), 1.0))
    _mark(ax, example, config, high=False)
    lens = example["lens"]
    ax.set_title(f"smooth SIE: centre ({float(lens['center_x']):.2f}, {float(lens['center_y']):.2f}), "
                 f"e = ({float(lens['e1']):.2f}, {float(lens['e2']):.2f})", fontsize=9)
    _colorbar(fig, ax, im, r"$\log_{10}\,\kappa_{\rm SIE}$")
    # 3. subhalo convergence
    ax = axes[2]
    if sub.max() > 0:
        log_k = np.log10(np.maximum(sub, sub.max() * 1e-6))
        vmin = max(np.percentile(log_k, 1), log_k.max() - 4)
        im = ax.imshow(log_k, origin="lower", extent=ext, cmap="magma", vmin=vmin, vmax=log_k.max())
        _colorbar(fig, ax, im, r"$\log_{10}\,\kappa_{\rm sub}$")
    _mark(ax, example, config)
    ax.set_title(f"subhalos: N = {int(example['n_sub'])}, m_high = {_fmt_mass(float(example['m_high']))} "
                 f"M$_\\odot$\n(sheet $\\kappa$ = {float(lens['kappa_sheet']):.1e} not shown)", fontsize=9)
    # 4. noiseless image
    ax = axes[3]
    vmax = float(noiseless.max())
    im = ax.imshow(noiseless, origin="lower", extent=ext, cmap="afmhot", vmin=0, vmax=vmax)
    _mark(ax, example, config)
    ax.set_title("lensed image, noiseless (PSF 0.07\")", fontsize=10)
    _colorbar(fig, ax, im, r"counts s$^{-1}$ pixel$^{-1}$")
    # 5. observed
    ax = axes[4]
    vmin, _ = _robust_limits(observed)  # same upper limit as the noiseless panel, for comparison
    im = ax.imshow(observed, origin="lower", extent=ext, cmap="afmhot", vmin=min(vmin, 0), vmax=vmax)
    _mark(ax, example, config)
    nz = example["noise"]
    t_exp = float(nz["exposure_time"])
    corr = float(nz["correlation_length"])
    ax.set_title(f"observed: Poisson {t_exp:.0f} s + {100 * float(nz['p']):.0f}% Gaussian"
                 + (f", L = {corr:g}\"" if corr else "")
                 + f"\n$\\Delta\\chi^2$ = {float(example['delta_chi2']):.3g}", fontsize=9)
    _colorbar(fig, ax, im, r"counts s$^{-1}$ pixel$^{-1}$")
    for ax in axes:
        ax.set_xlabel('x ["]', fontsize=9)
        ax.set_ylabel('y ["]', fontsize=9)
        ax.tick_params(labelsize=8)
        ax.set_aspect("equal")
    fig.suptitle(f"{config.name}, seed {int(example['seed'])}: dashed = $\\theta_E \\pm$ {config.ring_band:g}\" "
                 "about the lens centre, cyan = most massive subhalo", fontsize=10)
    return _save(fig, out, dpi)


# --------------------------------------------------------------------------- Fig. 2

def plot_grid(examples: list[dict], out: str, ncols: int = 4, dpi: int = 100, title: str | None = None) -> str:
    """Paper Fig. 2: observed images of `examples` in a grid, each titled with its label,
    m_high and delta_chi2; axes omitted (each panel is the 5" x 5" field)."""
    if not examples:
        raise UsageError("no examples to plot")
    ncols = max(1, min(ncols, len(examples)))
    nrows = -(-len(examples) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.6 * ncols, 2.85 * nrows), squeeze=False,
                             constrained_layout=True)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, ex in zip(axes.ravel(), examples):
        img = np.asarray(ex["image"])[..., 0]
        vmin, vmax = _robust_limits(img)
        ax.imshow(img, origin="lower", cmap="afmhot", vmin=min(vmin, 0), vmax=vmax, interpolation="nearest")
        if int(ex["label"]):
            t = (f"substructure (label 1)\nm_high={_fmt_mass(float(ex['m_high']))}, "
                 f"$\\Delta\\chi^2$={float(ex['delta_chi2']):.3g}")
        else:
            t = "macro-only (label 0)\nm_high=0, $\\Delta\\chi^2$=0"
        ax.set_title(t, fontsize=8, color="C3" if int(ex["label"]) else "black")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, out, dpi)


# --------------------------------------------------------------------------- Appendix A

def appendix_statistics(examples, annulus_half_width: float = ANNULUS_HALF_WIDTH,
                        mass_range=ANNULUS_MASS_RANGE) -> dict[str, np.ndarray]:
    """Per substructure example (macro-only ones are skipped): arrays of

    m_high, f_sub, f_sub_reduced (sum of masses without the most massive, over M_host), n_sub,
    n_annulus (subhalos with |r - theta_E| <= annulus_half_width, r about the lens centre),
    n_annulus_range (those of them with mass_range[0] <= m <= mass_range[1]), r_high_offset
    (|r_high - theta_E|), fsub_above (m_high >= f_sub target * M_host: True where the most
    massive subhalo alone exceeds the target; the paper's "reduced" markers for f_sub-bound).
    """
    from lens_tfds.config import VariantConfig

    target = VariantConfig.__dataclass_fields__["fsub_target"].default
    rows = []
    for ex in examples:
        if not int(ex["label"]):
            continue
        lens, cat = ex["lens"], ex["subhalos"]
        mass = np.asarray(cat["mass"], np.float64)
        cx, cy, te = float(lens["center_x"]), float(lens["center_y"]), float(lens["theta_E"])
        m_host = float(lens["M_host"])
        r = np.hypot(np.asarray(cat["x"], np.float64) - cx, np.asarray(cat["y"], np.float64) - cy)
        inside = np.abs(r - te) <= annulus_half_width
        in_range = inside & (mass >= mass_range[0]) & (mass <= mass_range[1])
        m_high = float(ex["m_high"])
        r_high = np.hypot(float(ex["x_high"]) - cx, float(ex["y_high"]) - cy)
        rows.append((m_high, float(ex["f_sub"]), (mass.sum() - mass.max()) / m_host if len(mass) else 0.0,
                     len(mass), int(inside.sum()), int(in_range.sum()), abs(r_high - te),
                     m_high >= target * m_host))
    names = ("m_high", "f_sub", "f_sub_reduced", "n_sub", "n_annulus", "n_annulus_range", "r_high_offset",
             "fsub_above")
    cols = list(zip(*rows)) if rows else [[] for _ in names]
    dtypes = (float, float, float, int, int, int, float, bool)
    return {n: np.asarray(c, dtype=t) for n, c, t in zip(names, cols, dtypes)}


def summarize(stats: dict[str, np.ndarray]) -> dict:
    """Medians, percentiles (2.5, 16, 50, 84, 97.5) and ranges of the appendix statistics."""
    out = {"n_examples": int(len(stats["m_high"]))}
    for key in ("m_high", "f_sub", "f_sub_reduced", "n_sub", "n_annulus", "n_annulus_range", "r_high_offset"):
        a = np.asarray(stats[key], np.float64)
        if not len(a):
            continue
        p = np.percentile(a, PERCENTILES)
        out[key] = {"median": float(p[2]), "p16": float(p[1]), "p84": float(p[3]), "p2.5": float(p[0]),
                    "p97.5": float(p[4]), "min": float(a.min()), "max": float(a.max()), "mean": float(a.mean())}
    return out


def format_summary(summary: dict, config_name: str = "", split: str = "") -> str:
    """A short text version of `summarize` for the dataset card."""
    head = f"{config_name} {split}: " if config_name else ""
    lines = [f"{head}{summary['n_examples']} substructure examples"]
    labels = {"m_high": ("m_high [M_sun]", "{:.3g}"), "f_sub": ("f_sub", "{:.4g}"),
              "f_sub_reduced": ("f_sub without most massive", "{:.4g}"), "n_sub": ("N_sub", "{:.0f}"),
              "n_annulus": (f"N in |r - theta_E| <= {ANNULUS_HALF_WIDTH:g}\"", "{:.0f}"),
              "n_annulus_range": (f"  of them {ANNULUS_MASS_RANGE[0]:.0e}-{ANNULUS_MASS_RANGE[1]:.0e} M_sun",
                                  "{:.0f}"),
              "r_high_offset": ("|r_high - theta_E| [arcsec]", "{:.3f}")}
    for key, (label, f) in labels.items():
        s = summary.get(key)
        if s is None:
            continue
        lines.append(f"  {label:<34} median {f.format(s['median'])}, 16-84% [{f.format(s['p16'])}, "
                     f"{f.format(s['p84'])}], range [{f.format(s['min'])}, {f.format(s['max'])}]")
    return "\n".join(lines)


def _percentile_lines(ax, values, color="red"):
    if not len(values):
        return
    p = np.percentile(values, PERCENTILES)
    for q, style in zip(p, (":", "--", "-", "--", ":")):
        ax.axvline(q, color=color, ls=style, lw=1.1)


def plot_appendix(stats: dict[str, np.ndarray], out: str, population: str = "", title: str | None = None,
                  dpi: int = 100) -> str:
    """Paper Appendix A (Figs. 7-9): f_sub vs m_high with the reduced f_sub; histograms of the
    annulus counts (all, and in the mass range) with 50th, 16/84th and 2.5/97.5th percentiles in
    red; histogram of |r_high - theta_E|."""
    m, f, fr = stats["m_high"], stats["f_sub"], stats["f_sub_reduced"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3), constrained_layout=True)
    ax = axes[0]
    if population == "fsub":
        from lens_tfds.config import VariantConfig

        fields = VariantConfig.__dataclass_fields__
        t, tol = 100 * fields["fsub_target"].default, 100 * fields["fsub_tolerance"].default
        ax.axhspan(t - tol, t + tol, color="0.8", zorder=0, label=f"target {t:g} $\\pm$ {tol:g} %")
    ax.scatter(m, 100 * f, s=10, color="C0", label=r"$f_{\rm sub}$", alpha=0.7, lw=0)
    reduced = fr > 0
    if population == "fsub":
        reduced &= stats["fsub_above"]
    if reduced.any():
        ax.scatter(m[reduced], 100 * fr[reduced], s=12, color="C1", marker="x", lw=0.8, alpha=0.8,
                   label=r"reduced (most massive removed)")
    ax.set_xscale("log")
    if len(f) and (f > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel(r"$m_{\rm high}$ [M$_\odot$]")
    ax.set_ylabel(r"$f_{\rm sub}$ [%]")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(r"mass fraction in substructure vs $m_{\rm high}$", fontsize=10)

    ax = axes[1]
    na, nr = stats["n_annulus"], stats["n_annulus_range"]
    top = int(max(na.max() if len(na) else 1, 1))
    bins = np.arange(-0.5, top + 1.5, max(1, int(np.ceil((top + 1) / 40))))
    ax.hist(na, bins=bins, color="C0", alpha=0.6, label="all subhalos")
    ax.hist(nr, bins=bins, color="gray", alpha=0.6,
            label=f"{ANNULUS_MASS_RANGE[0]:.0e} - {ANNULUS_MASS_RANGE[1]:.0e} M$_\\odot$")
    _percentile_lines(ax, na, "red")
    _percentile_lines(ax, nr, "black")
    ax.set_xlabel(f"subhalos with $|r - \\theta_E| \\leq$ {ANNULUS_HALF_WIDTH:g}\"")
    ax.set_ylabel("images")
    ax.legend(fontsize=8)
    ax.set_title(f"subhalos in the {2 * ANNULUS_HALF_WIDTH:g}\"-wide annulus about the ring\n"
                 "percentiles 50 (solid), 16/84 (dashed), 2.5/97.5 (dotted): red all, black grey",
                 fontsize=9)

    ax = axes[2]
    ax.hist(stats["r_high_offset"], bins=np.linspace(0, 0.3, 31), color="C0", alpha=0.8)
    ax.set_xlabel(r"$|r_{\rm high} - \theta_E|$ [arcsec]")
    ax.set_ylabel("images")
    ax.set_title("distance of the most massive subhalo to the ring", fontsize=10)
    fig.suptitle(title or f"Appendix A statistics ({len(m)} substructure images)", fontsize=11)
    return _save(fig, out, dpi)


# --------------------------------------------------------------------------- I/O

def _save(fig, out: str, dpi: int) -> str:
    parent = os.path.dirname(os.path.abspath(out))
    try:
        os.makedirs(parent, exist_ok=True)
        fig.savefig(out, dpi=dpi)
    except OSError as e:
        raise UsageError(f"cannot write {out}: {e.strerror or e}") from None
    finally:
        plt.close(fig)
    return out


def load_examples(config_name: str, data_dir: str, split: str = "train", max_examples: int | None = None):
    """Examples (numpy dicts) of a built config, read with tensorflow_datasets."""
    from lens_common.built import DataError, check_built

    if not data_dir:
        raise UsageError("appendix needs --data_dir, the folder of a built config")
    try:
        check_built(config_name, data_dir)
    except DataError as e:
        raise UsageError(str(e)) from None
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow_datasets as tfds

    import lens_tfds  # noqa: F401  (registers the builder)

    try:
        ds = tfds.load(f"substructure/{config_name}", data_dir=data_dir, split=split, download=False)
    except (AssertionError, ValueError, FileNotFoundError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UsageError(f"cannot read split {split!r} of config {config_name!r} in {data_dir}: {msg}") from None
    if max_examples:
        ds = ds.take(max_examples)
    return list(tfds.as_numpy(ds))


def _generate(config_name: str, split: str, indices) -> list[dict]:
    from lens_tfds import generate_example

    return [generate_example(config_name, split, i) for i in indices]


# --------------------------------------------------------------------------- CLI

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lens-plots", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="{fig1,grid,appendix}")

    f = sub.add_parser("fig1", help="paper Fig. 1: the simulation pipeline for one substructure example")
    f.add_argument("--config", required=True, help="config name, e.g. nsub_p01")
    f.add_argument("--split", default="train", help="split (default train)")
    f.add_argument("--index", type=int, default=1, help="example index; odd = substructure (default 1)")
    f.add_argument("--out", required=True, help=OUT_HELP.format("fig1"))
    f.add_argument("--dpi", type=int, default=110)

    g = sub.add_parser("grid", help="paper Fig. 2: a grid of observed images, alternating classes")
    g.add_argument("--config", required=True)
    g.add_argument("--split", default="train")
    g.add_argument("--start", type=int, default=0, help="first example index (default 0)")
    g.add_argument("--n", type=int, default=16, help="number of images (default 16)")
    g.add_argument("--ncols", type=int, default=4)
    g.add_argument("--out", required=True, help=OUT_HELP.format("grid"))
    g.add_argument("--dpi", type=int, default=100)

    a = sub.add_parser("appendix", help="paper Appendix A: population statistics of a built config")
    a.add_argument("--config", required=True)
    a.add_argument("--data_dir", required=True, help="TFDS data_dir holding the built config")
    a.add_argument("--split", default="train")
    a.add_argument("--max_examples", type=int, default=None, help="read at most this many examples")
    a.add_argument("--out", required=True, help=OUT_HELP.format("appendix"))
    a.add_argument("--summary_json", default=None, help="also write the summary statistics as JSON")
    a.add_argument("--dpi", type=int, default=100)
    return p


def _check(args):
    from lens_tfds.config import get_config
    from lens_tfds.example import SPLIT_OFFSETS

    try:
        config = get_config(args.config)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.split not in SPLIT_OFFSETS:
        raise UsageError(f"unknown split {args.split!r}; splits are {', '.join(SPLIT_OFFSETS)}")
    return config


OUT_HELP = "output folder, for {}.png (a path ending in .png is that file)"


def out_path(out: str, command: str) -> str:
    """Returns the PNG that `--out OUT` names: OUT if it ends in .png, else OUT/<command>.png."""
    return out if out.lower().endswith(".png") else os.path.join(out, f"{command}.png")


def _run(args) -> int:
    config = _check(args)
    args.out = out_path(args.out, args.command)
    if args.command == "fig1":
        if args.index < 0:
            raise UsageError(f"--index must be >= 0, got {args.index}")
        if args.index % 2 == 0:
            raise UsageError(f"index {args.index} is a macro-only example (even); Fig. 1 needs an odd index")
        ex = _generate(config.name, args.split, [args.index])[0]
        print(plot_pipeline(ex, config, args.out, dpi=args.dpi))
    elif args.command == "grid":
        if args.n < 1 or args.start < 0 or args.ncols < 1:
            raise UsageError("need --n >= 1, --ncols >= 1 and --start >= 0")
        exs = _generate(config.name, args.split, range(args.start, args.start + args.n))
        print(plot_grid(exs, args.out, ncols=args.ncols, dpi=args.dpi,
                        title=f"{config.name} {args.split}, examples {args.start}-{args.start + args.n - 1}"))
    else:
        if args.max_examples is not None and args.max_examples < 1:
            raise UsageError("--max_examples must be >= 1")
        exs = load_examples(config.name, args.data_dir, args.split, args.max_examples)
        stats = appendix_statistics(exs)
        if not len(stats["m_high"]):
            raise UsageError(f"no substructure examples in {config.name} {args.split}")
        summary = summarize(stats)
        summary.update(config=config.name, split=args.split, n_read=len(exs),
                       annulus_half_width=ANNULUS_HALF_WIDTH, annulus_mass_range=list(ANNULUS_MASS_RANGE))
        print(format_summary(summary, config.name, args.split))
        plot_appendix(stats, args.out, population=config.population, dpi=args.dpi,
                      title=f"{config.name} {args.split}: Appendix A statistics "
                            f"({len(stats['m_high'])} substructure images)")
        if args.summary_json:
            try:
                with open(args.summary_json, "w") as fh:
                    json.dump(summary, fh, indent=2)
            except OSError as e:
                raise UsageError(f"cannot write {args.summary_json}: {e.strerror or e}") from None
        print(args.out)
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _run(args)
    except UsageError as e:
        return fail("lens-plots", e)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
