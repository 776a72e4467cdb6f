"""Measured facts for the dataset card: per population, the subhalo statistics, the arc
signal-to-noise and the Gaussian part against the shot noise at each noise level, builder
2.0.0's mean arc signal against the region that sets sigma now, the constraint rejections and the
generation time per image.

    python benchmarks/dataset_facts.py [--n 200] [--fsub_n 60] [--configs single_p01 ...]

Examples are made exactly as the builder makes them (`lens_tfds.generate_example`, train split).
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import threadpoolctl

import lens_tfds
from lens_tfds import noise, population
from lens_tfds.config import CONFIGS


DEFAULT_CONFIGS = ("single_p01", "nsub_p01", "fsub_p01", "anywhere_p01", "nsub_p01_dim")


def percentiles(values, q=(16, 50, 84)):
    return " / ".join(f"{v:.3g}" for v in np.percentile(values, q))


def facts(config_name: str, n: int) -> dict:
    cfg = CONFIGS[config_name]
    rows = []
    for i in range(n):
        t0 = time.perf_counter()
        ex = lens_tfds.generate_example(config_name, "train", i)
        dt = time.perf_counter() - t0
        clean = lens_tfds.render_noiseless(ex)
        lens = {k: float(v) for k, v in ex["lens"].items()}
        arcs = noise.arc_pixels(cfg, lens, clean)
        # sigma's region (the annulus since builder 3.0.0) against builder 2.0.0's arc pixels
        region_mean = clean[noise.sigma_pixels(cfg, lens, clean)].mean()
        readings = {"builder 2.0.0's arc pixels": clean[arcs].mean() / region_mean}
        sigma1 = float(ex["noise"]["sigma"]) / cfg.p * 0.01
        poisson_var = clean[arcs] / cfg.exposure_time
        snr = {p: np.median(clean[arcs] / np.sqrt(poisson_var + (sigma1 * p / 0.01) ** 2)) for p in (0.01, 0.10, 0.33)}
        # how the Gaussian part compares with the shot noise where the arcs are
        gauss = {p: (sigma1 * p / 0.01) ** 2 / np.median(poisson_var) for p in (0.01, 0.10, 0.33)}
        rows.append(dict(label=int(ex["label"]), n_sub=int(ex["n_sub"]), f_sub=float(ex["f_sub"]),
                         m_high=float(ex["m_high"]), reduced=float(ex["subhalos"]["mass"][1:].sum()) / lens["M_host"],
                         rej_macro=int(ex["rejections"]["macro_source"]),
                         rej_einstein=int(ex["rejections"]["einstein_radius"]), snr=snr, gauss=gauss, time=dt,
                         readings=readings,
                         counts=float(clean.max() * cfg.exposure_time)))
    return {"config": cfg, "rows": rows}


def report(result: dict) -> str:
    cfg, rows = result["config"], result["rows"]
    sub = [r for r in rows if r["label"]]
    mac = [r for r in rows if not r["label"]]
    lines = [f"### {cfg.population}, amp {cfg.source_amp:g} per {cfg.source_amp_unit} ({cfg.name}, "
             f"{len(rows)} examples: {len(mac)} macro-only, {len(sub)} substructure)"]
    lines.append(f"- n_sub (16/50/84%): {percentiles([r['n_sub'] for r in sub])}; range {min(r['n_sub'] for r in sub)}"
                 f" - {max(r['n_sub'] for r in sub)}")
    lines.append(f"- f_sub (16/50/84%): {percentiles([r['f_sub'] for r in sub])}")
    if cfg.population == "fsub":
        m_host = population.host_mass(cfg)
        sat = [r for r in sub if r["m_high"] >= cfg.fsub_target * m_host]
        low = [r for r in sub if r["m_high"] < cfg.fsub_target * m_host]
        if low:
            lines.append(f"- f_sub for m_high < f_sub M_host: {min(r['f_sub'] for r in low):.5f} - "
                         f"{max(r['f_sub'] for r in low):.5f}")
        if sat:
            lines.append(f"- reduced f_sub for m_high >= f_sub M_host: {min(r['reduced'] for r in sat):.5f} - "
                         f"{max(r['reduced'] for r in sat):.5f}")
    lines.append(f"- brightest pixel, counts in {cfg.exposure_time:g} s (16/50/84%): "
                 f"{percentiles([r['counts'] for r in rows])}")
    for p in (0.01, 0.10, 0.33):
        lines.append(f"- median arc S/N per pixel at p = {p:g} (16/50/84% over images): "
                     f"{percentiles([r['snr'][p] for r in rows])}")
    for p in (0.01, 0.10, 0.33):
        lines.append(f"- sigma^2 / median Poisson variance in the arc pixels at p = {p:g} (16/50/84% over images): "
                     f"{percentiles([r['gauss'][p] for r in rows])}")
    for reading in rows[0]["readings"]:
        lines.append(f"- mean signal over {reading} / over sigma's region, the {cfg.sigma_region} (16/50/84%): "
                     f"{percentiles([r['readings'][reading] for r in rows])}")
    for name, key in (("macro model + source redrawn (no allowed position)", "rej_macro"),
                      ("positions redrawn (Einstein radius off by > 1 pixel)", "rej_einstein")):
        total = sum(r[key] for r in rows)
        lines.append(f"- {name}: {total} in {len(rows)} examples ({total / len(rows):.3f} per example)")
    lines.append(f"- generation time per image: macro-only {np.mean([r['time'] for r in mac]) * 1e3:.0f} ms, "
                 f"substructure {np.mean([r['time'] for r in sub]) * 1e3:.0f} ms (one process)")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=200, help="examples per population (single, nsub, anywhere)")
    parser.add_argument("--fsub_n", type=int, default=60, help="examples of the fsub population")
    parser.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS), choices=list(CONFIGS),
                        help="configs to report")
    args = parser.parse_args(argv)
    threadpoolctl.threadpool_limits(limits=1, user_api="blas")  # as the build processes run

    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}")
    print(f"M_host = {population.host_mass(CONFIGS['single_p01']):.4g} M_sun\n")
    lens_tfds.generate_example("single_p01", "train", 1)  # compile the numba kernel first
    for name in args.configs:
        print(report(facts(name, args.fsub_n if name.startswith("fsub") else args.n)), flush=True)
        print()


if __name__ == "__main__":
    main()
