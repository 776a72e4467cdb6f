"""The datasets' renderer against the converged lenstronomy render, in units of the noise.

    python benchmarks/render_error.py [--n 20] [--field_steps 2 5]

For the first N test examples of each 1% config it prints the RMS difference between
`render.render` (with the default numerics, and with the light-subhalo field on nodes every
`--field_steps` pixels) and lenstronomy at supersampling 8 with the PSF on the fine grid
(`lens_tfds.render_reference`), in units of the image's 1%-noise sigma: the mean and the
maximum over the examples, side by side. The spec allows 0.25 on average.
"""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import lens_tfds
from lens_tfds import example as example_lib
from lens_tfds import render
from lens_tfds.config import CONFIGS

CONFIG_NAMES = ("single_p01", "nsub_p01", "fsub_p01", "anywhere_p01")


def errors(name: str, n: int, numerics: dict[str, render.Numerics]) -> dict[str, np.ndarray]:
    """{label: (n,) RMS(fast - converged) / 1%-noise sigma} over the first n test examples."""
    config = CONFIGS[name]
    out = {label: [] for label in numerics}
    for i in range(n):
        example = lens_tfds.generate_example(name, "test", i)
        reference = lens_tfds.render_reference(example)
        sigma = float(example["noise"]["sigma"]) / float(example["noise"]["p"]) * 0.01
        for label, num in numerics.items():
            fast = render.render(config, *example_lib._truth(example, config), numerics=num)
            out[label].append(np.sqrt(np.mean((fast - reference) ** 2)) / sigma)
    return {label: np.asarray(v) for label, v in out.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=20, help="test examples per config")
    parser.add_argument("--field_steps", type=int, nargs="*", default=[5],
                        help="also render with the light-subhalo field on nodes this many pixels apart")
    args = parser.parse_args(argv)
    numerics = {f"default (field every {render.DEFAULT_NUMERICS.field_step} px)": render.DEFAULT_NUMERICS}
    numerics |= {f"field every {s} px": dataclasses.replace(render.DEFAULT_NUMERICS, field_step=s)
                 for s in args.field_steps if s != render.DEFAULT_NUMERICS.field_step}
    print(f"RMS(render - lenstronomy at supersampling 8) / 1%-noise sigma, first {args.n} test examples")
    print(f"{'config':<14}" + "".join(f"{label:>34}" for label in numerics))
    for name in CONFIG_NAMES:
        result = errors(name, args.n, numerics)
        print(f"{name:<14}" + "".join(f"{f'mean {e.mean():.3f}, max {e.max():.3f}':>34}" for e in result.values()),
              flush=True)


if __name__ == "__main__":
    main()
