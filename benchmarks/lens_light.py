"""What lens-predict's bright-centre check sees: the training images against images with a lens
galaxy's own light, which no training image holds.

    python benchmarks/lens_light.py [--n 2000] [--light_n 40] [--configs single_p01 ...]

The statistic is `training.predict.central_brightness`: (the mean of the pixels within 0.3" of the
image centre - the median) / (the 99th-percentile pixel - the median); lens-predict warns above
CENTRE_LIMIT.
1. For each config, its distribution over `--n` test-split examples (`lens_tfds.generate_example`,
   as the builder makes them).
2. For `--light_n` nsub_p01 test examples, the same lens rendered through lenstronomy's ImageModel
   (`lens_tfds.render_reference`, supersampling 8) with one de Vaucouleurs lens light
   (`lens_tfds.example.lens_light`: n = 4, R_sersic = theta_E = 1", the lens's centre and
   ellipticity), whose surface brightness at R_sersic is RATIO x the mean arc signal; then the
   dataset's noise (Poisson for 1000 s of the whole image, the config's Gaussian sigma of the arcs
   alone).
"""
from __future__ import annotations

import argparse

import numpy as np

import lens_tfds
from lens_tfds import noise
from lens_tfds.config import CONFIGS
from lens_tfds.example import lens_light
from training.predict import CENTRE_LIMIT, central_brightness

RATIOS = (0.01, 0.03, 0.1, 0.3, 1.0)  # lens light at theta_E over the mean arc signal
QUANTILES = (0.5, 0.99, 0.999)


def config_statistics(config_name: str, n: int) -> np.ndarray:
    """(n,) central_brightness of the first n test examples of a config."""
    images = np.stack([lens_tfds.generate_example(config_name, "test", i)["image"] for i in range(n)])
    return central_brightness(images)


def with_lens_light(index: int, ratios=RATIOS) -> np.ndarray:
    """(len(ratios),) central_brightness of nsub_p01 test example `index` observed with lens light
    at each ratio (one noise draw per ratio, seeded by the index)."""
    config = CONFIGS["nsub_p01"]
    ex = lens_tfds.generate_example("nsub_p01", "test", index)
    sigma = float(ex["noise"]["sigma"])  # the example's Gaussian sigma
    rng = np.random.default_rng(index)
    out = []
    for ratio in ratios:
        clean = lens_tfds.render_reference(ex, lens_light=lens_light(ex, ratio))
        out.append(central_brightness(noise.observe(rng, config, clean, sigma)[None])[0])
    return np.array(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="test examples per config")
    parser.add_argument("--light_n", type=int, default=40, help="nsub_p01 examples given lens light")
    parser.add_argument("--configs", nargs="+", default=sorted(CONFIGS), choices=sorted(CONFIGS))
    args = parser.parse_args(argv)

    print(f"central_brightness (lens-predict warns above {CENTRE_LIMIT})")
    print(f"{'config':<16} {'n':>6} " + " ".join(f"{'q' + format(q, 'g'):>8}" for q in QUANTILES)
          + f" {'max':>8} {'warned':>7}")
    for name in args.configs:
        s = config_statistics(name, args.n)
        print(f"{name:<16} {len(s):>6} " + " ".join(f"{v:>8.3f}" for v in np.quantile(s, QUANTILES))
              + f" {s.max():>8.3f} {int((s > CENTRE_LIMIT).sum()):>7}")

    s = np.array([with_lens_light(i) for i in range(args.light_n)])
    print(f"\nnsub_p01 with de Vaucouleurs lens light (R_sersic = theta_E), {args.light_n} lenses")
    print(f"{'light at theta_E / mean arc':<28} {'min':>7} {'median':>7} {'max':>7} {'warned %':>9}")
    for ratio, column in zip(RATIOS, s.T):
        print(f"{ratio:<28g} {column.min():>7.3f} {np.median(column):>7.3f} {column.max():>7.3f} "
              f"{100 * np.mean(column > CENTRE_LIMIT):>9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
