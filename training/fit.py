"""lens-fit: train a model on a built `substructure` config with the paper's schedule.

Schedule (Diaz Rivero & Dvorkin 2019): Adam at 1e-3 for `--epochs` (100) epochs, then up to
`--fine_tune_epochs` (30) more at 1e-4, stopped early when validation accuracy has not improved
for `--patience` epochs; negative log-likelihood of the softmax output, class weights
w_c = N / N_c, batch 64 per replica. The best model by validation accuracy is `OUT/model.keras`.

Devices: `tf.distribute.MirroredStrategy` over all GPUs when there are any; `--cpu_replicas N`
splits the CPU into N logical devices so the same multi-replica path runs without a GPU. One
machine only: `MultiWorkerMirroredStrategy` does not work with Keras 3 `fit` on these versions
(keras-team/keras#20585).

Run folder OUT: `run.json` (arguments and status), `metrics.csv` (one row per epoch, `epoch`
from 0), `model.keras` (best), `logs/` (TensorBoard), `backup/` (resume state). Running the same
command again after an interruption (even kill -9) resumes after the last finished epoch.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # keep C++ start-up chatter out of the log

RUN_FILE = "run.json"
METRICS_FILE = "metrics.csv"
MODEL_FILE = "model.keras"
LOG_DIR = "logs"
BACKUP_DIR = "backup"
# Arguments that define a run: a folder holding a run with other values is refused. data_dir and
# cpu_replicas may change between attempts (moved data, another machine).
RUN_KEYS = ("config", "model", "epochs", "fine_tune_epochs", "patience", "batch_size", "seed",
            "learning_rate", "fine_tune_learning_rate", "augment", "train_examples")


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


def positive_int(text: str) -> int:
    """argparse type: an integer > 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    value = int(text) if text.lstrip("-").isdigit() else None
    if value is None or value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a float > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def make_parser() -> argparse.ArgumentParser:
    """Returns the lens-fit argument parser."""
    from training.data import AUGMENTATIONS, DEFAULT_AUGMENTATION
    p = argparse.ArgumentParser(
        prog="lens-fit", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", required=True, help="dataset config, e.g. nsub_p01")
    p.add_argument("--data_dir", required=True, help="TFDS data_dir holding the built config")
    p.add_argument("--model", default="paper_cnn", help="model name in the models registry")
    p.add_argument("--out", required=True, help="run folder (created; reused to resume)")
    p.add_argument("--epochs", type=positive_int, default=100, help="epochs at --learning_rate")
    p.add_argument("--fine_tune_epochs", type=non_negative_int, default=30,
                   help="at most this many more epochs at --fine_tune_learning_rate")
    p.add_argument("--patience", type=positive_int, default=5,
                   help="fine-tuning stops after this many epochs without a better val accuracy")
    p.add_argument("--learning_rate", type=positive_float, default=1e-3)
    p.add_argument("--fine_tune_learning_rate", type=positive_float, default=1e-4)
    p.add_argument("--batch_size", type=positive_int, default=64, help="batch size per replica")
    p.add_argument("--cpu_replicas", type=positive_int, default=None,
                   help="split the CPU into N logical devices and train on N replicas")
    p.add_argument("--augment", choices=AUGMENTATIONS, default=DEFAULT_AUGMENTATION,
                   help="training augmentation: d4 (the 8 exact symmetries of the pixel grid, default), "
                        "rotate (uniform angle, interpolated), d4_rotate (reflection and uniform angle), none")
    p.add_argument("--train_examples", type=positive_int, default=None,
                   help="train on the first N examples of the training split (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seeds weights, shuffling and augmentation")
    p.add_argument("--no_cache", action="store_true",
                   help="do not keep the decoded splits in memory (about 2 GB for a full "
                        "training split); slower epochs")
    p.add_argument("--num_log_images", type=non_negative_int, default=4,
                   help="input images written to TensorBoard at the start")
    return p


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


# ----------------------------------------------------------------------------- run folder

def run_record(args: argparse.Namespace) -> dict:
    """Returns the JSON-able arguments of a run."""
    return {k: v for k, v in vars(args).items()}


def prepare_run_folder(args: argparse.Namespace) -> tuple[dict, int]:
    """Creates or checks OUT; returns (run.json contents, epoch to resume at).

    Raises UsageError if OUT holds a different run, or files of a run without run.json.
    """
    out = args.out
    run_path = os.path.join(out, RUN_FILE)
    record = run_record(args)
    if os.path.exists(run_path):
        with open(run_path) as f:
            old = json.load(f)
        diff = [k for k in RUN_KEYS if old.get("args", {}).get(k) != record[k]]
        if diff:
            shown = ", ".join(f"{k}={old['args'].get(k)!r} (now {record[k]!r})" for k in diff)
            raise UsageError(f"{out} holds a different run ({shown}); use another --out")
        state = old
    else:
        if os.path.isdir(out) and any(os.path.exists(os.path.join(out, n))
                                      for n in (BACKUP_DIR, METRICS_FILE, MODEL_FILE)):
            raise UsageError(f"{out} holds training files but no {RUN_FILE}; use another --out")
        state = {"status": "running"}
    state["args"] = record
    os.makedirs(out, exist_ok=True)
    with open(run_path, "w") as f:
        json.dump(state, f, indent=2)
    return state, backup_epoch(out)


def backup_epoch(out: str) -> int:
    """Returns the number of finished epochs in OUT's backup (0 without one)."""
    path = os.path.join(out, BACKUP_DIR, "training_metadata.json")
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        return int(json.load(f)["epoch"])


def read_metrics(path: str) -> list[dict]:
    """Returns the rows of a metrics.csv (values as float, epoch as int); [] if absent."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return [{k: (int(v) if k == "epoch" else float(v)) for k, v in row.items() if v != ""}
                for row in csv.DictReader(f)]


# ----------------------------------------------------------------------------- callbacks

def make_callbacks(args, out: str, resume_epoch: int, history: list[dict], sample_images):
    """Returns the Keras callbacks, in the order they must run.

    Epoch-end writers (metrics.csv, best model, TensorBoard) come before BackupAndRestore, so a
    kill between them makes the resumed run redo that epoch (and metrics.csv drops rows from
    `resume_epoch` on) rather than lose its row.
    """
    import keras
    import tensorflow as tf

    class PaperSchedule(keras.callbacks.Callback):
        """Learning rate by epoch: learning_rate, then fine_tune_learning_rate; logged."""

        def on_epoch_begin(self, epoch, logs=None):
            lr = args.learning_rate if epoch < args.epochs else args.fine_tune_learning_rate
            self.model.optimizer.learning_rate.assign(lr)

        def on_epoch_end(self, epoch, logs=None):
            if logs is not None:
                logs["learning_rate"] = float(keras.ops.convert_to_numpy(
                    self.model.optimizer.learning_rate))

    class EpochCSV(keras.callbacks.Callback):
        """metrics.csv with one row per epoch; rows from a redone epoch replace the old ones."""

        def __init__(self, path):
            super().__init__()
            self.path = path
            self.fields = None

        def on_train_begin(self, logs=None):
            rows = [r for r in read_metrics(self.path) if r["epoch"] < resume_epoch]
            self.fields = list(rows[0]) if rows else None
            self._write(rows, "w")

        def on_epoch_end(self, epoch, logs=None):
            row = {"epoch": epoch, **{k: float(v) for k, v in (logs or {}).items()}}
            self.fields = self.fields or ["epoch"] + sorted(k for k in row if k != "epoch")
            self._write([row], "a")

        def _write(self, rows, mode):
            with open(self.path, mode, newline="") as f:
                if self.fields is None:
                    return
                writer = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
                if mode == "w" or f.tell() == 0:
                    writer.writeheader()
                writer.writerows(rows)
                f.flush()
                os.fsync(f.fileno())

    class FineTuneEarlyStopping(keras.callbacks.Callback):
        """Stops fine-tuning after `patience` epochs without a better val_accuracy. Its state
        is the per-epoch history, so it survives a resume."""

        def __init__(self):
            super().__init__()
            self.val = {r["epoch"]: r["val_accuracy"] for r in history
                        if r["epoch"] < resume_epoch and "val_accuracy" in r}

        def on_epoch_end(self, epoch, logs=None):
            self.val[epoch] = float(logs["val_accuracy"])
            if epoch < args.epochs:
                return
            tuned = [(e, v) for e, v in sorted(self.val.items()) if e >= args.epochs]
            best_epoch = max(tuned, key=lambda ev: (ev[1], -ev[0]))[0]
            if epoch - best_epoch >= args.patience:
                print(f"\nEarly stop: val_accuracy has not improved since epoch {best_epoch}.")
                self.model.stop_training = True

    class InputImages(keras.callbacks.Callback):
        """Writes a few training (rotated) and validation input images to TensorBoard."""

        def on_train_begin(self, logs=None):
            if resume_epoch > 0 or not sample_images:
                return
            writer = tf.summary.create_file_writer(os.path.join(out, LOG_DIR, "images"))
            with writer.as_default():
                for name, images in sample_images.items():
                    x = tf.convert_to_tensor(images)
                    low = tf.reduce_min(x, axis=(1, 2, 3), keepdims=True)
                    high = tf.reduce_max(x, axis=(1, 2, 3), keepdims=True)
                    tf.summary.image(name, (x - low) / tf.maximum(high - low, 1e-12), step=0,
                                     max_outputs=len(images))
            writer.close()

    previous = [r["val_accuracy"] for r in history if r["epoch"] < resume_epoch and "val_accuracy" in r]
    return [
        PaperSchedule(),
        EpochCSV(os.path.join(out, METRICS_FILE)),
        keras.callbacks.ModelCheckpoint(
            os.path.join(out, MODEL_FILE), monitor="val_accuracy", mode="max",
            save_best_only=True, initial_value_threshold=max(previous) if previous else None),
        FineTuneEarlyStopping(),
        keras.callbacks.TensorBoard(os.path.join(out, LOG_DIR), write_graph=False),
        InputImages(),
        keras.callbacks.BackupAndRestore(os.path.join(out, BACKUP_DIR)),
    ]


# ----------------------------------------------------------------------------- training

def compile_model(name: str, learning_rate: float):
    """Returns `models.build_model(name)` compiled with Adam, NLL loss and accuracy."""
    import keras
    import models

    model = models.build_model(name)
    model.compile(optimizer=keras.optimizers.Adam(learning_rate),
                  loss=keras.losses.SparseCategoricalCrossentropy(),  # NLL of softmax output
                  metrics=["accuracy"])
    return model


def train(args: argparse.Namespace, extra_callbacks=()) -> dict:
    """Runs (or resumes) a training run; returns the final run.json contents.

    extra_callbacks run after the standard ones (tests use one to interrupt a run).
    """
    strategy = make_strategy(args.cpu_replicas)  # first: TF must not have set up devices yet
    replicas = strategy.num_replicas_in_sync
    print(f"replicas: {replicas}", flush=True)

    import keras
    import models
    from training import data

    if args.model not in models.available_models():
        raise UsageError(f"unknown model {args.model!r}; available: {', '.join(models.available_models())}")
    data.check_built(args.config, args.data_dir)
    state, resume_epoch = prepare_run_folder(args)
    if state.get("status") == "finished":
        print(f"{args.out}: this run has already finished; best model in {MODEL_FILE}")
        return state
    total_epochs = args.epochs + args.fine_tune_epochs
    history = read_metrics(os.path.join(args.out, METRICS_FILE))
    if resume_epoch:
        print(f"resuming at epoch {resume_epoch} of {total_epochs}", flush=True)

    keras.utils.set_random_seed(args.seed)
    global_batch = args.batch_size * replicas
    train_split = f"train[:{args.train_examples}]" if args.train_examples else "train"
    weights = data.class_weights(args.config, args.data_dir, train_split)
    print(f"global batch: {global_batch}; class weights: {weights}", flush=True)
    # Plain tf.data datasets: Keras distributes them itself (and maps class_weight onto them).
    cache = not args.no_cache
    train_ds = data.get_dataset(args.config, args.data_dir, train_split, global_batch, True, args.seed,
                                cache=cache, augmentation=args.augment)
    val_ds = data.get_dataset(args.config, args.data_dir, "validation", global_batch, False,
                              cache=cache)
    samples = {}
    if args.num_log_images:
        # From uncached twins of the pipelines: a partial read of a cached dataset here left the
        # validation cache holding only the images read, and every epoch was then validated on
        # those few (measured: 69 of 8,000).
        k = args.num_log_images
        pick = lambda split, training: next(iter(data.get_dataset(  # noqa: E731
            args.config, args.data_dir, split, k, training, args.seed, cache=False,
            augmentation=args.augment)))[0].numpy()
        samples = {"train_rotated": pick("train", True), "validation": pick("validation", False)}

    with strategy.scope():
        model = compile_model(args.model, args.learning_rate)
    callbacks = make_callbacks(args, args.out, resume_epoch, history, samples)
    model.fit(train_ds, validation_data=val_ds, epochs=total_epochs, class_weight=weights,
              shuffle=False,  # the dataset shuffles itself
              callbacks=callbacks + list(extra_callbacks))

    state.update(status="finished", replicas=replicas, global_batch=global_batch,
                 class_weights={str(k): v for k, v in weights.items()})
    with open(os.path.join(args.out, RUN_FILE), "w") as f:
        json.dump(state, f, indent=2)
    return state


def main(argv: list[str] | None = None) -> int:
    """Console entry point: parses argv, trains, returns 0; bad input exits 2 with one line."""
    parser = make_parser()
    args = parser.parse_args(argv)
    from training.data import DataError

    try:
        train(args)
    except (UsageError, DataError) as err:
        parser.exit(2, f"lens-fit: error: {err}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
