"""Unlimited training data: examples simulated on the fly by worker processes, fed to tf.data.

Seeds. With N examples per epoch, training epoch e (from 0) is made of the seeds
`stream_seeds(e, N)` = STREAM_OFFSET + e * N + [0, N). The stored splits use the seeds
SPLIT_OFFSETS[split] + index with index < 1e9, all below 3e9 = STREAM_OFFSET, so the stream never
repeats a stored example. STREAM_OFFSET is a multiple of 4: seed % 2 is the class and
(seed // 2) % 2 the m_high half, as in the stored splits.

The cut (`lens-fit --min_train_m_high M`): position p = e * N + i of the stream holds the seed
STREAM_OFFSET + p when p is even (macro-only, all kept), and when p is odd the (p // 2)-th of the
substructure seeds STREAM_OFFSET + 1, + 3, ... whose m_high is at least M
(`stream_order`). m_high comes from the seed alone (`lens_tfds.example.m_high_from_seed`, the draw
that makes the example), so which seeds are used is a pure function of (config, M, p): a resumed
run walks the seeds before its epoch (tens of microseconds each) and trains on the same ones.
Every batch still holds B/2 of each class, so the class weights stay {0: 2, 1: 2}. Without a cut
position p holds STREAM_OFFSET + p, as above.

Order. Batch b of the stream (counted from epoch 0) holds the seeds STREAM_OFFSET + b * B + [0, B),
in an order permuted per batch, and is augmented like `training.data.get_dataset`'s training
batches; the permutation and the transforms are drawn statelessly from (seed, b). So a batch
depends on nothing but (config, N, B, seed, augmentation, b), whatever the number of workers, and
a run resumed at epoch k (`start_epoch=k`) gets exactly the batches that the uninterrupted run
trained on from epoch k on. There is no shuffle across batches: every example is an independent
draw given its class, so consecutive seeds are as random as shuffled ones, and each batch holds
B/2 examples of each class (a stratified batch, B even). A shuffle buffer spanning batches would
carry seeds of one epoch into the next, and a resumed run would then not see the same seeds.

Workers are processes of the 'forkserver' context (TensorFlow in the parent does not survive a
fork), forked from a server that has imported lens_tfds once. They run BLAS on one thread, as the
builder's workers do, and import no TensorFlow.
"""
from __future__ import annotations

import atexit
import collections
import itertools
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator

STREAM_OFFSET = 3_000_000_000  # first stream seed: a multiple of 4, above every stored split's seeds
IN_FLIGHT_PER_WORKER = 4  # seeds submitted to the pool ahead of the one tf.data waits for, per worker
EXIT_WAIT_S = 10.0  # at exit, how long to wait for a generator to leave its wait for a result
# A seed not made after this long is submitted again: its worker died (a Pool replaces dead
# workers, not their tasks), and an example is a pure function of its seed.
STALL_S = 120.0


def default_workers() -> int:
    """Returns the default number of worker processes: one per spare core, at least 1."""
    return max(1, (os.cpu_count() or 1) - 1)


def stream_seeds(epoch: int, examples_per_epoch: int) -> range:
    """Returns the seeds of training epoch `epoch` (from 0) of a stream of N examples per epoch."""
    first = STREAM_OFFSET + epoch * examples_per_epoch
    return range(first, first + examples_per_epoch)


def stream_class_weights() -> dict[int, float]:
    """Returns the class weights w_c = N / N_c of the stream: half of any even run of consecutive
    positions is each class, with or without a cut (`stream_order`), so {0: 2.0, 1: 2.0}."""
    from training.data import NUM_CLASSES, weights_from_counts

    return weights_from_counts([1] * NUM_CLASSES)


def stream_data_version() -> str:
    """Returns the version of the `substructure` builder whose examples the stream simulates
    (`lens_tfds.generate_from_seed` is what that builder writes), e.g. "2.0.0"."""
    import tensorflow_datasets as tfds

    import lens_tfds  # noqa: F401  registers the builder
    from training.data import DATASET

    return str(tfds.builder_cls(DATASET).VERSION)


def check_min_m_high(config_name: str, min_m_high: float | None) -> None:
    """Raises DataError for a cut that is not a positive number, or that no substructure example of
    the config passes (at or above the top of its m_high range, M_sun): the stream would never
    find one."""
    from training.data import DataError

    if min_m_high is None:
        return
    import lens_tfds

    if not min_m_high > 0:
        raise DataError(f"--min_train_m_high must be a positive mass in M_sun, got {min_m_high}")
    top = lens_tfds.get_config(config_name).m_range[1]
    if min_m_high >= top:
        raise DataError(f"--min_train_m_high {min_m_high:g} leaves no substructure example of "
                        f"{config_name} to stream (its m_high lies below {top:g} M_sun)")


def stream_order(config_name: str, start: int, min_m_high: float | None = None) -> Iterator[int]:
    """Yields the seeds of the stream from position `start` on (epoch e of N examples starts at
    e * N), forever, in the order trained: STREAM_OFFSET + p at position p without a cut; with
    the cut min_m_high (M_sun), the module docstring's seeds (substructure seeds whose m_high is
    below it are skipped). A start past position 0 first walks the start // 2 substructure seeds
    before it."""
    substructure = itertools.count(STREAM_OFFSET + 1, 2)
    if min_m_high is not None:
        import lens_tfds
        from lens_tfds.example import m_high_from_seed
        from training.data import kept_by_cut

        config = lens_tfds.get_config(config_name)
        substructure = (s for s in substructure if kept_by_cut(1, m_high_from_seed(config, s), min_m_high))
    substructure = itertools.islice(substructure, start // 2, None)  # lazy: walked at the first odd p
    for position in itertools.count(start):
        yield STREAM_OFFSET + position if position % 2 == 0 else next(substructure)


def epoch_seeds(config_name: str, epoch: int, examples_per_epoch: int,
                min_m_high: float | None = None) -> list[int]:
    """Returns the seeds of training epoch `epoch` (from 0) of a stream of N examples per epoch, in
    order, under the cut min_m_high (M_sun; None: `stream_seeds(epoch, N)`)."""
    return list(itertools.islice(stream_order(config_name, epoch * examples_per_epoch, min_m_high),
                                 examples_per_epoch))


_WORKER = {}


def _init_worker(config_name: str) -> None:
    import threadpoolctl

    import lens_tfds

    _WORKER["blas"] = threadpoolctl.threadpool_limits(limits=1, user_api="blas")
    _WORKER["config"] = lens_tfds.get_config(config_name)


def _make(seed: int):
    """(image (n, n, 1) float32, counts/s per pixel; label int) of the example with this seed."""
    import lens_tfds

    example = lens_tfds.generate_from_seed(_WORKER["config"], seed)
    return example["image"], example["label"]


def _examples(config_name: str, seeds: Iterable[int], workers: int):
    """Yields (image, label) for `seeds` (`stream_order`) in order, made by a pool of `workers`
    processes with at most IN_FLIGHT_PER_WORKER * workers seeds queued.

    Closing the generator (tf.data does when its iterator is deleted) terminates the pool. At exit,
    a generator waiting for a result returns first: a tf.data thread left inside Python would
    deadlock the interpreter's shutdown, which destroys the iterator and waits for that thread. A
    worker whose parent was killed reads the end of its task pipe and exits.
    """
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["lens_tfds"])  # no effect once this process's server runs
    pool = ctx.Pool(workers, initializer=_init_worker, initargs=(config_name,))
    exiting, idle = threading.Event(), threading.Event()

    def on_exit():  # before multiprocessing's own exit handler, which terminates the pool
        exiting.set()
        if idle.wait(EXIT_WAIT_S):
            time.sleep(0.5)  # tf.data calls the generator's finalize function: let it, in Python

    atexit.register(on_exit)
    try:
        pending = collections.deque()
        for seed in seeds:
            if exiting.is_set():
                return
            pending.append((seed, pool.apply_async(_make, (seed,))))
            if len(pending) < IN_FLIGHT_PER_WORKER * workers:
                continue
            head, result = pending.popleft()
            attempts = [result]
            idle.clear()
            since = time.monotonic()
            while not any(r.ready() for r in attempts):
                if exiting.is_set():
                    return
                attempts[-1].wait(0.1)
                if time.monotonic() - since > STALL_S:
                    print(f"stream: seed {head} not made in {STALL_S:g} s (a worker died?); making it again",
                          file=sys.stderr, flush=True)
                    attempts.append(pool.apply_async(_make, (head,)))
                    since = time.monotonic()
            idle.set()
            yield next(r for r in attempts if r.ready()).get()
    finally:
        atexit.unregister(on_exit)
        pool.terminate()
        pool.join()
        idle.set()


def stream_dataset(config_name: str, start_epoch: int, examples_per_epoch: int, batch_size: int,
                   workers: int | None = None, seed: int = 0, augmentation: str = "d4",
                   min_m_high: float | None = None):
    """Returns an infinite tf.data.Dataset of (image (B,79,79,1) float32 in counts/s, label (B,)
    int64) batches, B = batch_size (the global batch), as `training.data.get_dataset(...,
    training=True)` gives them, of the examples `lens_tfds.generate_from_seed(config, s)` for s in
    epoch_seeds(start_epoch, N, min_m_high), then the next epochs' seeds (module docstring: order,
    resume, the cut min_m_high in M_sun).

    examples_per_epoch N must be a multiple of batch_size, so that Keras `fit` with
    steps_per_epoch = N // batch_size trains epoch e on exactly stream_seeds(e, N). workers: the
    processes simulating examples (None: `default_workers()`), started when the dataset is first
    iterated, one pool per iterator, terminated when the iterator is deleted or the process exits.
    They import the main module, as multiprocessing's 'spawn' and 'forkserver' workers do: a script
    that calls this must keep its work under `if __name__ == "__main__":`.
    Raises DataError for arguments that cannot be used.
    """
    from training.data import AUGMENTATIONS, DataError, augment

    workers = default_workers() if workers is None else workers
    if min(examples_per_epoch, batch_size, workers) <= 0 or start_epoch < 0:
        raise DataError(f"need examples_per_epoch, batch_size, workers > 0 and start_epoch >= 0, got "
                        f"{examples_per_epoch}, {batch_size}, {workers} and {start_epoch}")
    if examples_per_epoch % batch_size:
        raise DataError(f"examples_per_epoch ({examples_per_epoch}) must be a multiple of the batch "
                        f"size ({batch_size})")
    if augmentation not in AUGMENTATIONS:
        raise DataError(f"augmentation {augmentation!r} is not one of {', '.join(AUGMENTATIONS)}")
    import tensorflow as tf

    import lens_tfds

    try:
        n = lens_tfds.get_config(config_name).num_pixels
    except ValueError as err:  # an unknown config
        raise DataError(str(err)) from None
    check_min_m_high(config_name, min_m_high)
    start = start_epoch * examples_per_epoch
    ds = tf.data.Dataset.from_generator(
        lambda: _examples(config_name, stream_order(config_name, start, min_m_high), workers),
        output_signature=(tf.TensorSpec((n, n, 1), tf.float32), tf.TensorSpec((), tf.int64)))
    ds = ds.batch(batch_size, drop_remainder=True)
    ds = ds.enumerate(start=start_epoch * (examples_per_epoch // batch_size))

    def transform(position, batch):
        images, labels = batch
        keys = tf.random.experimental.stateless_split(tf.stack([tf.constant(seed, tf.int64), position]), 2)
        order = tf.argsort(tf.random.stateless_uniform([batch_size], seed=keys[0]))
        return augment(tf.gather(images, order), keys[1], augmentation), tf.gather(labels, order)

    return ds.map(transform, num_parallel_calls=tf.data.AUTOTUNE).prefetch(tf.data.AUTOTUNE)
