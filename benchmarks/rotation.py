"""What a rotation of a stored image does, against the same truth rendered at that angle.

For bright (builder 2.0.0) substructure examples of a config, the noiseless image is rotated by
`training.data.rotate` with each interpolation, and compared with the example's truth rotated
(lens centre and ellipticity, subhalos, source clumps) and rendered by the datasets' renderer.
Printed, in units of the image's 1%-noise sigma: the RMS over the image and over the arc pixels,
beside the RMS of the subhalos' own signal (substructure image minus its macro-only twin). Also
printed: the variance that the interpolation leaves to white noise, and to the example's real noise
(observed minus noiseless) on the arcs, as a fraction of the variance expected there.

    python benchmarks/rotation.py --config nsub_p01 --n 20 [--model_dir RUN --data_dir DIR]

With --model_dir and --data_dir, also the ROC AUC of that network on the built validation split
as stored, and with every image transformed by each interpolation at uniform angles (and by d4):
what resampling does to what a trained network sees.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

import lens_tfds
from lens_tfds import example as example_lib, noise, render
from lens_tfds.config import get_config
from training import data


def rotate_truth(example: dict, config, angle: float):
    """(lens, subhalos, source) of `example` turned by `angle` (radians, counter-clockwise on
    the sky) about the frame's origin, as the renderer takes them."""
    lens, subs, src = example_lib._truth(example, config)
    c, s = math.cos(angle), math.sin(angle)
    turn = lambda x, y: (c * x - s * y, s * x + c * y)  # noqa: E731
    spin = lambda e1, e2: (math.cos(2 * angle) * e1 - math.sin(2 * angle) * e2,  # noqa: E731
                           math.sin(2 * angle) * e1 + math.cos(2 * angle) * e2)
    lens = dict(lens)
    lens["center_x"], lens["center_y"] = turn(lens["center_x"], lens["center_y"])
    lens["e1"], lens["e2"] = spin(lens["e1"], lens["e2"])
    src = dict(src)
    src["center_x"], src["center_y"] = turn(src["center_x"], src["center_y"])
    src["e1"], src["e2"] = spin(src["e1"], src["e2"])
    if subs is not None:
        x, y = turn(np.asarray(example["subhalos"]["x"], np.float64), np.asarray(example["subhalos"]["y"], np.float64))
        subs = example_lib.subhalo_lens_params(config, example["subhalos"]["mass"].astype(np.float64), x, y)
    return lens, subs, src


def sky_sense(config, example) -> float:
    """+1 if a counter-clockwise turn of the truth on the sky is `rotate`'s positive angle, else -1
    (the pixel grid's axes decide it); found from a quarter turn, which is exact on the grid."""
    image = render.render(config, *example_lib._truth(example, config))
    turned = render.render(config, *rotate_truth(example, config, math.pi / 2))
    errs = [np.abs(data.rotate(image[None, ..., None], [sign * math.pi / 2]).numpy()[0, ..., 0] - turned).max()
            for sign in (1.0, -1.0)]
    return 1.0 if errs[0] < errs[1] else -1.0


def network_auc(model_dir: str, config: str, data_dir: str, seed: int) -> None:
    """Prints the network's validation AUC on the images as stored and transformed."""
    import tensorflow as tf
    from training import metrics, runs

    model = runs.load_model(runs.resolve_run(model_dir)[0])
    ds = data.get_dataset(config, data_dir, "validation", 256, training=False, cache=False)
    images, labels = zip(*((x.numpy(), y.numpy()) for x, y in ds))
    images, labels = np.concatenate(images), np.concatenate(labels)
    rng = np.random.default_rng(seed)
    angles = rng.uniform(0, 2 * math.pi, len(images)).astype(np.float32)
    ways = {"as stored": lambda x, a: x,
            "d4": lambda x, a: data.augment(tf.constant(x), tf.constant([seed, 1], tf.int64), "d4")}
    ways.update({f"{k}, uniform angle": lambda x, a, k=k: data.rotate(x, a, k) for k in data.INTERPOLATIONS})
    print(f"\nROC AUC of {model_dir} on the {config} validation split ({len(images)} images):")
    for name, way in ways.items():
        p = np.concatenate([model.predict_on_batch(np.asarray(way(images[i:i + 256], angles[i:i + 256])))[:, 1]
                            for i in range(0, len(images), 256)])
        print(f"  {name:26s} {metrics.roc_auc(p, labels):.3f}")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="nsub_p01")
    p.add_argument("--n", type=int, default=20, help="substructure examples (one angle each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model_dir", default=None, help="a trained run (or shipped network) to test on rotated images")
    p.add_argument("--data_dir", default=None, help="TFDS folder holding the built config, with --model_dir")
    args = p.parse_args()
    config = get_config(args.config)
    rng = np.random.default_rng(args.seed)
    examples = [lens_tfds.generate_example(args.config, "validation", 2 * i + 1) for i in range(args.n)]
    sense = sky_sense(config, examples[0])
    rows = {k: {"image": [], "arcs": []} for k in data.INTERPOLATIONS}
    noise_kept = {k: [] for k in data.INTERPOLATIONS}
    signal, signal_arcs = [], []
    for ex in examples:
        angle = float(rng.uniform(0, 2 * math.pi))
        truth = example_lib._truth(ex, config)
        image = render.render(config, *truth)
        twin = render.render(config, truth[0] | {"kappa_sheet": 0.0}, None, truth[2])
        turned_truth = rotate_truth(ex, config, angle)
        target = render.render(config, *turned_truth)
        sigma = float(ex["noise"]["sigma"]) / float(ex["noise"]["p"]) * 0.01
        arcs = noise.arc_pixels(config, turned_truth[0], target)
        signal.append(np.sqrt(np.mean((image - twin) ** 2)) / sigma)
        signal_arcs.append(np.sqrt(np.mean(((image - twin)[noise.arc_pixels(config, truth[0], image)]) ** 2)) / sigma)
        residual = ex["image"][..., 0].astype(np.float64) - image
        for interp in data.INTERPOLATIONS:
            out = data.rotate(image[None, ..., None], [sense * angle], interp).numpy()[0, ..., 0]
            rows[interp]["image"].append(np.sqrt(np.mean((out - target) ** 2)) / sigma)
            rows[interp]["arcs"].append(np.sqrt(np.mean((out - target)[arcs] ** 2)) / sigma)
            turned = data.rotate(residual[None, ..., None], [sense * angle], interp).numpy()[0, ..., 0]
            # Against the noise variance expected there (Poisson of the arcs and Gaussian).
            expected = noise.variance(config, target, float(ex["noise"]["sigma"]))
            noise_kept[interp].append(np.mean(turned[arcs] ** 2) / np.mean(expected[arcs]))
    white = np.random.default_rng(1).normal(size=(256, config.num_pixels, config.num_pixels, 1)).astype(np.float32)
    angles = np.random.default_rng(2).uniform(0, 2 * math.pi, 256).astype(np.float32)
    print(f"{args.config}, {args.n} substructure examples of the validation split, one uniform angle each; "
          f"errors against the truth rendered at that angle, in 1%-noise sigma (RMS, mean [max])")
    print(f"{'interpolation':14s} {'image':>15s} {'arc pixels':>15s} {'white-noise var':>16s} "
          f"{'noise var (arcs)':>17s}")
    for interp in data.INTERPOLATIONS:
        var = data.rotate(white, angles, interp).numpy()[:, 10:-10, 10:-10].var()
        im, arc = np.array(rows[interp]["image"]), np.array(rows[interp]["arcs"])
        print(f"{interp:14s} {im.mean():7.2f} [{im.max():5.2f}] {arc.mean():7.2f} [{arc.max():5.2f}] "
              f"{var:16.3f} {np.mean(noise_kept[interp]):17.3f}")
    sig, sig_arcs = np.array(signal), np.array(signal_arcs)
    print(f"{'subhalo signal':14s} {sig.mean():7.2f} [{sig.max():5.2f}] {sig_arcs.mean():7.2f} [{sig_arcs.max():5.2f}]"
          f"   (substructure image minus macro-only twin, median {np.median(sig):.2f} over the image)")
    if args.model_dir and args.data_dir:
        network_auc(args.model_dir, args.config, args.data_dir, args.seed)


if __name__ == "__main__":
    main()
