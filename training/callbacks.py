"""The Keras callbacks of a lens-fit run: schedule, metrics.csv, fine-tuning stop, input images.

Both training paths use them: Keras `fit` on one machine, and the custom loop of
`training.multiworker` (through `keras.callbacks.CallbackList`). Their state comes from the run
folder's metrics.csv, so it survives a resume.
"""
from __future__ import annotations

import csv
import os

import keras


def read_metrics(path: str) -> list[dict]:
    """Returns the rows of a metrics.csv (values as float, epoch as int); [] if absent."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return [{k: (int(v) if k == "epoch" else float(v)) for k, v in row.items() if v != ""}
                for row in csv.DictReader(f)]


def fine_tune_start(val: dict[int, float], epochs: int, stop_patience: int | None) -> int:
    """The first fine-tuning epoch: `epochs`, or, with `stop_patience` P, one past the first epoch
    before it that ends P epochs without a better val accuracy (in `val`: {epoch: val_accuracy}
    of the epochs seen so far) than the best before them."""
    if stop_patience is None:
        return epochs
    best, best_at = float("-inf"), -1
    for epoch in range(epochs):
        if epoch not in val:
            break
        if val[epoch] > best:
            best, best_at = val[epoch], epoch
        elif epoch - best_at >= stop_patience:
            return epoch + 1
    return epochs


def _val_history(history) -> dict[int, float]:
    return {r["epoch"]: r["val_accuracy"] for r in history if "val_accuracy" in r}


class PaperSchedule(keras.callbacks.Callback):
    """Learning rate by epoch: `learning_rate` until `fine_tune_start` (the first `epochs` epochs,
    fewer with `stop_patience`), then `fine_tune_learning_rate`; the rate used is added to the
    epoch's logs. `history` (metrics.csv rows before the resume epoch) restores its state."""

    def __init__(self, epochs: int, learning_rate: float, fine_tune_learning_rate: float,
                 stop_patience: int | None = None, history: list[dict] = ()):
        super().__init__()
        self.epochs = epochs
        self.rates = (learning_rate, fine_tune_learning_rate)
        self.stop_patience = stop_patience
        self.val = _val_history(history)

    def rate(self, epoch: int) -> float:
        """Returns the learning rate of `epoch` (from 0)."""
        return self.rates[0] if epoch < fine_tune_start(self.val, self.epochs, self.stop_patience) else self.rates[1]

    def on_epoch_begin(self, epoch, logs=None):
        self.model.optimizer.learning_rate.assign(self.rate(epoch))

    def on_epoch_end(self, epoch, logs=None):
        if logs is not None:
            if "val_accuracy" in logs:
                self.val[epoch] = float(logs["val_accuracy"])
            logs["learning_rate"] = float(keras.ops.convert_to_numpy(
                self.model.optimizer.learning_rate))


class EpochCSV(keras.callbacks.Callback):
    """metrics.csv with one row per epoch, written (and fsynced) at each epoch's end. Rows from
    `resume_epoch` on are dropped at the start, so a redone epoch replaces its old row."""

    def __init__(self, path: str, resume_epoch: int = 0):
        super().__init__()
        self.path = path
        self.resume_epoch = resume_epoch
        self.fields = None

    def on_train_begin(self, logs=None):
        rows = [r for r in read_metrics(self.path) if r["epoch"] < self.resume_epoch]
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
    """Sets `model.stop_training` once the fine-tuning epochs (from `fine_tune_start` on) have
    gone `patience` epochs without a better val_accuracy, or, when the first phase ended early
    (`stop_patience`), after `fine_tune_epochs` of them. `history` (metrics.csv rows before the
    resume epoch) restores its state after a resume."""

    def __init__(self, epochs: int, patience: int, history: list[dict] = (), stop_patience: int | None = None,
                 fine_tune_epochs: int | None = None):
        super().__init__()
        self.epochs = epochs
        self.patience = patience
        self.stop_patience = stop_patience
        self.fine_tune_epochs = fine_tune_epochs
        self.val = _val_history(history)

    def on_epoch_end(self, epoch, logs=None):
        self.val[epoch] = float(logs["val_accuracy"])
        start = fine_tune_start(self.val, self.epochs, self.stop_patience)
        if epoch < start:
            if epoch + 1 == start < self.epochs:
                print(f"\nFirst phase stopped: val_accuracy has not improved for {self.stop_patience} epochs; "
                      f"fine-tuning from epoch {start}.")
            if epoch + 1 == start and self.fine_tune_epochs == 0:
                self.model.stop_training = True
            return
        tuned = [(e, v) for e, v in sorted(self.val.items()) if e >= start]
        best_epoch = max(tuned, key=lambda ev: (ev[1], -ev[0]))[0]
        if epoch - best_epoch >= self.patience:
            print(f"\nEarly stop: val_accuracy has not improved since epoch {best_epoch}.")
            self.model.stop_training = True
        elif self.fine_tune_epochs is not None and epoch + 1 >= start + self.fine_tune_epochs:
            self.model.stop_training = True  # the fine-tuning epochs are spent (early when start < epochs)


class InputImages(keras.callbacks.Callback):
    """Writes `images` ({name: batch (B, H, W, 1)}), each scaled to [0, 1] per image, to
    TensorBoard under `log_dir` at the start of training."""

    def __init__(self, log_dir: str, images: dict):
        super().__init__()
        self.log_dir = log_dir
        self.images = images

    def on_train_begin(self, logs=None):
        import tensorflow as tf

        if not self.images:
            return
        writer = tf.summary.create_file_writer(self.log_dir)
        with writer.as_default():
            for name, images in self.images.items():
                x = tf.convert_to_tensor(images)
                low = tf.reduce_min(x, axis=(1, 2, 3), keepdims=True)
                high = tf.reduce_max(x, axis=(1, 2, 3), keepdims=True)
                tf.summary.image(name, (x - low) / tf.maximum(high - low, 1e-12), step=0,
                                 max_outputs=len(images))
        writer.close()
