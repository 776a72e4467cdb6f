"""Does telling the network *where* the subhalo is make it learn faster? `paper_cnn` against the
same network with a 145-way head: 144 cells of a 12 x 12 grid over the image for "the most
massive subhalo is here", plus one class for "no substructure". P(substructure) = 1 - P(none).

Both train on the same images, in the same order, with the same d4 transforms (the target cell is
transformed with its image), Adam at 1e-3, batch 64, no class weights (the splits are balanced).
Each epoch prints the validation AUC of P(substructure) for both; the end prints the true-positive
rate at 10% false positives per m_high bin on the validation split.

    python benchmarks/localization.py --data_dir /work/data --config nsub_p01 --train_examples 40000 --epochs 8
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# This folder's training.py would hide the `training` package (see benchmarks/training.py).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
import tensorflow_datasets as tfds  # noqa: E402

CELLS = 12  # the grid of paper_cnn's last feature map (12 x 12)
NONE = CELLS * CELLS  # the class index of "no substructure"
NUM_PIXELS, PIXEL_SCALE = 79, 5.0 / 79  # lens_tfds.config's grid: 79 pixels over 5 arcsec


def target_cell(label, x_high, y_high) -> np.ndarray:
    """Returns the class (int64) of each example: row * 12 + col of the cell that holds
    (x_high, y_high) (arcsec; columns along x, rows along y) for substructure, NONE for macro-only.

    The cells split the 79-pixel side into 12 equal lengths, so the grid is symmetric about the
    image centre and every d4 transform of the image maps cells onto cells.
    """
    def cell(coord):  # coord in arcsec -> position in pixel lengths from the image edge, [0, 79)
        u = np.asarray(coord, np.float64) / PIXEL_SCALE + NUM_PIXELS / 2
        return np.clip(np.floor(u * CELLS / NUM_PIXELS), 0, CELLS - 1).astype(np.int64)

    return np.where(np.asarray(label) == 1, cell(y_high) * CELLS + cell(x_high), NONE)


def load(config, data_dir, split) -> dict:
    """Returns numpy arrays image (N, 79, 79, 1), label, m_high, cell of one split."""
    ds = tfds.load(f"substructure/{config}", data_dir=data_dir, split=split)
    ds = ds.map(lambda e: {k: e[k] for k in ("image", "label", "m_high", "x_high", "y_high")})
    arrays = {k: [] for k in ("image", "label", "m_high", "x_high", "y_high")}
    for batch in tfds.as_numpy(ds.batch(1024)):
        for k, v in batch.items():
            arrays[k].append(v)
    out = {k: np.concatenate(v) for k, v in arrays.items()}
    out["image"] = out["image"].astype(np.float32)
    out["cell"] = target_cell(out["label"], out["x_high"], out["y_high"])
    return out


def d4(image, cell, bits):
    """The same one of the 8 grid symmetries (bits: int64, k = bits % 4 quarter turns, then a
    left-right reflection if bits // 4 is odd) applied to an image (79, 79, 1) and to its cell."""
    onehot = tf.reshape(tf.one_hot(cell, NONE + 1)[:NONE], (CELLS, CELLS, 1))
    k = tf.cast(bits % 4, tf.int32)
    image, onehot = tf.image.rot90(image, k), tf.image.rot90(onehot, k)
    flip = (bits // 4) % 2 == 1
    image = tf.cond(flip, lambda: tf.image.flip_left_right(image), lambda: image)
    onehot = tf.cond(flip, lambda: tf.image.flip_left_right(onehot), lambda: onehot)
    flat = tf.reshape(onehot, [-1])
    moved = tf.where(tf.reduce_max(flat) > 0, tf.argmax(flat), tf.constant(NONE, tf.int64))
    return image, moved


def train_dataset(arrays, two_class: bool, batch, seed):
    """Shuffled, d4-augmented batches; the same order and transforms whatever the head."""
    ds = tf.data.Dataset.from_tensor_slices((arrays["image"], arrays["cell"]))
    ds = ds.shuffle(len(arrays["cell"]), seed=seed, reshuffle_each_iteration=True)
    ds = tf.data.Dataset.zip((ds, tf.data.Dataset.random(seed=seed)))
    ds = ds.map(lambda pair, bits: d4(pair[0], pair[1], tf.math.abs(bits)),
                num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    if two_class:
        ds = ds.map(lambda image, cell: (image, tf.cast(cell != NONE, tf.int64)))
    return ds.batch(batch, drop_remainder=True).prefetch(tf.data.AUTOTUNE)


def p_substructure(model, images, two_class: bool) -> np.ndarray:
    probs = model.predict(images, batch_size=512, verbose=0)
    return probs[:, 1] if two_class else 1.0 - probs[:, NONE]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data_dir", required=True)
    p.add_argument("--config", default="nsub_p01")
    p.add_argument("--train_examples", type=int, default=40_000)
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--heads", nargs="+", default=["two_class", "where"], choices=["two_class", "where"])
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)

    import keras

    from models import paper_cnn
    from training.evaluate import MASS_EDGES, report_comparison, roc_auc, tpr_at_fpr

    t0 = time.time()
    train = load(args.config, args.data_dir, f"train[:{args.train_examples}]")
    val = load(args.config, args.data_dir, "validation")
    sub = train["cell"] != NONE
    print(f"loaded {len(train['cell'])} training and {len(val['cell'])} validation images in "
          f"{time.time() - t0:.0f} s; substructure cells used: {len(np.unique(train['cell'][sub]))} of {NONE}",
          flush=True)

    results = {}
    for head in args.heads:
        two_class = head == "two_class"
        keras.utils.set_random_seed(args.seed)
        model = paper_cnn.make_model(num_classes=2 if two_class else NONE + 1, name=f"paper_cnn_{head}")
        model.compile(optimizer=keras.optimizers.Adam(1e-3),
                      loss=keras.losses.SparseCategoricalCrossentropy(), jit_compile=True)
        ds = train_dataset(train, two_class, args.batch_size, args.seed)
        curve = []
        for epoch in range(args.epochs):
            t = time.time()
            history = model.fit(ds, epochs=1, verbose=0)
            auc = roc_auc(p_substructure(model, val["image"], two_class), val["label"])
            curve.append(auc)
            print(f"{head:9s} epoch {epoch}: loss {history.history['loss'][-1]:.4f}, val AUC {auc:.4f} "
                  f"({time.time() - t:.0f} s)", flush=True)
        scores = p_substructure(model, val["image"], two_class)
        _, bins = tpr_at_fpr(scores, val["label"], val["m_high"], MASS_EDGES)
        results[head] = {"val_auc": curve, "params": model.count_params(),
                         "tpr_at_fpr_0.1": [b["tpr_at_fpr"]["0.1"] for b in bins]}

    title = f"validation AUC per epoch ({args.train_examples} training images, d4, batch {args.batch_size})"
    report_comparison(results, "head", title, args.out, vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
