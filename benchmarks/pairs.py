"""Do matched pairs teach faster? `paper_cnn` trained on substructure images beside either
independent macro-only images (what the datasets hold: every example its own lens and source) or
each one's macro-only twin (the same lens and source without subhalos, fresh noise).

The paper makes, "for each image with substructure ... a macro-only image with the same
macro-model parameters", and its results "correspond to substructure and macro-model images that
have the same effective Einstein radius"; whether those twins are its macro-only class it does
not say. Both arms here hold the same N substructure images (seeds 4e9 + odd k, made by
`lens_tfds.example.generate_from_seed`'s own steps, checked equal to it) and N macro-only images:
seeds 4e9 + even k for `independent`, the twins for `paired`. Both train alike (d4, Adam 1e-3,
batch 64, XLA, the same order) and are judged on the stored validation split.

    python benchmarks/pairs.py --data_dir /work/data --config nsub_p01 --pairs 16000 --epochs 8 [--min_m_high 1e9]

`--min_m_high M`: the substructure images are the first `--pairs` odd seeds with m_high >= M (the
cut of `lens-fit --min_train_m_high`); the macro-only images do not change.
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np

FIRST_SEED = 4_000_000_000  # disjoint from the stored splits and from lens-fit --stream's seeds
TWIN_NOISE_KEY = 0x7117  # the twin's noise: its own stream, independent of the image's


def substructure_and_twin(config_name: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns (observed substructure image, observed macro-only twin), (79, 79) float32 each, of
    an odd seed: `generate_from_seed`'s steps, and the twin with its own noise."""
    from lens_tfds import example, noise, population
    from lens_tfds.config import get_config

    config = get_config(config_name)
    assert seed % 2 == 1, "odd seeds are the substructure class"
    rng, noise_rng = example._rngs(config, seed)
    m_high = population.draw_m_high(rng, config, (seed // 2) % 2)
    rejected = {k: 0 for k in example.REJECTION_KEYS}
    lens, src, twin, subs, _ = example._draw_lens(rng, config, seed, m_high, rejected)
    observed, _, _ = example._render_pair(noise_rng, config, lens, subs, src, twin)
    twin_rng = np.random.default_rng(np.random.SeedSequence([seed, TWIN_NOISE_KEY]))
    smooth = dict(lens, kappa_sheet=0.0)
    twin_observed = noise.observe(twin_rng, config, twin, noise.gaussian_sigma(config, smooth, twin))
    return observed.astype(np.float32), twin_observed.astype(np.float32)


def macro_only(config_name: str, seed: int) -> np.ndarray:
    from lens_tfds.config import get_config
    from lens_tfds.example import generate_from_seed

    return generate_from_seed(get_config(config_name), seed)["image"][..., 0]


def _job(job):
    kind, config_name, seed = job
    return substructure_and_twin(config_name, seed) if kind == "sub" else macro_only(config_name, seed)


def substructure_seeds(config_name: str, pairs: int, min_m_high: float | None = None) -> list[int]:
    """The first `pairs` odd seeds from FIRST_SEED whose m_high is >= min_m_high (every one for None)."""
    from lens_tfds.config import get_config
    from lens_tfds.example import m_high_from_seed

    config, seeds, k = get_config(config_name), [], 0
    while len(seeds) < pairs:
        seed = FIRST_SEED + 2 * k + 1
        if min_m_high is None or m_high_from_seed(config, seed) >= min_m_high:
            seeds.append(seed)
        k += 1
    return seeds


def make_images(config_name: str, pairs: int, workers: int, min_m_high: float | None = None) -> dict:
    """Returns {"sub", "twin", "independent"}: (pairs, 79, 79, 1) float32 each."""
    jobs = [("sub", config_name, seed) for seed in substructure_seeds(config_name, pairs, min_m_high)]
    jobs += [("macro", config_name, FIRST_SEED + 2 * k) for k in range(pairs)]
    out, t0 = [], time.time()
    with multiprocessing.get_context("forkserver").Pool(workers) as pool:
        for i, result in enumerate(pool.imap(_job, jobs, chunksize=64)):
            out.append(result)
            if (i + 1) % 4000 == 0:
                print(f"  made {i + 1} of {len(jobs)} ({time.time() - t0:.0f} s)", flush=True)
    subs, twins = zip(*out[:pairs])
    return {"sub": np.stack(subs)[..., None], "twin": np.stack(twins)[..., None],
            "independent": np.stack(out[pairs:])[..., None]}


def train_dataset(images, labels, batch, seed):
    """Shuffled batches, each image given one of the 8 grid symmetries (`training.data.augment`)."""
    import tensorflow as tf

    from training.data import augment

    ds = tf.data.Dataset.from_tensor_slices((images, labels))
    ds = ds.shuffle(len(labels), seed=seed, reshuffle_each_iteration=True).batch(batch, drop_remainder=True)
    ds = tf.data.Dataset.zip(tf.data.Dataset.random(seed=seed, rerandomize_each_iteration=True), ds)
    ds = ds.map(lambda s, b: (augment(b[0], tf.stack([s, tf.constant(0x5EED, tf.int64)]), "d4"), b[1]))
    return ds.prefetch(tf.data.AUTOTUNE)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data_dir", required=True, help="holds the built config (its validation split judges)")
    p.add_argument("--config", default="nsub_p01")
    p.add_argument("--pairs", type=int, default=16_000, help="substructure images (and as many macro-only)")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--workers", type=int, default=os.cpu_count())
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min_m_high", type=float, default=None, help="substructure images with m_high >= M only")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)

    from lens_tfds.config import get_config
    from lens_tfds.example import generate_from_seed

    for seed in (FIRST_SEED + 1, FIRST_SEED + 3):  # the substructure images are the builder's
        want = generate_from_seed(get_config(args.config), seed)["image"][..., 0]
        assert np.array_equal(substructure_and_twin(args.config, seed)[0], want), seed
    t0 = time.time()
    images = make_images(args.config, args.pairs, args.workers, args.min_m_high)
    print(f"made {3 * args.pairs} images in {time.time() - t0:.0f} s", flush=True)

    import keras

    import models
    from training.evaluate import predict_split
    from training.metrics import MASS_EDGES, report_comparison, roc_auc, tpr_at_fpr

    class Decoded:  # the validation split decoded once, predicted each epoch
        def __init__(self):
            import tensorflow_datasets as tfds
            ds = tfds.load(f"substructure/{args.config}", data_dir=args.data_dir, split="validation")
            arrays = [(b["image"], b["label"], b["m_high"]) for b in
                      tfds.as_numpy(ds.map(lambda e: {k: e[k] for k in ("image", "label", "m_high")}).batch(1024))]
            self.image, self.label, self.m_high = (np.concatenate(a) for a in zip(*arrays))

        def p(self, model):
            return model.predict(self.image, batch_size=512, verbose=0)[:, 1]

    val = Decoded()
    first = predict_split(models.build_model("paper_cnn"), args.config, args.data_dir, "validation", 512)
    assert np.array_equal(first["label"], val.label)  # the same examples, in the same order

    labels = np.concatenate([np.ones(args.pairs, np.int64), np.zeros(args.pairs, np.int64)])
    results = {}
    for arm in ("independent", "paired"):
        train_images = np.concatenate([images["sub"], images["twin" if arm == "paired" else "independent"]])
        keras.utils.set_random_seed(args.seed)
        model = models.build_model("paper_cnn")
        model.compile(optimizer=keras.optimizers.Adam(1e-3),
                      loss=keras.losses.SparseCategoricalCrossentropy(), jit_compile=True)
        ds = train_dataset(train_images, labels, 64, args.seed)
        curve = []
        for epoch in range(args.epochs):
            t = time.time()
            loss = model.fit(ds, epochs=1, verbose=0).history["loss"][-1]
            p_sub = val.p(model)
            curve.append(roc_auc(p_sub, val.label))
            print(f"{arm:11s} epoch {epoch}: loss {loss:.4f}, val AUC {curve[-1]:.4f} ({time.time() - t:.0f} s)",
                  flush=True)
        _, bins = tpr_at_fpr(p_sub, val.label, val.m_high, MASS_EDGES)
        results[arm] = {"val_auc": curve, "tpr_at_fpr_0.1": [b["tpr_at_fpr"]["0.1"] for b in bins]}

    title = f"validation AUC per epoch ({args.pairs} substructure + {args.pairs} macro-only training images, d4)"
    report_comparison(results, "arm", title, args.out, vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
