"""Examples per second that `training.stream` delivers, beside what a model consumes in training.

    python benchmarks/stream.py [--config nsub_p01] [--model paper_cnn] [--workers 1 15]
        [--batch_size 64] [--batches 12] [--steps 20]

One process, three kinds of figure:
  * start:  seconds from the first `next` of a fresh stream to its first batch (the fork server
            imports the simulator, the workers start, the first batch is simulated);
  * stream: examples/s of `stream_dataset(..., workers=W)` taken as fast as they come, over the
            last two thirds of --batches batches (the first third drains what was queued during the
            start); by default W = 1 and W = one per spare core (os.cpu_count() - 1);
  * train:  examples/s that `model.fit` consumes on batches already in memory (as
            benchmarks/train_speed.py times it: only the model, class weights as lens-fit), timed
            while no worker runs.
stream / train >= 1 means the workers keep up with the model. With W workers on a machine of
W + 1 cores, training and simulation share the cores, so the rate of `lens-fit --stream` is
below both figures.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def make_parser() -> argparse.ArgumentParser:
    """Returns the benchmark's argument parser."""
    from training.stream import default_workers

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="nsub_p01")
    p.add_argument("--model", default="paper_cnn")
    p.add_argument("--workers", type=int, nargs="+", default=sorted({1, default_workers()}),
                   help="worker counts to time (default: 1 and one per spare core)")
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--batches", type=int, default=12, help="stream batches timed per worker count")
    p.add_argument("--steps", type=int, default=20, help="timed training steps")
    return p


def stream_rate(args, workers: int):
    """Returns (seconds to the first batch, examples/s after it, one batch as numpy)."""
    from training.stream import stream_dataset

    it = iter(stream_dataset(args.config, 0, args.batch_size, args.batch_size, workers))
    start = time.perf_counter()
    first = tuple(t.numpy() for t in next(it))
    startup = time.perf_counter() - start
    skip = max(1, args.batches // 3)
    for _ in range(skip):
        next(it)
    start = time.perf_counter()
    for _ in range(args.batches - skip):
        next(it)
    rate = (args.batches - skip) * args.batch_size / (time.perf_counter() - start)
    del it  # terminates the pool before the next measurement
    return startup, rate, first


def train_rate(args, images, labels) -> float:
    """Returns examples/s consumed by `model.fit` on in-memory batches (the model alone)."""
    import keras
    import tensorflow as tf

    from training import fit
    from training.stream import stream_class_weights

    ds = tf.data.Dataset.from_tensors((images, labels)).repeat().prefetch(tf.data.AUTOTUNE)
    model = fit.compile_model(args.model, 1e-3)

    class Timer(keras.callbacks.Callback):
        def on_epoch_begin(self, epoch, logs=None):
            self.start = time.perf_counter()

        def on_epoch_end(self, epoch, logs=None):
            self.seconds = time.perf_counter() - self.start

    timer = Timer()  # epoch 1 traces and warms up; epoch 2 is timed
    model.fit(ds, epochs=2, steps_per_epoch=args.steps, class_weight=stream_class_weights(),
              callbacks=[timer], verbose=0)
    return args.steps * int(images.shape[0]) / timer.seconds


def main(argv=None) -> int:
    """Times the stream for each worker count, then the model; prints the table."""
    args = make_parser().parse_args(argv)
    if args.batches < 2:
        raise SystemExit("--batches must be at least 2")
    print(f"config {args.config}, model {args.model}, batch {args.batch_size}, "
          f"{os.cpu_count()} CPU cores", flush=True)
    rows, batch = [], None
    for workers in args.workers:
        startup, rate, batch = stream_rate(args, workers)
        rows.append((workers, startup, rate))
        print(f"  stream, {workers} workers: {rate:.1f} examples/s (first batch after {startup:.0f} s)", flush=True)
    train = train_rate(args, *batch)
    print(f"{'workers':>7} {'start s':>8} {'stream ex/s':>12} {'train ex/s':>11} {'stream/train':>13}")
    for workers, startup, rate in rows:
        print(f"{workers:>7} {startup:>8.0f} {rate:>12.1f} {train:>11.0f} {rate / train:>13.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
