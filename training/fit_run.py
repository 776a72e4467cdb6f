"""One lens-fit run, whichever loop trains it: what `training.fit` (Keras `fit` on one machine)
and `training.multiworker` (the custom loop under TF_CONFIG) both take from here. Imports go one
way: fit imports multiworker (to hand it a run under TF_CONFIG), both import this, and this
imports neither.

- the run's arguments: `make_parser` (lens-fit's parser), and `RUN_KEYS`, those that define a run;
- the run folder OUT: `prepare_run_folder` (create, or check a resumed run), `backup_epoch`,
  `finish_run`, and the names of the files in it;
- what the run trains with: `compile_model`, `check_inputs`, `train_split`,
  `training_class_weights`, `training_data_version`, `sample_images` and `make_callbacks`.

Module-level imports stay light (no TensorFlow) so that `lens-fit --help` and the scripts that read
run folders start fast.
"""
from __future__ import annotations

import argparse
import json
import os

from lens_common.cli import UsageError
from training.cli import non_negative_int, positive_float, positive_int
from training.runs import MODEL_FILE, RUN_FILE

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # keep C++ start-up chatter out of the log

DESCRIPTION = "lens-fit: train a model on a built `substructure` config with the paper's schedule."
METRICS_FILE = "metrics.csv"
LOG_DIR = "logs"
BACKUP_DIR = "backup"
# Arguments that define a run: a folder holding a run with other values is refused. data_dir and
# cpu_replicas may change between attempts (moved data, another machine).
RUN_KEYS = ("config", "model", "epochs", "fine_tune_epochs", "patience", "batch_size", "seed",
            "learning_rate", "fine_tune_learning_rate", "augment", "train_examples", "stream",
            "examples_per_epoch", "min_train_m_high", "init_model", "stop_patience")


def make_parser() -> argparse.ArgumentParser:
    """Returns the lens-fit argument parser."""
    from training.data import AUGMENTATIONS, DEFAULT_AUGMENTATION
    p = argparse.ArgumentParser(
        prog="lens-fit", description=DESCRIPTION,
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
    p.add_argument("--stop_patience", type=positive_int, default=None, metavar="P",
                   help="end the --learning_rate epochs early, once P of them bring no better val "
                        "accuracy, and fine-tune from there (default: all --epochs, the paper's)")
    p.add_argument("--learning_rate", type=positive_float, default=1e-3)
    p.add_argument("--fine_tune_learning_rate", type=positive_float, default=1e-4)
    p.add_argument("--batch_size", type=positive_int, default=64, help="batch size per replica")
    p.add_argument("--cpu_replicas", type=positive_int, default=None,
                   help="split the CPU into N logical devices and train on N replicas")
    p.add_argument("--augment", choices=AUGMENTATIONS, default=DEFAULT_AUGMENTATION,
                   help="training augmentation: d4 (the 8 exact symmetries of the pixel grid, default), "
                        "rotate (uniform angle, interpolated), d4_rotate (reflection and uniform angle), none")
    p.add_argument("--train_examples", type=positive_int, default=None,
                   help="train on the first N examples of the training split (default: all), "
                        "before --min_train_m_high")
    p.add_argument("--min_train_m_high", type=positive_float, default=None, metavar="M",
                   help="leave the substructure images with m_high < M (M_sun, e.g. 1e9) out of "
                        "training, stored or --stream; class weights count what is left; "
                        "validation, test and model selection keep the config's mix "
                        "(default: %(default)s, the paper's mix)")
    p.add_argument("--init_model", default=None, metavar="MODEL",
                   help="start from the weights of this saved network (a model.keras of the same "
                        "--model, e.g. the previous stage of a curriculum) instead of fresh ones; "
                        "the optimizer starts afresh")
    p.add_argument("--stream", action="store_true",
                   help="train on examples simulated on the fly (seeds disjoint from the stored "
                        "splits; training.stream), validating on the stored validation split")
    p.add_argument("--examples_per_epoch", type=positive_int, default=80_000,
                   help="with --stream: examples an epoch (a multiple of the global batch)")
    p.add_argument("--stream_workers", type=positive_int, default=None,
                   help="with --stream: simulating processes (default: one per spare core)")
    p.add_argument("--xla", action="store_true",
                   help="compile the training step with XLA, which Keras leaves off on CPU "
                        "(faster on small CPUs: docs/BENCHMARKS.md); not under TF_CONFIG")
    p.add_argument("--seed", type=int, default=0, help="seeds weights, shuffling and augmentation")
    p.add_argument("--no_cache", action="store_true",
                   help="do not keep the decoded splits in memory (about 2 GB for a full "
                        "training split); slower epochs")
    p.add_argument("--num_log_images", type=non_negative_int, default=4,
                   help="input images written to TensorBoard at the start")
    return p


# ----------------------------------------------------------------------------- run folder

def run_record(args: argparse.Namespace) -> dict:
    """Returns the JSON-able arguments of a run."""
    return {k: v for k, v in vars(args).items()}


def prepare_run_folder(args: argparse.Namespace, loop: str = "fit",
                       data_version: str | None = None) -> tuple[dict, int]:
    """Creates or checks OUT for a run trained by `loop` ("fit" or "multiworker", whose resume
    states differ) on data of builder version `data_version` (recorded when given); returns
    (run.json contents, epoch to resume at: Keras fit's backup epoch, 0 for "multiworker", which
    reads its own checkpoint).

    Raises UsageError if OUT holds a different run (other arguments, or data of another builder
    version), files of a run without run.json, or a backup of the other loop.
    """
    out = args.out
    run_path = os.path.join(out, RUN_FILE)
    record = run_record(args)
    if os.path.exists(run_path):
        with open(run_path) as f:
            old = json.load(f)
        # A key that an older version did not record had its option's default then.
        parser = make_parser()
        stored = {k: old.get("args", {}).get(k, parser.get_default(k)) for k in RUN_KEYS}
        diff = [k for k in RUN_KEYS if stored[k] != record[k]]
        if diff:
            shown = ", ".join(f"{k}={stored[k]!r} (now {record[k]!r})" for k in diff)
            raise UsageError(f"{out} holds a different run ({shown}); use another --out")
        if data_version and old.get("data_version") != data_version:
            # A run that records none predates the recording, so its data too (before 3.0.0).
            was = f"builder {old['data_version']}" if old.get("data_version") else "unrecorded builder"
            raise UsageError(f"{out} holds a run trained on {was} data, and the data is now "
                             f"{data_version}; use another --out")
        started = old.get("loop", "fit")
        if started != loop and os.path.isdir(os.path.join(out, BACKUP_DIR)):
            how = "without TF_CONFIG" if started == "fit" else "with TF_CONFIG"
            raise UsageError(f"{out} was started by the {started} loop; resume it {how}")
        state = old
    else:
        if os.path.isdir(out) and any(os.path.exists(os.path.join(out, n))
                                      for n in (BACKUP_DIR, METRICS_FILE, MODEL_FILE)):
            raise UsageError(f"{out} holds training files but no {RUN_FILE}; use another --out")
        state = {"status": "running"}
    state["args"] = record
    state["loop"] = loop
    if data_version:
        state["data_version"] = data_version
    os.makedirs(out, exist_ok=True)
    with open(run_path, "w") as f:
        json.dump(state, f, indent=2)
    return state, backup_epoch(out) if loop == "fit" else 0


def backup_epoch(out: str) -> int:
    """Returns the number of finished epochs in OUT's backup (0 without one)."""
    path = os.path.join(out, BACKUP_DIR, "training_metadata.json")
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        return int(json.load(f)["epoch"])


# ----------------------------------------------------------------------------- callbacks

def make_callbacks(args, out: str, resume_epoch: int, history: list[dict], sample_images,
                   chief: bool = True) -> list:
    """Returns the run's Keras callbacks, in the order they must run, without the backup.

    The writers (metrics.csv, best model, TensorBoard, input images) are the chief's only; every
    worker keeps the schedule and the fine-tuning stop, so all stop together. The backup must
    come after these, so that a kill between them redoes the epoch (and metrics.csv drops rows
    from `resume_epoch` on) rather than lose its row.
    """
    import keras
    from training import callbacks as cb

    previous = [r["val_accuracy"] for r in history if r["epoch"] < resume_epoch and "val_accuracy" in r]
    before = [r for r in history if r["epoch"] < resume_epoch]
    schedule = cb.PaperSchedule(args.epochs, args.learning_rate, args.fine_tune_learning_rate,
                                args.stop_patience, before)
    stopping = cb.FineTuneEarlyStopping(args.epochs, args.patience, before, args.stop_patience,
                                        args.fine_tune_epochs)
    if not chief:
        return [schedule, stopping]
    return [
        schedule,
        cb.EpochCSV(os.path.join(out, METRICS_FILE), resume_epoch),
        keras.callbacks.ModelCheckpoint(
            os.path.join(out, MODEL_FILE), monitor="val_accuracy", mode="max",
            save_best_only=True, initial_value_threshold=max(previous) if previous else None),
        stopping,
        keras.callbacks.TensorBoard(os.path.join(out, LOG_DIR), write_graph=False),
        cb.InputImages(os.path.join(out, LOG_DIR, "images"), {} if resume_epoch else sample_images),
    ]


# ----------------------------------------------------------------------------- training

def compile_model(name: str, learning_rate: float, jit_compile="auto", init_model: str | None = None):
    """Returns `models.build_model(name)` compiled with Adam, NLL loss and accuracy; with
    `init_model`, holding that saved network's weights (UsageError if its layers differ)."""
    import keras
    import models

    model = models.build_model(name)
    if init_model:
        model.set_weights(saved_weights(init_model, model))
    model.compile(optimizer=keras.optimizers.Adam(learning_rate),
                  loss=keras.losses.SparseCategoricalCrossentropy(),  # NLL of softmax output
                  metrics=["accuracy"], jit_compile=jit_compile)
    return model


def saved_weights(path: str, model) -> list:
    """Returns the weights of the network saved at `path` (a .keras file), for `model`; raises
    UsageError if there is no such file or its weights do not fit `model`'s."""
    import keras
    import models  # noqa: F401  (registers the custom layers)

    if not os.path.isfile(path):
        raise UsageError(f"--init_model {path}: no such file")
    saved = keras.models.load_model(path, compile=False)
    if [tuple(w.shape) for w in saved.weights] != [tuple(w.shape) for w in model.weights]:
        raise UsageError(f"--init_model {path} is a {saved.name} network whose weights do not fit "
                         f"--model {model.name}")
    return saved.get_weights()


def check_inputs(args: argparse.Namespace) -> None:
    """Raises UsageError for an unknown model or an --init_model that does not fit it, and
    DataError for a config not built."""
    import models
    from training import data

    if args.model not in models.available_models():
        raise UsageError(f"unknown model {args.model!r}; available: {', '.join(models.available_models())}")
    if args.init_model:
        saved_weights(args.init_model, models.build_model(args.model))
    data.check_built(args.config, args.data_dir)


def train_split(args: argparse.Namespace) -> str:
    """Returns the TFDS split that trains the run: "train", or its first --train_examples (the
    cut --min_train_m_high then applies to it)."""
    return f"train[:{args.train_examples}]" if args.train_examples else "train"


def training_class_weights(args: argparse.Namespace) -> dict[int, float]:
    """Returns the class weights w_c = N / N_c of what the run trains on: the stream's, or the
    counts of the training split kept by --min_train_m_high. Raises DataError if a class has none."""
    from training import data, stream

    if args.stream:
        return stream.stream_class_weights()
    return data.class_weights(args.config, args.data_dir, train_split(args), args.min_train_m_high)


def training_data_version(args: argparse.Namespace) -> str:
    """Returns the builder version of the training data, e.g. "2.0.0": the simulator's with
    --stream, else the stored config's in --data_dir."""
    from training import data, stream

    return stream.stream_data_version() if args.stream else data.data_version(args.config, args.data_dir)


def sample_images(args: argparse.Namespace) -> dict:
    """Returns {"train_rotated", "validation"}: --num_log_images input images of each, as the
    network sees them; {} when none are asked for."""
    from training import data

    if not args.num_log_images:
        return {}
    # From uncached twins of the pipelines: a partial read of a cached dataset here left the
    # validation cache holding only the images read (docs/experiments/superseded_builders.md, builder 1.2.0).
    k = args.num_log_images
    pick = lambda split, training: next(iter(data.get_dataset(  # noqa: E731
        args.config, args.data_dir, split, k, training, args.seed, cache=False,
        augmentation=args.augment, min_m_high=args.min_train_m_high if training else None)))[0].numpy()
    return {"train_rotated": pick(train_split(args), True), "validation": pick("validation", False)}


def finish_run(args: argparse.Namespace, state: dict, **facts) -> dict:
    """Marks the run finished in OUT/run.json, with `facts` (replicas, batch, weights); returns it."""
    state.update(status="finished", **facts)
    with open(os.path.join(args.out, RUN_FILE), "w") as f:
        json.dump(state, f, indent=2)
    return state
