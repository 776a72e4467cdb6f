"""tf.data input pipeline: `tfds.load` -> (image, label) batches, rotations, class weights.

Training batches are shuffled and every image is rotated by its own uniform angle in
[0, 2 pi) on every epoch; validation and test batches are neither shuffled nor rotated.

Rotation fill choice. A rotated square leaves its four corners without source pixels. They are
filled by *reflection* across the image edge, with *nearest-neighbour* sampling, so that:
  * every output pixel is an observed pixel value: the noise keeps its distribution (bilinear
    interpolation would average neighbours and lower the white-noise variance by up to 4x,
    making rotated training images look less noisy than the unrotated validation images);
  * the corners stay noisy like the rest of the sky instead of turning into zero-valued
    triangles that never occur in validation, test or real images.
The arcs (Einstein radius 1 arcsec in a 5 arcsec field) lie inside the inscribed circle, so the
fill only ever shows sky noise and the faint outskirts of the source. Rotation is about the
centre pixel (39, 39), which therefore keeps its value exactly.

Reproducibility: the angles come from stateless random ops seeded per batch from
`tf.data.Dataset.random(seed)`, so a seed fixes them whatever the parallelism
(`keras.layers.RandomRotation` with `num_parallel_calls` does not).
"""
from __future__ import annotations

import math
import os

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

DATASET = "substructure"
NUM_CLASSES = 2
SHUFFLE_BUFFER = 10_000


class DataError(ValueError):
    """A dataset that cannot be used: unknown config, missing data_dir, never built."""


def built_configs(data_dir: str) -> list[str]:
    """Returns the names of the configs with a prepared version in data_dir."""
    root = os.path.join(data_dir, DATASET)
    if not tf.io.gfile.isdir(root):
        return []
    return sorted(c for c in tf.io.gfile.listdir(root)
                  if tf.io.gfile.glob(os.path.join(root, c.rstrip("/"), "*", "dataset_info.json")))


def check_built(config_name: str, data_dir: str) -> tfds.core.DatasetBuilder:
    """Returns the TFDS builder of a prepared `substructure/config_name` in data_dir.

    The builder is read from the prepared files, so `lens_tfds` (the simulator, slow to import)
    is not needed to train. Raises DataError with a message that says how to build it.
    """
    if not tf.io.gfile.isdir(data_dir):
        raise DataError(f"data_dir {data_dir!r} does not exist")
    try:
        builder = tfds.builder(f"{DATASET}/{config_name}", data_dir=data_dir)
        prepared = builder.is_prepared()
    except (tfds.core.registered.DatasetNotFoundError, ValueError, FileNotFoundError):
        prepared = False
    if not prepared:
        built = built_configs(data_dir)
        raise DataError(
            f"config {config_name!r} is not built in {data_dir!r} (built there: "
            f"{', '.join(built) if built else 'none'}); build it with: "
            f"tfds build lens_tfds/substructure --config {config_name} --data_dir {data_dir}")
    return builder


def split_size(config_name: str, data_dir: str, split: str) -> int:
    """Returns the number of examples in a built split."""
    return check_built(config_name, data_dir).info.splits[split].num_examples


def load_split(config_name: str, data_dir: str, split: str, shuffle_files: bool = False,
               seed: int = 0) -> tf.data.Dataset:
    """Returns unbatched (image float32 (79,79,1), label int64) pairs of one split, in file order
    unless shuffle_files."""
    check_built(config_name, data_dir)
    # as_supervised decodes faster here than PartialDecoding of the two features.
    return tfds.load(
        f"{DATASET}/{config_name}", data_dir=data_dir, split=split, shuffle_files=shuffle_files,
        as_supervised=True, read_config=tfds.ReadConfig(shuffle_seed=seed, try_autocache=False))


def rotate(images, angles) -> tf.Tensor:
    """Returns a batch (B, H, W, C) of square images rotated by per-image `angles` (B,) in
    radians about the centre pixel, in the sense of `np.rot90` (a quarter turn is exactly
    `np.rot90(images, 1, axes=(1, 2))`), with nearest-neighbour sampling and reflect fill.

    The same pixels as `tf.raw_ops.ImageProjectiveTransformV3(interpolation="NEAREST",
    fill_mode="REFLECT")` (but for rounding at exact half-pixel ties, a few pixels in 10^5),
    written as one XLA-compiled gather: about 5x faster on CPU, which
    keeps the input pipeline well ahead of the model.
    """
    images = tf.convert_to_tensor(images, tf.float32)
    n = images.shape[1]
    if n is None or n != images.shape[2] or images.shape[3] is None:
        raise ValueError(f"rotate needs square images of static size, got shape {images.shape}")
    return _rotate(images, tf.cast(angles, tf.float32))


@tf.function(jit_compile=True)
def _rotate(images, angles):
    n, channels = images.shape[1], images.shape[3]
    centre = (n - 1) / 2.0
    rows, cols = np.meshgrid(np.arange(n) - centre, np.arange(n) - centre, indexing="ij")
    cols = tf.constant(cols.reshape(1, -1), tf.float32)
    rows = tf.constant(rows.reshape(1, -1), tf.float32)
    cos, sin = tf.cos(angles)[:, None], tf.sin(angles)[:, None]
    # Output pixel (row, col) samples the input at the inversely rotated position.
    src_col = tf.cast(tf.round(cos * cols - sin * rows + centre), tf.int32)
    src_row = tf.cast(tf.round(sin * cols + cos * rows + centre), tf.int32)

    def reflect(i):  # ... c b a | a b c ... x y z | z y x ...: the edge pixel repeats
        i = tf.math.floormod(i, 2 * n)
        return tf.where(i >= n, 2 * n - 1 - i, i)

    batch = tf.shape(images)[0]
    index = reflect(src_row) * n + reflect(src_col) + tf.range(batch)[:, None] * (n * n)
    pixels = tf.reshape(images, [-1, channels])
    return tf.reshape(tf.gather(pixels, index), tf.shape(images))


def _random_rotate(batch_seed, batch):
    """Rotates a batch (images, labels) by uniform angles in [0, 2 pi) drawn statelessly."""
    images, labels = batch
    seed = tf.stack([batch_seed, tf.constant(0x5EED, tf.int64)])
    angles = tf.random.stateless_uniform(tf.shape(images)[:1], seed=seed, maxval=2 * math.pi)
    return rotate(images, angles), labels


def get_dataset(config_name: str, data_dir: str, split: str, batch_size: int, training: bool,
                seed: int = 0, cache: bool = True) -> tf.data.Dataset:
    """Returns a batched, prefetched tf.data.Dataset of (image (B,79,79,1) float32, label (B,) int64).

    training=True: examples shuffled anew each epoch and every image randomly rotated each
    epoch (both fixed by `seed`); training=False: file order, no rotation, deterministic.
    cache=True keeps the decoded split in memory after the first pass (about 25 kB an image,
    2 GB for a full 80,000-image training split): decoding TFDS records is the slowest step
    of the pipeline, and with the cache the shuffle can span the whole split.
    The last batch may be smaller than batch_size.
    """
    if batch_size <= 0:
        raise DataError(f"batch_size must be positive, got {batch_size}")
    ds = load_split(config_name, data_dir, split, shuffle_files=training, seed=seed)
    if cache:
        ds = ds.cache()
    if not training:
        return ds.batch(batch_size).prefetch(tf.data.AUTOTUNE)
    # Cached elements are shared, not copied, by the shuffle buffer: shuffle the whole split.
    buffer = split_size(config_name, data_dir, split) if cache else SHUFFLE_BUFFER
    ds = ds.shuffle(buffer, seed=seed, reshuffle_each_iteration=True)
    ds = ds.batch(batch_size, num_parallel_calls=tf.data.AUTOTUNE)
    # One int64 per batch, a different stream each epoch but the same streams for a given seed.
    batch_seeds = tf.data.Dataset.random(seed=seed, rerandomize_each_iteration=True)
    ds = tf.data.Dataset.zip(batch_seeds, ds)
    ds = ds.map(_random_rotate, num_parallel_calls=tf.data.AUTOTUNE)
    return ds.prefetch(tf.data.AUTOTUNE)


def label_counts(config_name: str, data_dir: str, split: str = "train") -> np.ndarray:
    """Returns the number of examples of each class (NUM_CLASSES,) in a split."""
    ds = load_split(config_name, data_dir, split).map(lambda image, label: label).batch(8192)
    counts = np.zeros(NUM_CLASSES, np.int64)
    for labels in ds.as_numpy_iterator():
        counts += np.bincount(labels, minlength=NUM_CLASSES)[:NUM_CLASSES]
    return counts


def weights_from_counts(counts) -> dict[int, float]:
    """Returns class weights w_c = N / N_c (N the total), as Keras' `class_weight` takes them.

    Raises DataError if a class has no examples (its weight would be infinite).
    """
    counts = np.asarray(counts, dtype=np.float64)
    if np.any(counts <= 0):
        raise DataError(f"every class needs examples to weight it; counts are {counts.tolist()}")
    total = counts.sum()
    return {c: float(total / n) for c, n in enumerate(counts)}


def class_weights(config_name: str, data_dir: str, split: str = "train") -> dict[int, float]:
    """Returns w_c = N / N_c from the label counts of `split` (the training split by default)."""
    return weights_from_counts(label_counts(config_name, data_dir, split))
