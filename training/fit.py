"""lens-fit: train a model on a built `substructure` config with the paper's schedule.

Schedule (Diaz Rivero & Dvorkin 2019): Adam at 1e-3 for `--epochs` (100) epochs, then up to
`--fine_tune_epochs` (30) more at 1e-4, stopped early when validation accuracy has not improved
for `--patience` epochs; negative log-likelihood of the softmax output, class weights
w_c = N / N_c, batch 64 per replica. The best model by validation accuracy is `OUT/model.keras`.
`--min_train_m_high M` leaves the substructure images with m_high < M out of the training data
only (stored or streamed); the class weights count what is left, and validation (so the best
epoch and the fine-tuning stop) keeps the config's mix.

Devices: `tf.distribute.MirroredStrategy` over all GPUs when there are any; `--cpu_replicas N`
splits the CPU into N logical devices so the same multi-replica path runs without a GPU. With
TF_CONFIG set, this process is one worker of a cluster, trained by the custom loop of
`training.multiworker` (Keras 3 `fit` does not run under `MultiWorkerMirroredStrategy`,
keras-team/keras#20585).

Run folder OUT: `run.json` (arguments, status, and `data_version`: the builder version of the
training data, the stored split's or, with --stream, the simulator's), `metrics.csv` (one row per epoch, `epoch`
from 0), `model.keras` (best), `logs/` (TensorBoard), `backup/` (resume state). Running the same
command again after an interruption (even kill -9) resumes after the last finished epoch.
"""
from __future__ import annotations

import argparse
import os
import sys

from lens_common.cli import UsageError, fail
from training.fit_run import (BACKUP_DIR, METRICS_FILE, MODEL_FILE, check_inputs, compile_model,
                              finish_run, make_callbacks, make_parser, prepare_run_folder,
                              sample_images, train_split, training_class_weights,
                              training_data_version)
# Read from here as before (scripts/reproduce.py, tests): run folder helpers of training.fit_run.
from training.fit_run import backup_epoch as backup_epoch, run_record as run_record


# ----------------------------------------------------------------------------- devices

def make_strategy(cpu_replicas: int | None):
    """Returns the tf.distribute strategy: MirroredStrategy over N logical CPUs if cpu_replicas
    > 1, else over all GPUs if any, else the default (one-device) strategy. Must run before
    TensorFlow initialises its devices."""
    import tensorflow as tf

    if cpu_replicas and cpu_replicas > 1:
        cpu = tf.config.list_physical_devices("CPU")[0]
        try:
            tf.config.set_logical_device_configuration(
                cpu, [tf.config.LogicalDeviceConfiguration() for _ in range(cpu_replicas)])
        except RuntimeError:
            raise UsageError("--cpu_replicas needs a fresh process: TensorFlow has already "
                             "initialised its devices") from None
        devices = [d.name for d in tf.config.list_logical_devices("CPU")]
        # No NCCL between CPU devices: reduce gradients on one device.
        return tf.distribute.MirroredStrategy(
            devices=devices, cross_device_ops=tf.distribute.ReductionToOneDevice())
    if cpu_replicas is None and tf.config.list_physical_devices("GPU"):
        return tf.distribute.MirroredStrategy()
    return tf.distribute.get_strategy()


def check_stream_args(args: argparse.Namespace, replicas: int) -> None:
    """Raises UsageError for --stream with --train_examples, or an epoch that is not whole batches,
    and DataError for a --min_train_m_high that no streamed example passes."""
    if not args.stream:
        return
    import models
    from training import stream

    stream.check_min_m_high(args.config, args.min_train_m_high)

    if models.target(args.model) != "label":
        raise UsageError(f"--model {args.model} learns from stored subhalo positions; it does not take --stream")
    if args.train_examples:
        raise UsageError("--stream trains on simulated examples; it does not take --train_examples")
    if args.examples_per_epoch % (args.batch_size * replicas):
        raise UsageError(f"--examples_per_epoch {args.examples_per_epoch} must be a multiple of the "
                         f"global batch {args.batch_size * replicas}")


def train(args: argparse.Namespace, extra_callbacks=()) -> dict:
    """Runs (or resumes) a training run; returns the final run.json contents.

    With TF_CONFIG in the environment the run is one worker of a multi-worker cluster
    (`training.multiworker`); without it, Keras `fit` on this machine. extra_callbacks run after
    the standard ones (tests use one to interrupt a run).
    """
    from training import multiworker

    cluster = multiworker.cluster_from_env()
    if cluster is not None:
        if args.cpu_replicas:
            raise UsageError("--cpu_replicas does not combine with TF_CONFIG: a multi-worker run "
                             "has one CPU replica per worker")
        return multiworker.train(args, cluster, extra_callbacks)

    strategy = make_strategy(args.cpu_replicas)  # first: TF must not have set up devices yet
    replicas = strategy.num_replicas_in_sync
    print(f"workers: 1, replicas: {replicas}", flush=True)

    import keras

    import models
    from training import data
    from training.callbacks import read_metrics

    check_inputs(args)
    check_stream_args(args, replicas)
    weights = training_class_weights(args)  # before the run folder: a cut that empties a class stops here
    state, resume_epoch = prepare_run_folder(args, "fit", training_data_version(args))
    if state.get("status") == "finished":
        print(f"{args.out}: this run has already finished; best model in {MODEL_FILE}")
        return state
    total_epochs = args.epochs + args.fine_tune_epochs
    history = read_metrics(os.path.join(args.out, METRICS_FILE))
    if resume_epoch:
        print(f"resuming at epoch {resume_epoch} of {total_epochs}", flush=True)

    keras.utils.set_random_seed(args.seed)
    global_batch = args.batch_size * replicas
    cache = not args.no_cache
    steps = None
    # Plain tf.data datasets: Keras distributes them itself (and maps class_weight onto them).
    if args.stream:
        from training import stream

        # Keras keeps one iterator across epochs when steps_per_epoch is set: epoch e trains on
        # exactly stream.epoch_seeds(e, N, cut), also after a resume at epoch e.
        steps = args.examples_per_epoch // global_batch
        train_ds = stream.stream_dataset(args.config, resume_epoch, args.examples_per_epoch,
                                         global_batch, args.stream_workers, args.seed, args.augment,
                                         args.min_train_m_high)
        state["stream"] = {"first_seed": stream.stream_seeds(0, args.examples_per_epoch)[0],
                           "examples_per_epoch": args.examples_per_epoch}
        first = next(stream.stream_order(args.config, resume_epoch * args.examples_per_epoch,
                                         args.min_train_m_high))
        cut = (f"; substructure seeds with m_high < {args.min_train_m_high:g} M_sun skipped"
               if args.min_train_m_high is not None else "")
        print(f"streaming {args.examples_per_epoch} simulated examples an epoch from seed {first}{cut}",
              flush=True)
    else:
        train_ds = data.get_dataset(args.config, args.data_dir, train_split(args), global_batch,
                                    True, args.seed, cache=cache, augmentation=args.augment,
                                    target=models.target(args.model), min_m_high=args.min_train_m_high)
    print(f"global batch: {global_batch}; class weights: {weights}", flush=True)
    val_ds = data.get_dataset(args.config, args.data_dir, "validation", global_batch, False,
                              cache=cache)
    samples = sample_images(args)

    with strategy.scope():
        model = compile_model(args.model, args.learning_rate, jit_compile=True if args.xla else "auto",
                              init_model=args.init_model)
    print(f"XLA: {'on' if model.jit_compile else 'off'}", flush=True)
    callbacks = make_callbacks(args, args.out, resume_epoch, history, samples)
    callbacks.append(keras.callbacks.BackupAndRestore(os.path.join(args.out, BACKUP_DIR)))
    if models.target(args.model) == "cell":  # the same weights, keyed by the cell labels
        from models import where_cnn
        weights = where_cnn.cell_class_weights(weights)
    model.fit(train_ds, validation_data=val_ds, epochs=total_epochs, class_weight=weights,
              steps_per_epoch=steps, shuffle=False,  # the dataset shuffles itself
              callbacks=callbacks + list(extra_callbacks))
    return finish_run(args, state, workers=1, replicas=replicas, global_batch=global_batch,
                      class_weights={str(k): v for k, v in weights.items()})


def main(argv: list[str] | None = None) -> int:
    """Console entry point: parses argv, trains, returns 0; bad input exits 2 with one line."""
    args = make_parser().parse_args(argv)
    from training.data import DataError

    try:
        train(args)
    except (UsageError, DataError) as err:
        raise SystemExit(fail("lens-fit", err)) from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
