"""One example from (config, seed): draws, constraints, render, noise and the truth catalog.

Every truth value is rounded to float32 *before* it is used, so the stored catalog re-renders
the stored image exactly (`render_noiseless`).
"""
from __future__ import annotations

import logging
import os
import time
import zlib

import numpy as np
import threadpoolctl

from lens_tfds import cosmology, macro, noise, placement, population, render, sheet, source
from lens_tfds.config import CONFIGS, VariantConfig, get_config

LENS_KEYS = ("theta_E", "center_x", "center_y", "e1", "e2", "kappa_sheet", "theta_E_eff", "M_host")
SUBHALO_KEYS = ("mass", "x", "y")
SOURCE_KEYS = ("R_sersic", "n_sersic", "e1", "e2", "center_x", "center_y", "amp")
NOISE_KEYS = ("p", "correlation_length", "sigma", "exposure_time")
REJECTION_KEYS = ("macro_source", "einstein_radius")

# seed = SPLIT_OFFSETS[split] + index; the offsets are multiples of 4 so that the seed alone
# says the class (seed % 2) and, for substructure, the m_high half ((seed // 2) % 2).
SPLIT_OFFSETS = {"train": 0, "validation": 1_000_000_000, "test": 2_000_000_000}
MAX_MACRO_TRIES = 200
MAX_POSITION_TRIES = 20


def _f32(d: dict) -> dict:
    return {k: np.asarray(v, dtype=np.float32).astype(np.float64) for k, v in d.items()}


def _rngs(config: VariantConfig, seed: int):
    """Truth and noise generators. Truths depend on (population, seed) only, so the variants of
    one population hold the same lenses at each noise level [choice]; noise on (config, seed)."""
    pop = zlib.crc32(config.population.encode())
    name = zlib.crc32(config.name.encode())
    return _truth_rng(config, seed), np.random.default_rng(np.random.SeedSequence([seed, pop, name, 1]))


def _truth_rng(config: VariantConfig, seed: int) -> np.random.Generator:
    """The generator of an example's truths, from (population, seed) only."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(config.population.encode())]))


def _draw_m_high(rng: np.random.Generator, config: VariantConfig, seed: int) -> float:
    """m_high (M_sun): the first draw of the truth generator `rng` of the example with this seed,
    log-uniform in the seed's half ((seed // 2) % 2) for substructure (seed % 2 == 1); 0.0, drawing
    nothing, for macro-only."""
    return population.draw_m_high(rng, config, (seed // 2) % 2) if seed % 2 else 0.0


def m_high_from_seed(config: VariantConfig, seed: int) -> float:
    """The m_high (M_sun) that the example with this seed stores (its float32 value; 0.0 for
    macro-only), without simulating the example: tens of microseconds, not a render."""
    seed = int(seed)
    return float(np.float32(_draw_m_high(_truth_rng(config, seed), config, seed)))


def subhalo_lens_params(config: VariantConfig, mass, x, y) -> dict:
    """Renderer inputs of a subhalo catalog (M_sun, arcsec): x, y, Rs, alpha_Rs (arcsec)."""
    rs, alpha_rs = cosmology.nfw_angles_of(config.nfw_convention, mass, config.concentration, config.z_lens,
                                           config.z_source)
    return {"x": np.asarray(x, np.float64), "y": np.asarray(y, np.float64), "Rs": rs, "alpha_Rs": alpha_rs,
            "mass": np.asarray(mass, np.float64)}


def _draw_macro_and_source(rng: np.random.Generator, config: VariantConfig):
    """One macro model and source, every value rounded to float32, and their macro-only twin.

    Returns (lens: SIE keys, arcsec; src: Sersic clump arrays, see `lens_tfds.source`; twin: the
    noiseless (n, n) image without subhalos, counts/s per pixel).
    """
    lens = _f32(macro.draw_macro(rng, config))
    src = _f32(source.draw_source(rng, config))
    return lens, src, render.render(config, lens, None, src)


def _position(rng: np.random.Generator, config: VariantConfig, lens: dict, twin: np.ndarray):
    """Where the most massive subhalo goes, (x, y) arcsec, on a bright arc near the ring; None if
    no pixel allows it. (0.0, 0.0), unused, for the population placed anywhere."""
    if config.population == "anywhere":
        return 0.0, 0.0
    return placement.place_most_massive(rng, config, lens, twin)


def _place_subhalos(rng: np.random.Generator, config: VariantConfig, lens: dict, twin: np.ndarray,
                    pos: tuple[float, float], masses: np.ndarray, theta_twin: float, rejected: dict):
    """A subhalo catalog about a drawn macro model, with the mass sheet and Einstein radius it gives.

    The most massive subhalo (masses[0], M_sun) sits at `pos` (arcsec) unless the population is
    placed anywhere; the others are uniform over the field. A catalog whose effective Einstein
    radius is not within a pixel of the twin's `theta_twin` (arcsec) is counted in
    rejected["einstein_radius"] and drawn again, from a new position, up to MAX_POSITION_TRIES
    times. Returns (subs as `subhalo_lens_params` gives, kappa_sheet, theta_E_eff in arcsec), or
    None if every try failed.
    """
    constrained = config.population != "anywhere"
    for attempt in range(MAX_POSITION_TRIES):
        if attempt:
            pos = _position(rng, config, lens, twin)
        x, y = population.uniform_positions(rng, len(masses), config.fov)
        if constrained:
            x[0], y[0] = pos
        x, y = x.astype(np.float32).astype(np.float64), y.astype(np.float32).astype(np.float64)
        subs = subhalo_lens_params(config, masses, x, y)
        deflector = render.subhalo_field(config, subs)  # the subhalos as the renderer deflects
        kappa_sheet = float(np.float32(-sheet.mean_subhalo_convergence(deflector, config.fov)))
        theta_sub = sheet.einstein_radius_near(dict(lens, kappa_sheet=kappa_sheet), deflector, theta_twin,
                                               config.pixel_scale)
        if np.isfinite(theta_sub):
            return subs, kappa_sheet, theta_sub
        rejected["einstein_radius"] += 1
    return None


def _draw_lens(rng: np.random.Generator, config: VariantConfig, seed: int, m_high: float, rejected: dict):
    """Macro model, source and (for m_high > 0, the substructure class) subhalos, redrawn until
    the subhalo position and the Einstein radius constraints hold; redraws of the macro model and
    source are counted in rejected["macro_source"].

    Returns (lens with `kappa_sheet` and `theta_E_eff` (arcsec), src, twin (counts/s per pixel),
    subs or None, masses (M_sun, empty for macro-only)). Raises RuntimeError after
    MAX_MACRO_TRIES macro models.
    """
    for _ in range(MAX_MACRO_TRIES):
        lens, src, twin = _draw_macro_and_source(rng, config)
        pos = _position(rng, config, lens, twin)
        if pos is None:  # no allowed position: redraw macro and source, for both classes
            rejected["macro_source"] += 1
            continue
        theta_twin = sheet.effective_einstein_radius(lens, None)
        if not m_high:
            return dict(lens, kappa_sheet=0.0, theta_E_eff=theta_twin), src, twin, None, np.zeros(0)
        masses = np.asarray(population.draw_masses(rng, config, m_high), np.float32).astype(np.float64)
        placed = _place_subhalos(rng, config, lens, twin, pos, masses, theta_twin, rejected)
        if placed is not None:
            subs, kappa_sheet, theta_sub = placed
            return dict(lens, kappa_sheet=kappa_sheet, theta_E_eff=theta_sub), src, twin, subs, masses
        rejected["macro_source"] += 1  # no catalog kept the Einstein radius: a new macro model
    raise RuntimeError(f"{config.name} seed {seed}: no valid macro model in {MAX_MACRO_TRIES} tries")


def _render_pair(noise_rng: np.random.Generator, config: VariantConfig, lens: dict, subs: dict | None,
                 src: dict, twin: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The observed image of the lens, and how far its noiseless image lies from the twin's.

    Returns (observed: (n, n) counts/s per pixel, with noise; sigma: the Gaussian noise level,
    counts/s; delta_chi2: the ideal observer's chi^2 between image and twin, 0 without subhalos).
    """
    image = twin if subs is None else render.render(config, lens, subs, src)
    sigma = noise.gaussian_sigma(config, lens, image)
    observed = noise.observe(noise_rng, config, image, sigma)
    if subs is None:
        return observed, sigma, 0.0
    return observed, sigma, float(np.sum((image - twin) ** 2 / noise.variance(config, image, sigma)))


def generate_from_seed(config: VariantConfig, seed: int) -> dict:
    """The example of `config` with this seed: the feature dict the builder writes."""
    seed = int(seed)
    label = seed % 2
    rng, noise_rng = _rngs(config, seed)
    m_host = population.host_mass(config)
    m_high = _draw_m_high(rng, config, seed)
    rejected = {k: 0 for k in REJECTION_KEYS}
    lens, src, twin, subs, masses = _draw_lens(rng, config, seed, m_high, rejected)
    observed, sigma, delta_chi2 = _render_pair(noise_rng, config, lens, subs, src, twin)
    lens["M_host"] = m_host
    catalog = {"mass": masses, "x": subs["x"] if label else np.zeros(0), "y": subs["y"] if label else np.zeros(0)}
    f32 = np.float32
    return {
        "image": observed.astype(f32)[..., None],
        "label": label,
        "m_high": f32(m_high),
        "n_sub": np.int32(len(masses)),
        "f_sub": f32(masses.sum() / m_host),
        "x_high": f32(catalog["x"][0] if label else 0.0),
        "y_high": f32(catalog["y"][0] if label else 0.0),
        "lens": {k: f32(lens[k]) for k in LENS_KEYS},
        "subhalos": {k: np.asarray(catalog[k], f32) for k in SUBHALO_KEYS},
        "source": {k: np.asarray(src[k], f32) for k in SOURCE_KEYS},
        "noise": {"p": f32(config.p), "correlation_length": f32(config.correlation_length),
                  "sigma": f32(sigma), "exposure_time": f32(config.exposure_time)},
        "rejections": {k: np.int32(v) for k, v in rejected.items()},
        "seed": np.int64(seed),
        "delta_chi2": f32(delta_chi2),
    }


def example_seed(split: str, index: int) -> int:
    """The seed of example `index` of `split`."""
    if split not in SPLIT_OFFSETS:
        raise ValueError(f"unknown split {split!r}; splits are {', '.join(SPLIT_OFFSETS)}")
    if not 0 <= int(index) < 1_000_000_000:
        raise ValueError(f"index {index} out of range [0, 1e9)")
    return SPLIT_OFFSETS[split] + int(index)


def generate_example(config_name: str, split: str, index: int) -> dict:
    """Example `index` of `split` of the named config, exactly as the builder writes it."""
    return generate_from_seed(get_config(config_name), example_seed(split, index))


_SINGLE_THREADED = []
# A Beam build is otherwise silent until it writes (about 20 minutes for a full config on 2
# workers): each process logs a line every PROGRESS_EVERY examples it makes.
PROGRESS_EVERY = 2000
_MADE = {"n": 0, "start": 0.0}


def _count_made(config: VariantConfig, split: str) -> None:
    """Counts an example made in this process and logs progress every PROGRESS_EVERY."""
    if _MADE["n"] == 0:
        _MADE["start"] = time.monotonic()
    _MADE["n"] += 1
    if _MADE["n"] % PROGRESS_EVERY == 0:
        rate = _MADE["n"] / max(time.monotonic() - _MADE["start"], 1e-9)
        total = sum(config.split_sizes.values())
        logging.getLogger(__name__).info(
            "substructure/%s: process %d has made %d examples (%.0f/s; last one from %s; a full "
            "build makes %d over all processes)", config.name, os.getpid(), _MADE["n"], rate,
            split, total)


def keyed_example(index: int, config: VariantConfig, split: str) -> tuple[int, dict]:
    """(index, example): what the builder writes. It lives here, not in the builder module,
    because Beam pickles it by module name and `tfds build` imports the builder under another.

    Build processes run BLAS on one thread: the renderer's matrices are small, and the spinning
    threads of several workers slow each other down (docs/BENCHMARKS.md).
    """
    if not _SINGLE_THREADED:
        _SINGLE_THREADED.append(threadpoolctl.threadpool_limits(limits=1, user_api="blas"))
    example = generate_from_seed(config, example_seed(split, index))
    _count_made(config, split)
    return index, example


def _truth(example: dict, config: VariantConfig):
    lens = {k: float(np.asarray(example["lens"][k], np.float64)) for k in ("theta_E", "center_x", "center_y",
                                                                          "e1", "e2", "kappa_sheet")}
    cat = {k: np.asarray(example["subhalos"][k], np.float64) for k in SUBHALO_KEYS}
    subs = subhalo_lens_params(config, cat["mass"], cat["x"], cat["y"]) if len(cat["mass"]) else None
    src = {k: np.asarray(example["source"][k], np.float64) for k in SOURCE_KEYS}
    return lens, subs, src


def _geometry(config_name: str | None) -> VariantConfig:
    # All paper variants share the frame, PSF and redshifts, so any of them renders any example.
    return get_config(config_name) if config_name else next(iter(CONFIGS.values()))


def render_noiseless(example: dict, config_name: str | None = None) -> np.ndarray:
    """Noiseless image (n, n) float64, counts/s, of an example's stored truth, with the
    renderer the datasets use."""
    config = _geometry(config_name)
    return render.render(config, *_truth(example, config))


def lens_light(example: dict, ratio: float, config_name: str | None = None) -> dict:
    """Kwargs of a de Vaucouleurs SERSIC_ELLIPSE (n = 4, R_sersic = theta_E, the lens's centre and
    ellipticity) for `render_reference(..., lens_light=)`: a deflector's own light, which the
    datasets do not hold, whose surface brightness at theta_E is `ratio` x the example's mean arc
    signal (the noiseless mean over `noise.arc_pixels`, whatever region sets its sigma). amp in
    counts/s/arcsec^2."""
    lens = {k: float(np.asarray(example["lens"][k])) for k in ("theta_E", "e1", "e2", "center_x", "center_y")}
    clean = render_noiseless(example, config_name)
    arc_mean = float(clean[noise.arc_pixels(_geometry(config_name), lens, clean)].mean())
    return {"amp": ratio * arc_mean / _geometry(config_name).pixel_scale ** 2, "R_sersic": lens["theta_E"],
            "n_sersic": 4.0, "e1": lens["e1"], "e2": lens["e2"],
            "center_x": lens["center_x"], "center_y": lens["center_y"]}


def render_reference(example: dict, config_name: str | None = None, supersampling_factor: int = 8,
                     supersampling_convolution: bool = True, lens_light: dict | None = None) -> np.ndarray:
    """The same image through the plain lenstronomy path (simulation.md, "Reference rendering");
    by default at supersampling 8 with the PSF on the fine grid, the converged render. `lens_light`
    (kwargs of a SERSIC_ELLIPSE) adds the deflector's light, which the datasets do not hold."""
    config = _geometry(config_name)
    return render.reference_image(config, *_truth(example, config), supersampling_factor=supersampling_factor,
                                  supersampling_convolution=supersampling_convolution, lens_light=lens_light)
