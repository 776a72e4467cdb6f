"""training/callbacks.py, each callback on its own with a tiny compiled model."""
import os

import keras
import numpy as np
import pytest
import tensorflow as tf

from training import callbacks as cb


@pytest.fixture
def model():
    m = keras.Sequential([keras.Input((2,)), keras.layers.Dense(2, activation="softmax")])
    m.compile(optimizer=keras.optimizers.Adam(0.5), loss="sparse_categorical_crossentropy")
    return m


def attach(callback, model):
    callback.set_model(model)
    return callback


def test_paper_schedule_sets_and_logs_the_rate_of_each_epoch(model):
    schedule = attach(cb.PaperSchedule(epochs=3, learning_rate=1e-3, fine_tune_learning_rate=1e-4), model)
    rates = []
    for epoch in range(5):
        schedule.on_epoch_begin(epoch)
        logs = {}
        schedule.on_epoch_end(epoch, logs)
        rates.append(logs["learning_rate"])
    np.testing.assert_allclose(rates, [1e-3, 1e-3, 1e-3, 1e-4, 1e-4], rtol=1e-6)


def test_epoch_csv_writes_one_row_an_epoch_and_drops_redone_epochs(tmp_path, model):
    path = str(tmp_path / "metrics.csv")
    first = attach(cb.EpochCSV(path), model)
    first.on_train_begin()
    for epoch in range(3):
        first.on_epoch_end(epoch, {"loss": 1.0 - epoch / 10, "val_accuracy": 0.5 + epoch / 10})
    rows = cb.read_metrics(path)
    assert [r["epoch"] for r in rows] == [0, 1, 2]
    assert rows[2] == {"epoch": 2, "loss": pytest.approx(0.8), "val_accuracy": pytest.approx(0.7)}

    resumed = attach(cb.EpochCSV(path, resume_epoch=2), model)  # epoch 2 is redone
    resumed.on_train_begin()
    assert [r["epoch"] for r in cb.read_metrics(path)] == [0, 1]
    resumed.on_epoch_end(2, {"loss": 0.25, "val_accuracy": 0.75})
    rows = cb.read_metrics(path)
    assert [r["epoch"] for r in rows] == [0, 1, 2] and rows[2]["loss"] == 0.25
    assert cb.read_metrics(str(tmp_path / "absent.csv")) == []


def test_fine_tune_stopping_waits_for_patience_after_the_main_epochs(model, capsys):
    stop = attach(cb.FineTuneEarlyStopping(epochs=2, patience=2), model)
    model.stop_training = False
    # Epochs 0-1 are not fine-tuning: their bad values never stop training.
    for epoch, val in enumerate([0.9, 0.1, 0.6, 0.7, 0.65]):
        stop.on_epoch_end(epoch, {"val_accuracy": val})
        assert not model.stop_training, epoch
    stop.on_epoch_end(5, {"val_accuracy": 0.69})  # two epochs since the best (epoch 3)
    assert model.stop_training
    assert "not improved since epoch 3" in capsys.readouterr().out


def test_fine_tune_stopping_resumes_from_history(model):
    history = [{"epoch": e, "val_accuracy": v} for e, v in enumerate([0.5, 0.8, 0.7])]
    stop = attach(cb.FineTuneEarlyStopping(epochs=1, patience=2, history=history), model)
    model.stop_training = False
    stop.on_epoch_end(3, {"val_accuracy": 0.75})  # best fine-tuned epoch is 1: 2 epochs ago
    assert model.stop_training


def test_fine_tune_start_is_one_past_the_first_epoch_ending_the_patience():
    val = dict(enumerate([0.50, 0.55, 0.54, 0.54, 0.56, 0.55, 0.55, 0.55, 0.60]))
    assert cb.fine_tune_start(val, 9, None) == 9
    assert cb.fine_tune_start(val, 9, 2) == 4  # best at 1; epochs 2 and 3 no better
    assert cb.fine_tune_start(val, 9, 3) == 8  # best at 4; epochs 5, 6, 7 no better
    assert cb.fine_tune_start(val, 9, 4) == 9
    assert cb.fine_tune_start({0: 0.5, 1: 0.4}, 9, 2) == 9  # not decided yet: the full phase


def test_a_stopped_first_phase_fine_tunes_for_its_epochs_then_stops(model, capsys):
    """epochs 10, stop_patience 2, fine_tune_epochs 3: the first phase stops after epoch 3, the rate
    falls from epoch 4, and the fit stops after epoch 6 (3 fine-tuning epochs) however val moves."""
    schedule = attach(cb.PaperSchedule(10, 1e-3, 1e-4, stop_patience=2), model)
    stop = attach(cb.FineTuneEarlyStopping(10, patience=5, stop_patience=2, fine_tune_epochs=3), model)
    model.stop_training = False
    rates, vals = [], [0.5, 0.6, 0.55, 0.58, 0.61, 0.62, 0.63, 0.64]
    for epoch, val in enumerate(vals):
        schedule.on_epoch_begin(epoch)
        logs = {"val_accuracy": val}
        schedule.on_epoch_end(epoch, logs)
        stop.on_epoch_end(epoch, logs)
        rates.append(logs["learning_rate"])
        if model.stop_training:
            break
    assert epoch == 6
    np.testing.assert_allclose(rates, [1e-3] * 4 + [1e-4] * 3, rtol=1e-6)
    assert "fine-tuning from epoch 4" in capsys.readouterr().out
    # a resume at epoch 5 knows from the history that fine-tuning began at 4
    history = [{"epoch": e, "val_accuracy": v} for e, v in enumerate(vals[:5])]
    resumed = attach(cb.PaperSchedule(10, 1e-3, 1e-4, stop_patience=2, history=history), model)
    assert resumed.rate(5) == 1e-4 and resumed.rate(3) == 1e-3


def test_input_images_are_written_to_tensorboard_scaled_to_unit_range(tmp_path, model):
    images = np.random.default_rng(0).normal(5.0, 2.0, size=(3, 8, 8, 1)).astype("float32")
    attach(cb.InputImages(str(tmp_path / "images"), {"train": images}), model).on_train_begin()
    [event_file] = os.listdir(tmp_path / "images")
    summaries = [v for e in tf.compat.v1.train.summary_iterator(str(tmp_path / "images" / event_file))
                 for v in e.summary.value]
    assert [v.tag for v in summaries] == ["train"]
    decoded = tf.io.decode_png(summaries[0].tensor.string_val[2]).numpy()  # [width, height, png...]
    assert decoded.shape == (8, 8, 1) and decoded.min() == 0 and decoded.max() == 255
    attach(cb.InputImages(str(tmp_path / "none"), {}), model).on_train_begin()
    assert not (tmp_path / "none").exists()  # nothing asked, nothing written
