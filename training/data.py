"""tf.data input pipeline: `tfds.load` -> (image, label) batches, augmentation, class weights.

Training batches are shuffled and every image is transformed anew each epoch by the chosen
augmentation (`AUGMENTATIONS`); validation and test batches are neither shuffled nor transformed.

- `d4` (the default): one of the 8 exact symmetries of the square pixel grid (quarter turns and
  reflections). Every output pixel is an input pixel, so the arcs and the noise are untouched.
- `rotate`: a uniform angle in [0, 2 pi), as the paper does, resampled by `ROTATE_INTERPOLATION`.
- `d4_rotate`: a random reflection, then a uniform angle: every rotation and reflection.
- `none`: the images as stored.
Why d4 is the default and which interpolation `rotate` uses: docs/experiments/augmentation.md
(`python benchmarks/rotation.py`).

Corners that a rotation brings in from outside the square are filled by reflection across the
edge, so they stay noisy sky like the rest of the image. Rotation is about the centre pixel.

Reproducibility: the transforms come from stateless random ops seeded per batch from
`tf.data.Dataset.random(seed)`, so a seed fixes them whatever the parallelism.

The cut (`lens-fit --min_train_m_high M`, `min_m_high` here): substructure examples whose stored
m_high is below M are left out (`kept_by_cut`), and the class counts that weight the loss count
what is left (`label_counts`).
"""
from __future__ import annotations

import functools
import logging
import math

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

from lens_common.built import DATASET, DataError, check_built

NUM_CLASSES = 2
SHUFFLE_BUFFER = 10_000
PIPELINE_SEED_STRIDE = 1_000_003  # seed offset between the input pipelines of a cluster


class _NoDtypeDeprecation(logging.Filter):
    """Drops the note "`FeatureConnector.dtype` is deprecated" that TFDS 4.9's own
    PartialDecoding logs (it reads `.dtype` itself): there is nothing for a user to change."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "dtype` is deprecated" not in record.getMessage()


logging.getLogger("absl").addFilter(_NoDtypeDeprecation())


def split_size(config_name: str, data_dir: str, split: str) -> int:
    """Returns the number of examples in a built split."""
    return check_built(config_name, data_dir).info.splits[split].num_examples


def data_version(config_name: str, data_dir: str | None) -> str:
    """Returns the builder version of the prepared config in data_dir that `load_split` reads,
    e.g. "2.0.0" (from its dataset_info.json)."""
    return str(check_built(config_name, data_dir).info.version)


def kept_by_cut(label, m_high, min_m_high: float):
    """Returns True (elementwise, numpy or tf alike) for the examples trained on under the cut
    `min_m_high` (M_sun): every macro-only one (label 0) and the substructure ones whose m_high
    (M_sun) is at least min_m_high. Compared in float32, the precision m_high is stored in."""
    return (label == 0) | (m_high >= np.float32(min_m_high))


def load_split(config_name: str, data_dir: str, split: str, shuffle_files: bool = False,
               seed: int = 0, input_context=None, target: str = "label",
               min_m_high: float | None = None) -> tf.data.Dataset:
    """Returns unbatched (image float32 (79,79,1), label int64) pairs of one split, in file order
    unless shuffle_files.

    min_m_high (M_sun): leave out the substructure examples whose stored m_high is below it
    (`kept_by_cut`); the dataset's cardinality is then the count of those kept (`shard_sizes`),
    asserted, so a count that disagrees with the filter fails rather than mis-weights.

    target="pixel": the second element is instead the pixel row * 79 + col of the most massive
    subhalo (x_high, y_high) for substructure images and -1 for macro-only ones (`get_dataset`
    turns it into the cell label of `models.where_cnn`).

    input_context (a `tf.distribute.InputContext`): only this input pipeline's share, its files
    (TFDS's `ReadConfig(input_context=...)`) when the split has a file for every pipeline, else
    every num_input_pipelines-th example (`shard_sizes` counts either).
    """
    check_built(config_name, data_dir)
    if target not in ("label", "pixel"):
        raise DataError(f"target {target!r} is not one of label, pixel")
    by_files = input_context is not None and _by_files(config_name, data_dir, split, input_context)
    # as_supervised decodes faster here than PartialDecoding of the two features.
    supervised = target == "label" and min_m_high is None
    features = ["image", "label"] + ["m_high"] * (min_m_high is not None) + ["x_high", "y_high"] * (target == "pixel")
    ds = tfds.load(
        f"{DATASET}/{config_name}", data_dir=data_dir, split=split, shuffle_files=shuffle_files,
        as_supervised=supervised,
        decoders=None if supervised else tfds.decode.PartialDecoding({k: True for k in features}),
        read_config=tfds.ReadConfig(
            shuffle_seed=seed, try_autocache=False, input_context=input_context if by_files else None))
    if min_m_high is not None:
        ds = ds.filter(lambda e: kept_by_cut(e["label"], e["m_high"], min_m_high))
    if target == "pixel":
        ds = ds.map(lambda e: (e["image"], subhalo_pixel(e["label"], e["x_high"], e["y_high"])),
                    num_parallel_calls=tf.data.AUTOTUNE)
    elif not supervised:
        ds = ds.map(lambda e: (e["image"], e["label"]), num_parallel_calls=tf.data.AUTOTUNE)
    if input_context is not None and not by_files:
        ds = ds.shard(input_context.num_input_pipelines, input_context.input_pipeline_id)
    if min_m_high is not None:
        pipelines, index = (1, 0) if input_context is None else (
            input_context.num_input_pipelines, input_context.input_pipeline_id)
        kept = shard_sizes(config_name, data_dir, split, pipelines, min_m_high)[index]
        ds = ds.apply(tf.data.experimental.assert_cardinality(kept))
    return ds


def _file_takes(config_name: str, data_dir: str, split: str) -> list[int]:
    """Returns the number of examples read from each file of `split` (a subsplit too)."""
    info = check_built(config_name, data_dir).info
    return [f.take for f in info.splits[split].file_instructions]


def _by_files(config_name, data_dir, split, input_context) -> bool:
    return len(_file_takes(config_name, data_dir, split)) >= input_context.num_input_pipelines


def shard_sizes(config_name: str, data_dir: str, split: str, num_pipelines: int,
                min_m_high: float | None = None) -> list[int]:
    """Returns the number of examples that each of `num_pipelines` input pipelines reads of
    `split` (`load_split` with an input_context), counting only those kept by the cut
    min_m_high (M_sun) if given.

    Without a cut the file instructions say it; with one, the pipelines' label and m_high
    features are read (`_labels_and_m_high`, nothing else decoded).
    """
    takes = _file_takes(config_name, data_dir, split)
    by_files = num_pipelines > 1 and len(takes) >= num_pipelines
    if min_m_high is None and by_files:
        return [sum(takes[i::num_pipelines]) for i in range(num_pipelines)]
    if min_m_high is None:
        total = sum(takes)
    elif by_files:  # each pipeline's own files, as load_split reads them
        return [int(kept_by_cut(*_labels_and_m_high(config_name, data_dir, split, num_pipelines, i),
                                min_m_high).sum()) for i in range(num_pipelines)]
    else:  # every num_pipelines-th kept example
        total = int(kept_by_cut(*_labels_and_m_high(config_name, data_dir, split), min_m_high).sum())
    return [len(range(i, total, num_pipelines)) for i in range(num_pipelines)]


@functools.lru_cache(maxsize=32)  # the class weights, the shares and the cardinality read the same
def _labels_and_m_high(config_name: str, data_dir: str | None, split: str, num_pipelines: int = 1,
                       pipeline: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Returns (label (N,) int64, m_high (N,) float32 in M_sun) of the examples of `split` that
    input pipeline `pipeline` of `num_pipelines` reads by files (all of them for one), decoding
    no other feature. Read-only arrays: they are cached."""
    context = None if num_pipelines == 1 else tf.distribute.InputContext(num_pipelines, pipeline)
    ds = tfds.load(f"{DATASET}/{config_name}", data_dir=data_dir, split=split,
                   decoders=tfds.decode.PartialDecoding({"label": True, "m_high": True}),
                   read_config=tfds.ReadConfig(try_autocache=False, input_context=context))
    labels, m_high = [np.zeros(0, np.int64)], [np.zeros(0, np.float32)]
    for batch in ds.batch(8192).as_numpy_iterator():
        labels.append(batch["label"])
        m_high.append(batch["m_high"])
    out = np.concatenate(labels), np.concatenate(m_high)
    for a in out:
        a.setflags(write=False)
    return out


NUM_PIXELS = 79
PIXEL_SCALE = 5.0 / NUM_PIXELS  # arcsec: the spec's 5" field of view (lens_tfds.config)


def subhalo_pixel(label, x_high, y_high) -> tf.Tensor:
    """Returns row * 79 + col (int64) of the pixel nearest to (x_high, y_high) (arcsec, columns
    along x, rows along y, origin at the centre pixel) where label is 1, else -1."""
    centre = (NUM_PIXELS - 1) / 2

    def index(coord):
        i = tf.round(tf.cast(coord, tf.float32) / PIXEL_SCALE + centre)
        return tf.cast(tf.clip_by_value(i, 0, NUM_PIXELS - 1), tf.int64)

    return tf.where(tf.cast(label, tf.int64) == 1, index(y_high) * NUM_PIXELS + index(x_high),
                    tf.constant(-1, tf.int64))


def augment_with_cells(images, pixels, seed, augmentation: str):
    """Returns (images, cells): the batch transformed as `augment` does (same seed, same
    transforms) and the `models.where_cnn` cell of each subhalo pixel carried along with it
    (`where_cnn.NONE` where pixels is -1).

    The pixel rides as a one-hot second channel, so it moves exactly as the image does; after an
    interpolated rotation it is where that channel peaks.
    """
    from models.where_cnn import NONE, cell_of_pixel

    n = NUM_PIXELS
    marks = tf.reshape(tf.one_hot(pixels, n * n, dtype=images.dtype), (-1, n, n, 1))
    moved = augment(tf.concat([images, marks], axis=-1), seed, augmentation)
    peak = tf.argmax(tf.reshape(moved[..., 1], (-1, n * n)), axis=-1)
    cells = tf.where(pixels >= 0, cell_of_pixel(peak // n, peak % n), tf.constant(NONE, tf.int64))
    return moved[..., :1], cells


AUGMENTATIONS = ("d4", "rotate", "d4_rotate", "none")
DEFAULT_AUGMENTATION = "d4"
INTERPOLATIONS = ("nearest", "bilinear", "bicubic")
ROTATE_INTERPOLATION = "bicubic"


def rotate(images, angles, interpolation: str = "nearest", flips=None) -> tf.Tensor:
    """Returns a batch (B, H, W, C) of square images, each first reflected left-right where
    `flips` (B,) is true, then rotated by its angle (B,) in radians about the centre pixel, in
    the sense of `np.rot90` (a quarter turn is exactly `np.rot90(images, 1, axes=(1, 2))`).

    interpolation: "nearest" (every output pixel an input pixel), "bilinear" or "bicubic" (Keys'
    cubic convolution, a = -0.5); outside the square the input is continued by reflection.
    Nearest and bilinear give the pixels of `tf.raw_ops.ImageProjectiveTransformV3` with
    fill_mode="REFLECT" (tested); as one XLA-compiled gather it is about 5x faster on CPU.
    """
    images = tf.convert_to_tensor(images, tf.float32)
    n = images.shape[1]
    if n is None or n != images.shape[2] or images.shape[3] is None:
        raise ValueError(f"rotate needs square images of static size, got shape {images.shape}")
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation {interpolation!r} is not one of {INTERPOLATIONS}")
    angles = tf.cast(angles, tf.float32)
    flips = tf.zeros_like(angles, tf.bool) if flips is None else tf.cast(flips, tf.bool)
    return _TRANSFORMS[interpolation](images, angles, flips)


def _taps(position, interpolation, cubic_a):
    """(integer offsets, weights) of the 1-d interpolation kernel at real `position` (pixels)."""
    if interpolation == "nearest":
        return [tf.cast(tf.round(position), tf.int32)], [None]
    base = tf.floor(position)
    t = position - base
    base = tf.cast(base, tf.int32)
    if interpolation == "bilinear":
        return [base, base + 1], [1 - t, t]
    a = cubic_a
    w = [((a * (t + 1) - 5 * a) * (t + 1) + 8 * a) * (t + 1) - 4 * a,
         ((a + 2) * t - (a + 3)) * t * t + 1,
         ((a + 2) * (1 - t) - (a + 3)) * (1 - t) * (1 - t) + 1]
    w.append(1 - w[0] - w[1] - w[2])
    return [base - 1, base, base + 1, base + 2], w


def _make_transform(interpolation, cubic_a=-0.5):
    """The compiled transform; cubic_a = -0.5 is Keys' (1981) cubic convolution, which reproduces
    quadratics (Pillow's transforms use -1)."""
    @tf.function(jit_compile=True)
    def transform(images, angles, flips):
        n, channels = images.shape[1], images.shape[3]
        centre = (n - 1) / 2.0
        rows, cols = np.meshgrid(np.arange(n) - centre, np.arange(n) - centre, indexing="ij")
        cols = tf.constant(cols.reshape(1, -1), tf.float32)
        rows = tf.constant(rows.reshape(1, -1), tf.float32)
        cos, sin = tf.cos(angles)[:, None], tf.sin(angles)[:, None]
        # Output pixel (row, col) samples the input at the inversely rotated position, and a
        # reflected image samples column -col.
        src_col = (cos * cols - sin * rows) * tf.where(flips, -1.0, 1.0)[:, None] + centre
        src_row = sin * cols + cos * rows + centre

        def reflect(i):  # ... c b a | a b c ... x y z | z y x ...: the edge pixel repeats
            i = tf.math.floormod(i, 2 * n)
            return tf.where(i >= n, 2 * n - 1 - i, i)

        offset = tf.range(tf.shape(images)[0])[:, None] * (n * n)
        pixels = tf.reshape(images, [-1, channels])
        out = 0.0
        row_taps, row_w = _taps(src_row, interpolation, cubic_a)
        col_taps, col_w = _taps(src_col, interpolation, cubic_a)
        for r, wr in zip(row_taps, row_w):
            for c, wc in zip(col_taps, col_w):
                value = tf.gather(pixels, reflect(r) * n + reflect(c) + offset)
                out += value if wr is None else value * (wr * wc)[..., None]
        return tf.reshape(out, tf.shape(images))
    return transform


_TRANSFORMS = {name: _make_transform(name) for name in INTERPOLATIONS}


def augment(images, seed, augmentation: str) -> tf.Tensor:
    """Returns the batch `images` (B, H, W, C) transformed by `augmentation` (one of
    AUGMENTATIONS), drawn statelessly from `seed` (shape (2,) int)."""
    if augmentation not in AUGMENTATIONS:
        raise ValueError(f"augmentation {augmentation!r} is not one of {AUGMENTATIONS}")
    if augmentation == "none":
        return images
    shape = tf.shape(images)[:1]
    seeds = tf.random.experimental.stateless_split(seed, 2)
    flips = tf.random.stateless_uniform(shape, seed=seeds[0]) < 0.5
    if augmentation == "d4":
        turns = tf.random.stateless_uniform(shape, seed=seeds[1], maxval=4, dtype=tf.int32)
        return rotate(images, tf.cast(turns, tf.float32) * (math.pi / 2), "nearest", flips)
    angles = tf.random.stateless_uniform(shape, seed=seeds[1], maxval=2 * math.pi)
    if augmentation == "rotate":
        flips = tf.zeros_like(flips)
    return rotate(images, angles, ROTATE_INTERPOLATION, flips)


def get_dataset(config_name: str, data_dir: str, split: str, batch_size: int, training: bool,
                seed: int = 0, cache: bool = True,
                augmentation: str = DEFAULT_AUGMENTATION, input_context=None,
                num_batches: int | None = None, target: str = "label",
                min_m_high: float | None = None) -> tf.data.Dataset:
    """Returns a batched, prefetched tf.data.Dataset of (image (B,79,79,1) float32, label (B,) int64).

    training=True: examples shuffled anew each epoch and every image transformed by
    `augmentation` each epoch (both fixed by `seed`); training=False: file order, untransformed,
    deterministic.
    cache=True keeps the decoded split in memory after the first pass (about 25 kB an image,
    2 GB for a full 80,000-image training split): decoding TFDS records is the slowest step
    of the pipeline, and with the cache the shuffle can span the whole split.
    The last batch may be smaller than batch_size.

    input_context: read only this input pipeline's share (`load_split`); pipeline i > 0 draws its
    shuffle and transforms from seed + i * PIPELINE_SEED_STRIDE, so pipeline 0 is the one-machine
    dataset. num_batches: exactly this many full batches per pass (training only), so that every
    worker of a cluster takes the same number of steps.
    target="cell" (training only): labels are the cells of `models.where_cnn`, moved with each
    transformed image (`augment_with_cells`); the images and transforms are those of "label".
    min_m_high (M_sun): the cut of `load_split`, applied before the cache and the shuffle (the
    training run's `--min_train_m_high`; None keeps the config's mix).
    """
    if batch_size <= 0:
        raise DataError(f"batch_size must be positive, got {batch_size}")
    if augmentation not in AUGMENTATIONS:
        raise DataError(f"augmentation {augmentation!r} is not one of {', '.join(AUGMENTATIONS)}")
    if input_context is not None:
        seed += PIPELINE_SEED_STRIDE * input_context.input_pipeline_id
    if target not in ("label", "cell") or (target == "cell" and not training):
        raise DataError(f"target {target!r} is not label, or cell for a training dataset")
    ds = load_split(config_name, data_dir, split, shuffle_files=training, seed=seed,
                    input_context=input_context, target="pixel" if target == "cell" else "label",
                    min_m_high=min_m_high)
    if cache:
        ds = ds.cache()
    if not training:
        return ds.batch(batch_size).prefetch(tf.data.AUTOTUNE)
    # Cached elements are shared, not copied, by the shuffle buffer: shuffle the whole share.
    if cache:
        pipelines = input_context.num_input_pipelines if input_context is not None else 1
        # Uncut share sizes: with a cut, a buffer above the share is the same whole-share shuffle.
        buffer = max(shard_sizes(config_name, data_dir, split, pipelines))
    else:
        buffer = SHUFFLE_BUFFER
    ds = ds.shuffle(buffer, seed=seed, reshuffle_each_iteration=True)
    if num_batches is None:
        ds = ds.batch(batch_size, num_parallel_calls=tf.data.AUTOTUNE)
    else:
        ds = ds.batch(batch_size, drop_remainder=True, num_parallel_calls=tf.data.AUTOTUNE)
        ds = ds.take(num_batches)
    # One int64 per batch, a different stream each epoch but the same streams for a given seed.
    batch_seeds = tf.data.Dataset.random(seed=seed, rerandomize_each_iteration=True)
    ds = tf.data.Dataset.zip(batch_seeds, ds)

    def transform(batch_seed, batch):
        images, labels = batch
        seed = tf.stack([batch_seed, tf.constant(0x5EED, tf.int64)])
        if target == "cell":
            return augment_with_cells(images, labels, seed, augmentation)
        return augment(images, seed, augmentation), labels

    ds = ds.map(transform, num_parallel_calls=tf.data.AUTOTUNE)
    return ds.prefetch(tf.data.AUTOTUNE)


def label_counts(config_name: str, data_dir: str, split: str = "train",
                 min_m_high: float | None = None) -> np.ndarray:
    """Returns the number of examples of each class (NUM_CLASSES,) in a split, of those kept by the
    cut min_m_high (M_sun) if given. Reads the stored label and m_high features only."""
    check_built(config_name, data_dir)
    labels, m_high = _labels_and_m_high(config_name, data_dir, split)
    if min_m_high is not None:
        labels = labels[kept_by_cut(labels, m_high, min_m_high)]
    return np.bincount(labels, minlength=NUM_CLASSES)[:NUM_CLASSES].astype(np.int64)


def weights_from_counts(counts) -> dict[int, float]:
    """Returns class weights w_c = N / N_c (N the total), as Keras' `class_weight` takes them.

    Raises DataError if a class has no examples (its weight would be infinite).
    """
    counts = np.asarray(counts, dtype=np.float64)
    if np.any(counts <= 0):
        raise DataError(f"every class needs examples to weight it; counts are {counts.tolist()}")
    total = counts.sum()
    return {c: float(total / n) for c, n in enumerate(counts)}


def class_weights(config_name: str, data_dir: str, split: str = "train",
                  min_m_high: float | None = None) -> dict[int, float]:
    """Returns w_c = N / N_c from the label counts of `split` (the training split by default),
    counting what is trained on: only the examples kept by the cut min_m_high (M_sun) if given.

    Raises DataError when a class has no examples, naming the cut if it emptied one.
    """
    counts = label_counts(config_name, data_dir, split, min_m_high)
    if min_m_high is not None and counts[1] == 0:
        raise DataError(f"--min_train_m_high {min_m_high:g} leaves no substructure example in "
                        f"{config_name} {split} (its largest m_high is below it)")
    return weights_from_counts(counts)
