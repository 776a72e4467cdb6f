"""The datasets' renderer against the converged lenstronomy render, in units of the noise.

    python benchmarks/render_error.py [--n 20] [--field_steps 2 5] [--tolerance_scales 2 4]

For the first N test examples of each 1% config it prints the RMS difference between
`render.render` (with the default numerics, and with the light-subhalo field on nodes every
`--field_steps` pixels) and lenstronomy at supersampling 8 with the PSF on the fine grid
(`lens_tfds.render_reference`), in units of the image's 1%-noise sigma: the mean and the
maximum over the examples, side by side. The spec allows 0.25 on average. `--tolerance_scales`
adds the default numerics with every refinement tolerance (`tolerance`, `subgrid_tolerance`)
multiplied by each factor, and each column also gives the fast renderer's mean time per image
(ms, one process; timings drift with the machine's load, so compare within one run).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import lens_tfds
from lens_tfds import example as example_lib
from lens_tfds import render
from lens_tfds.config import CONFIGS

CONFIG_NAMES = ("single_p01", "nsub_p01", "fsub_p01", "anywhere_p01")


def errors(name: str, n: int, numerics: dict[str, render.Numerics]) -> tuple[dict[str, np.ndarray], dict]:
    """({label: (n,) RMS(fast - converged) / 1%-noise sigma} over the first n test examples,
    {label: mean seconds of one fast render})."""
    config = CONFIGS[name]
    out = {label: [] for label in numerics}
    seconds = {label: 0.0 for label in numerics}
    for i in range(n):
        example = lens_tfds.generate_example(name, "test", i)
        reference = lens_tfds.render_reference(example)
        sigma = float(example["noise"]["sigma"]) / float(example["noise"]["p"]) * 0.01
        truth = example_lib._truth(example, config)
        for label, num in numerics.items():
            start = time.perf_counter()
            fast = render.render(config, *truth, numerics=num)
            seconds[label] += (time.perf_counter() - start) / n
            out[label].append(np.sqrt(np.mean((fast - reference) ** 2)) / sigma)
    return {label: np.asarray(v) for label, v in out.items()}, seconds


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=20, help="test examples per config")
    parser.add_argument("--field_steps", type=int, nargs="*", default=[5],
                        help="also render with the light-subhalo field on nodes this many pixels apart")
    parser.add_argument("--tolerance_scales", type=float, nargs="*", default=[],
                        help="also render with every refinement tolerance multiplied by these factors")
    args = parser.parse_args(argv)
    default = render.DEFAULT_NUMERICS
    numerics = {f"default (field every {default.field_step} px)": default}
    numerics |= {f"field every {s} px": dataclasses.replace(default, field_step=s)
                 for s in args.field_steps if s != default.field_step}
    numerics |= {f"tolerances x {k:g}": dataclasses.replace(
        default, tolerance=tuple(k * t for t in default.tolerance), subgrid_tolerance=k * default.subgrid_tolerance)
        for k in args.tolerance_scales if k != 1}
    print(f"RMS(render - lenstronomy at supersampling 8) / 1%-noise sigma, first {args.n} test examples; "
          "ms per fast render")
    print(f"{'config':<14}" + "".join(f"{label:>40}" for label in numerics))
    for name in CONFIG_NAMES:
        result, seconds = errors(name, args.n, numerics)
        print(f"{name:<14}" + "".join(f"{f'mean {e.mean():.3f}, max {e.max():.3f}, {1e3 * seconds[k]:.1f} ms':>40}"
                                      for k, e in result.items()), flush=True)


if __name__ == "__main__":
    main()
