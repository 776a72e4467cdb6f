"""Training throughput (images/s) of a model on 1 and 2 replicas, beside the input pipeline's own.

    python benchmarks/train_speed.py --config single_p01 --data_dir DIR [--replicas 1 2]
        [--variants plain xla mixed xla_mixed]

Each replica count runs in a fresh process (logical CPU devices must be set before TensorFlow
starts). On a machine with GPUs, R replicas are the first R GPUs; without, R logical CPUs
(`lens-fit --cpu_replicas R`). Three figures per replica count, all at the global batch
64 x R:
  * train:    `model.fit` steps on batches already in memory, so only the model is timed;
  * pipeline: `training.data.get_dataset(..., training=True)` alone (shuffle, augment, batch
              from the in-memory cache), epochs back to back after a first one that fills the
              cache; the first epoch (read and decode the TFDS files) is shown apart;
  * ratio:    pipeline / train, which must be >= 3 for the pipeline never to starve training.
Variants of the training step: `plain` (Keras' default, no XLA on CPU), `xla` (jit_compile=True),
`mixed` (the mixed_float16 policy, for GPUs), `xla_mixed` (both).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
MIN_RATIO = 3.0
VARIANTS = ("plain", "xla", "mixed", "xla_mixed")


def make_parser() -> argparse.ArgumentParser:
    """Returns the benchmark's argument parser."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="single_p01")
    p.add_argument("--data_dir", required=True)
    p.add_argument("--model", default="paper_cnn")
    p.add_argument("--replicas", type=int, nargs="+", default=[1, 2])
    p.add_argument("--batch_size", type=int, default=64, help="per replica")
    p.add_argument("--steps", type=int, default=40, help="timed training steps")
    p.add_argument("--pipeline_images", type=int, default=20000, help="images timed from the pipeline")
    p.add_argument("--variants", nargs="+", default=["plain"], choices=VARIANTS,
                   help="training-step variants, each timed in its own process")
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--variant", default="plain", choices=VARIANTS, help=argparse.SUPPRESS)
    return p


def make_strategy(replicas: int):
    """Returns a strategy over `replicas` GPUs if there are GPUs, else over logical CPUs."""
    import tensorflow as tf

    gpus = tf.config.list_physical_devices("GPU")
    if gpus:
        if replicas > len(gpus):
            raise SystemExit(f"asked for {replicas} replicas, found {len(gpus)} GPUs")
        return tf.distribute.MirroredStrategy([f"/gpu:{i}" for i in range(replicas)])
    from training.fit import make_strategy as fit_strategy

    return fit_strategy(replicas)


def pipeline_rate(args, global_batch: int) -> tuple[float, float]:
    """Returns images/s delivered by the training pipeline alone: (first epoch, which reads and
    decodes the TFDS files into the cache; later epochs, in steady state)."""
    from training import data

    ds = data.get_dataset(args.config, args.data_dir, "train", global_batch, training=True)
    start = time.perf_counter()
    first = sum(int(images.shape[0]) for images, _ in ds) / (time.perf_counter() - start)
    # Later epochs back to back: with a small benchmark split, the start of each epoch (a new
    # iterator, refilling the shuffle buffer) would otherwise weigh far more than on a real one.
    batches = iter(ds.repeat())
    next(batches)
    start, seen = time.perf_counter(), 0
    while seen < args.pipeline_images:
        seen += int(next(batches)[0].shape[0])
    return first, seen / (time.perf_counter() - start)


def train_rate(args, strategy, global_batch: int) -> float:
    """Returns images/s consumed by `model.fit` on in-memory batches (the model alone)."""
    import keras
    import tensorflow as tf

    from training import data, fit

    images, labels = next(iter(data.get_dataset(args.config, args.data_dir, "train",
                                                global_batch, training=True)))
    reps = -(-global_batch // int(images.shape[0]))  # a tiny split still fills a global batch
    ds = tf.data.Dataset.from_tensor_slices((tf.tile(images, [reps, 1, 1, 1]), tf.tile(labels, [reps])))
    ds = ds.repeat().batch(global_batch, drop_remainder=True).prefetch(tf.data.AUTOTUNE)
    if "mixed" in args.variant:
        keras.mixed_precision.set_global_policy("mixed_float16")
    with strategy.scope():
        model = fit.compile_model(args.model, 1e-3, jit_compile="xla" in args.variant)

    class Timer(keras.callbacks.Callback):
        def on_epoch_begin(self, epoch, logs=None):
            self.start = time.perf_counter()

        def on_epoch_end(self, epoch, logs=None):
            self.seconds = time.perf_counter() - self.start

    timer = Timer()
    # Epoch 1 traces and warms up; epoch 2 is timed. Class weights as in lens-fit.
    model.fit(ds, epochs=2, steps_per_epoch=args.steps, class_weight={0: 2.0, 1: 2.0},
              callbacks=[timer], verbose=0)
    return args.steps * global_batch / timer.seconds


def worker(args) -> None:
    """Measures one replica count and prints one JSON line."""
    strategy = make_strategy(args.worker)
    replicas = strategy.num_replicas_in_sync
    global_batch = args.batch_size * replicas
    train = train_rate(args, strategy, global_batch)
    first_epoch, pipeline = pipeline_rate(args, global_batch)
    import tensorflow as tf

    device = "GPU" if tf.config.list_physical_devices("GPU") else "CPU"
    print("RESULT " + json.dumps({"replicas": replicas, "device": device, "variant": args.variant,
                                  "global_batch": global_batch, "train": train,
                                  "pipeline": pipeline, "first_epoch": first_epoch}), flush=True)


def main(argv=None) -> int:
    """Runs one worker process per replica count and prints the table."""
    args = make_parser().parse_args(argv)
    if args.worker is not None:
        worker(args)
        return 0
    print(f"config {args.config}, model {args.model}, {args.batch_size} images per replica, "
          f"{os.cpu_count()} CPU cores")
    print(f"{'replicas':>8} {'device':>6} {'variant':>9} {'batch':>6} {'train img/s':>12} "
          f"{'pipeline img/s':>15} {'ratio':>6} {'pipeline 1st epoch img/s':>25}")
    ok = True
    for replicas, variant in [(r, v) for r in args.replicas for v in args.variants]:
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(replicas),
               "--variant", variant,
               "--config", args.config, "--data_dir", args.data_dir, "--model", args.model,
               "--batch_size", str(args.batch_size), "--steps", str(args.steps),
               "--pipeline_images", str(args.pipeline_images)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
        if proc.returncode or not lines:
            print(f"{replicas:>8} failed:\n{proc.stderr[-2000:]}")
            ok = False
            continue
        r = json.loads(lines[-1][len("RESULT "):])
        ratio = r["pipeline"] / r["train"]
        ok &= ratio >= MIN_RATIO
        print(f"{r['replicas']:>8} {r['device']:>6} {r['variant']:>9} {r['global_batch']:>6} {r['train']:>12.0f} "
              f"{r['pipeline']:>15.0f} {ratio:>6.1f} {r['first_epoch']:>25.0f}", flush=True)
    print(f"pipeline >= {MIN_RATIO:g}x training throughput: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
