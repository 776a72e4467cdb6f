"""training/: the tf.data pipeline, class weights, lens-fit on 2 CPU replicas, resume, bad input."""
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time

import keras
import numpy as np
import pytest
import tensorflow as tf
import tensorflow_datasets as tfds

from training import data, fit

CONFIG = "single_p01"
N_EXAMPLES = 16  # per split


@pytest.fixture
def data_dir(tiny_data_dir):
    """A tiny built `substructure/single_p01`: 16 examples in each split (tests/conftest.py)."""
    return tiny_data_dir


def raw_split(data_dir, split):
    """(images, labels) of a split straight from tfds, in file order."""
    ds = tfds.load(f"substructure/{CONFIG}", data_dir=data_dir, split=split, as_supervised=True)
    pairs = list(tfds.as_numpy(ds))
    return np.stack([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def radial_profile(image, width=3, r_max=36):
    """Mean pixel value in rings of `width` pixels about the centre pixel."""
    r = np.hypot(*np.meshgrid(np.arange(79) - 39, np.arange(79) - 39))
    return np.array([image[..., 0][(r >= a) & (r < a + width)].mean() for a in range(0, r_max, width)])


# ------------------------------------------------------------------ rotation

def test_quarter_turn_is_rot90_and_zero_turn_is_identity():
    images = np.random.default_rng(0).normal(size=(3, 79, 79, 1)).astype("float32")
    quarter = data.rotate(images, np.full(3, math.pi / 2, np.float32)).numpy()
    np.testing.assert_array_equal(quarter, np.rot90(images, 1, axes=(1, 2)))
    np.testing.assert_array_equal(data.rotate(images, np.zeros(3)).numpy(), images)


def _turns(angles, centre=39.0):
    """TensorFlow's and Pillow's affine coefficients for rotations about the centre pixel."""
    cos, sin, c = np.cos(angles), np.sin(angles), centre
    return cos, sin, c - c * cos + c * sin, c - c * sin - c * cos


@pytest.mark.parametrize("interpolation", ["NEAREST", "BILINEAR"])
def test_rotation_matches_tensorflows_reflect_transform(interpolation):
    rng = np.random.default_rng(2)
    images = rng.normal(size=(16, 79, 79, 1)).astype("float32")
    angles = rng.uniform(0, 2 * math.pi, 16).astype("float32")
    cos, sin, x0, y0 = _turns(angles)
    transforms = np.stack([cos, -sin, x0, sin, cos, y0, 0 * cos, 0 * cos], axis=1)
    reference = tf.raw_ops.ImageProjectiveTransformV3(
        images=images, transforms=transforms, output_shape=[79, 79], fill_value=0.0,
        interpolation=interpolation, fill_mode="REFLECT").numpy()
    ours = data.rotate(images, angles, interpolation.lower()).numpy()
    if interpolation == "NEAREST":  # equal but for rounding at exact half-pixel ties
        assert np.mean(ours != reference) < 1e-4
    else:
        np.testing.assert_allclose(ours, reference, atol=2e-4)


def test_bicubic_rotation_matches_pillow_and_keys_kernel_keeps_quadratics():
    from PIL import Image

    rng = np.random.default_rng(3)
    image = rng.normal(size=(79, 79)).astype("float32")
    angle = 0.7
    # Pillow's affine transforms use the cubic kernel with a = -1 and pixel centres at +0.5.
    cos, sin, x0, y0 = _turns(angle)
    coeffs = (cos, -sin, x0 + 0.5 - 0.5 * (cos - sin), sin, cos, y0 + 0.5 - 0.5 * (sin + cos))
    pillow = np.asarray(Image.fromarray(image, mode="F").transform(
        (79, 79), Image.AFFINE, coeffs, resample=Image.BICUBIC))
    ours = data._make_transform("bicubic", cubic_a=-1.0)(
        tf.constant(image[None, ..., None]), tf.constant([angle], tf.float32), tf.constant([False]))
    inner = (slice(20, 59),) * 2  # Pillow fills outside the square differently
    np.testing.assert_allclose(ours.numpy()[0, ..., 0][inner], pillow[inner], atol=2e-5)
    # With a = -0.5 (the one rotate uses) a quadratic surface comes back exactly.
    r, c = np.meshgrid(np.arange(79) - 39.0, np.arange(79) - 39.0, indexing="ij")
    quad = (0.3 * r ** 2 - 0.2 * r * c + 0.1 * c ** 2 + r).astype("float32")
    turned = data.rotate(quad[None, ..., None], [angle], "bicubic").numpy()[0, ..., 0]
    rs, cs = math.sin(angle) * c + math.cos(angle) * r, math.cos(angle) * c - math.sin(angle) * r
    expected = 0.3 * rs ** 2 - 0.2 * rs * cs + 0.1 * cs ** 2 + rs
    np.testing.assert_allclose(turned[inner], expected[inner], rtol=1e-4, atol=2e-3)


def test_d4_gives_the_eight_exact_symmetries_with_equal_frequency():
    image = np.random.default_rng(4).normal(size=(79, 79)).astype("float32")
    symmetries = [np.rot90(m, k) for m in (image, image[:, ::-1]) for k in range(4)]
    batch = np.repeat(image[None, ..., None], 800, axis=0)
    out = data.augment(tf.constant(batch), tf.constant([7, 8], tf.int64), "d4").numpy()[..., 0]
    which = [next(i for i, s in enumerate(symmetries) if np.array_equal(o, s)) for o in out]
    counts = np.bincount(which, minlength=8)
    assert counts.min() > 60, counts  # each of the 8 about 100 times
    np.testing.assert_array_equal(data.augment(tf.constant(batch), tf.constant([7, 8], tf.int64), "none"), batch)


def test_unknown_augmentation_and_interpolation_are_refused(data_dir):
    with pytest.raises(data.DataError, match="augmentation 'spin'"):
        data.get_dataset(CONFIG, data_dir, "train", 8, True, augmentation="spin")
    with pytest.raises(ValueError, match="interpolation 'cubic'"):
        data.rotate(np.zeros((1, 79, 79, 1), np.float32), [0.1], "cubic")


def test_rotation_keeps_pixel_values_and_fills_corners_by_reflection():
    images = np.random.default_rng(1).normal(5.0, 1.0, size=(1, 79, 79, 1)).astype("float32")
    turned = data.rotate(images, np.array([math.pi / 4], np.float32)).numpy()
    # Nearest-neighbour: every output pixel is an input pixel, so noise keeps its distribution.
    assert np.isin(turned, images).all()
    # Reflect fill: the corners hold image values (mean ~5), not a constant such as 0.
    corner = turned[0, :10, :10, 0]
    assert np.all(corner > 0) and np.std(corner) > 0.5
    assert turned[0, 39, 39, 0] == images[0, 39, 39, 0]  # rotation is about the centre pixel


# ------------------------------------------------------------------ pipeline

def test_validation_pipeline_is_raw_and_deterministic(data_dir):
    images, labels = raw_split(data_dir, "validation")
    ds = data.get_dataset(CONFIG, data_dir, "validation", batch_size=5, training=False)
    for _ in range(2):  # same order and values on every pass
        batches = list(ds.as_numpy_iterator())
        assert [len(b[1]) for b in batches] == [5, 5, 5, 1]
        np.testing.assert_array_equal(np.concatenate([b[0] for b in batches]), images)
        np.testing.assert_array_equal(np.concatenate([b[1] for b in batches]), labels)


@pytest.mark.parametrize("augmentation", ["d4", "rotate"])
def test_training_pipeline_transforms_every_image_every_epoch(data_dir, augmentation):
    images, labels = raw_split(data_dir, "train")
    centres = {float(c): i for i, c in enumerate(images[:, 39, 39, 0])}
    assert len(centres) == len(images)  # centre pixels identify the examples
    ds = data.get_dataset(CONFIG, data_dir, "train", batch_size=8, training=True, seed=3,
                          augmentation=augmentation)

    def epoch():
        return np.concatenate([b[0] for b in ds.as_numpy_iterator()])

    first, second = epoch(), epoch()
    assert first.shape == images.shape
    for x in (first, second):
        # Every rotation keeps the centre pixel (bicubic to rounding), so it names the example.
        order = [min(centres, key=lambda c: abs(c - v)) for v in x[:, 39, 39, 0]]
        order = [centres[c] for c in order]
        assert sorted(order) == list(range(len(images)))  # each example once per epoch
        changed = 0
        for k, i in enumerate(order):
            if augmentation == "d4":  # one of the 8 symmetries, exactly
                img = images[i, ..., 0]
                assert any(np.array_equal(x[k, ..., 0], np.rot90(m, t)) for m in (img, img[:, ::-1])
                           for t in range(4))
            changed += not np.array_equal(x[k], images[i])
            # A rotation keeps the radial brightness profile (the Einstein ring and the arcs).
            assert np.corrcoef(radial_profile(x[k]), radial_profile(images[i]))[0, 1] > 0.95
        assert changed >= len(images) - 6  # the identity is 1 of the 8 symmetries
    assert not np.array_equal(first, second)  # new shuffles and transforms each epoch
    # The seed fixes everything: a fresh pipeline repeats the first epoch exactly.
    again = data.get_dataset(CONFIG, data_dir, "train", batch_size=8, training=True, seed=3,
                             augmentation=augmentation)
    np.testing.assert_array_equal(np.concatenate([b[0] for b in again.as_numpy_iterator()]), first)


def test_class_weights_are_n_over_n_c():
    assert data.weights_from_counts([30, 10]) == {0: 40 / 30, 1: 4.0}
    assert data.weights_from_counts([8, 8]) == {0: 2.0, 1: 2.0}
    with pytest.raises(data.DataError):
        data.weights_from_counts([5, 0])


def test_class_weights_count_the_training_split(data_dir):
    _, labels = raw_split(data_dir, "train")
    counts = np.bincount(labels, minlength=2)
    np.testing.assert_array_equal(data.label_counts(CONFIG, data_dir, "train"), counts)
    assert data.class_weights(CONFIG, data_dir) == {c: len(labels) / counts[c] for c in (0, 1)}


# ------------------------------------------------------------------ lens-fit

def fit_argv(data_dir, out, *extra):
    return ["--config", CONFIG, "--data_dir", data_dir, "--out", str(out), "--batch_size", "4",
            "--num_log_images", "2", *extra]


def lens_fit(argv, **kwargs):
    return [sys.executable, "-m", "training.fit", *argv], dict(
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def test_fit_on_two_cpu_replicas_lowers_loss_and_survives_kill_9(data_dir, tmp_path):
    out = tmp_path / "run"
    argv = fit_argv(data_dir, out, "--epochs", "24", "--fine_tune_epochs", "1", "--cpu_replicas", "2")
    argv[argv.index("--batch_size") + 1] = "8"  # the whole split in one step: the loss falls steadily
    cmd, kwargs = lens_fit(argv)
    proc = subprocess.Popen(cmd, **kwargs)
    backup = out / "backup" / "training_metadata.json"
    try:  # kill -9 as soon as the first epoch is backed up
        while proc.poll() is None:
            if backup.exists() and backup.read_text().strip():
                if json.loads(backup.read_text())["epoch"] >= 1:
                    os.kill(proc.pid, signal.SIGKILL)
                    break
            time.sleep(0.02)
        first_out, first_err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL, first_err[-3000:]
    assert "replicas: 2" in first_out
    done = json.loads(backup.read_text())["epoch"]
    assert 1 <= done < 25

    again = subprocess.run(cmd, **kwargs, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "replicas: 2" in again.stdout and "global batch: 16" in again.stdout
    assert f"resuming at epoch {done} of 25" in again.stdout
    rows = read_rows(out / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == list(range(25))  # each epoch exactly once
    losses = [float(r["loss"]) for r in rows]
    # Rotated 16-image epochs are noisy one by one: compare the first and the last five.
    assert np.mean(losses[-5:]) < np.mean(losses[:5]), losses
    lrs = [float(r["learning_rate"]) for r in rows]
    np.testing.assert_allclose(lrs, [1e-3] * 24 + [1e-4], rtol=1e-5)
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "finished" and run["replicas"] == 2
    assert not (out / "backup").exists()  # removed once training finished
    for sub in ("train", "validation", "images"):
        assert any(f.startswith("events.out.tfevents") for f in os.listdir(out / "logs" / sub))
    import models  # noqa: F401  registers the custom layers
    model = keras.models.load_model(out / "model.keras")
    images, _ = raw_split(data_dir, "test")
    p = np.asarray(model.predict(images, verbose=0))
    assert p.shape == (N_EXAMPLES, 2)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-5)


class Interrupt(keras.callbacks.Callback):
    """Dies at the start of epoch `at`, after the backup of the epoch before was written."""

    def __init__(self, at):
        super().__init__()
        self.at = at

    def on_epoch_begin(self, epoch, logs=None):
        if epoch == self.at:
            raise KeyboardInterrupt(f"interrupted at epoch {epoch}")


def test_resume_after_interruption_logs_each_epoch_once(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    argv = fit_argv(data_dir, out, "--epochs", "2", "--fine_tune_epochs", "1", "--augment", "rotate",
                    "--train_examples", "5")
    with pytest.raises(KeyboardInterrupt):
        fit.train(fit.make_parser().parse_args(argv), extra_callbacks=[Interrupt(2)])
    assert [int(r["epoch"]) for r in read_rows(out / "metrics.csv")] == [0, 1]
    assert json.loads((out / "backup" / "training_metadata.json").read_text())["epoch"] == 2
    first = read_rows(out / "metrics.csv")
    # A kill between metrics.csv and the backup at the end of an epoch leaves a row that the
    # backup does not cover; the resumed run must replace it, not add a second one.
    with open(out / "metrics.csv", "a") as f:
        f.write("2,0.5,0.0001,9.9,0.5,9.9\n")

    assert fit.main(argv) == 0
    printed = capsys.readouterr().out
    assert "resuming at epoch 2 of 3" in printed
    # The class weights count the 5 training examples used, not the whole split.
    _, labels = raw_split(data_dir, "train")
    assert f"class weights: {data.weights_from_counts(np.bincount(labels[:5], minlength=2))}" in printed
    rows = read_rows(out / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    assert rows[:2] == first  # the finished epochs were not redone
    assert float(rows[2]["learning_rate"]) == pytest.approx(1e-4)
    assert float(rows[2]["loss"]) != 9.9
    assert json.loads((out / "run.json").read_text())["status"] == "finished"


def test_logged_validation_metrics_cover_the_whole_validation_split(data_dir, tmp_path):
    """The per-epoch val_loss is the loss of the saved model on every validation image (logging
    input images first once truncated the cached validation set to the few it had read; seen on
    an 8,000-image split, not reproduced at this size, so this guards the outcome)."""
    out = tmp_path / "run"
    argv = fit_argv(data_dir, out, "--epochs", "1", "--fine_tune_epochs", "0")
    argv[argv.index("--batch_size") + 1] = "2"
    assert fit.main(argv) == 0
    row = read_rows(out / "metrics.csv")[0]
    import models  # noqa: F401  registers the custom layers
    model = keras.models.load_model(out / "model.keras")
    val = data.get_dataset(CONFIG, data_dir, "validation", 2, False, cache=False)
    loss, accuracy = model.evaluate(val, verbose=0)
    assert float(row["val_loss"]) == pytest.approx(loss, rel=1e-5)
    assert float(row["val_accuracy"]) == pytest.approx(accuracy, abs=1e-6)


def test_xla_trains_the_same_model(data_dir, tmp_path, capsys):
    """--xla compiles the step with XLA (Keras leaves it off on CPU); the numbers barely move."""
    rows = {}
    for flag in ("", "--xla"):
        out = tmp_path / f"run{flag}"
        assert fit.main(fit_argv(data_dir, out, "--epochs", "2", "--fine_tune_epochs", "0",
                                 *([flag] if flag else []))) == 0
        assert f"XLA: {'on' if flag else 'off'}" in capsys.readouterr().out
        rows[flag] = read_rows(out / "metrics.csv")
    for plain, xla in zip(rows[""], rows["--xla"], strict=True):
        assert float(xla["loss"]) == pytest.approx(float(plain["loss"]), rel=1e-3)
        assert float(xla["val_loss"]) == pytest.approx(float(plain["val_loss"]), rel=1e-3)


# ------------------------------------------------------------------ bad input

def run_main_expecting_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        fit.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("flag, value", [("--epochs", "0"), ("--batch_size", "-3"),
                                         ("--cpu_replicas", "0")])
def test_non_positive_counts_are_refused(data_dir, tmp_path, capsys, flag, value):
    argv = fit_argv(data_dir, tmp_path / "run") + [flag, value]
    assert "must be positive" in run_main_expecting_error(argv, capsys)


def test_missing_data_unbuilt_config_and_unknown_model_are_refused(data_dir, tmp_path, capsys):
    err = run_main_expecting_error(fit_argv(str(tmp_path / "nowhere"), tmp_path / "a"), capsys)
    assert err.strip() == f"lens-fit: error: data_dir '{tmp_path / 'nowhere'}' does not exist"
    argv = ["--config", "nsub_p01", "--data_dir", data_dir, "--out", str(tmp_path / "b")]
    err = run_main_expecting_error(argv, capsys)
    assert "'nsub_p01' is not built" in err and "tfds build" in err and err.count("\n") == 1
    argv = ["--config", "nope", "--data_dir", data_dir, "--out", str(tmp_path / "b")]
    err = run_main_expecting_error(argv, capsys)
    assert err.startswith("lens-fit: error: unknown config 'nope'; the configs are: single_p01, ")
    assert "nsub_p33" in err and "tfds build" not in err
    err = run_main_expecting_error(fit_argv(data_dir, tmp_path / "c", "--model", "vgg"), capsys)
    assert "unknown model 'vgg'" in err and "paper_cnn" in err
    assert not (tmp_path / "c").exists()


def test_a_folder_with_another_run_is_refused(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    args = fit.make_parser().parse_args(fit_argv(data_dir, out, "--seed", "1"))
    (out / "run.json").write_text(json.dumps({"status": "running", "args": vars(args)}))
    (out / "backup").mkdir()
    err = run_main_expecting_error(fit_argv(data_dir, out, "--seed", "2"), capsys)
    assert "holds a different run" in err and "seed=1" in err
    foreign = tmp_path / "foreign"
    (foreign / "backup").mkdir(parents=True)
    err = run_main_expecting_error(fit_argv(data_dir, foreign), capsys)
    assert "no run.json" in err


def test_a_run_recorded_before_an_option_existed_resumes_at_its_default(tmp_path):
    """A run.json written before --stream existed lacks its keys; the run must still resume."""
    out = tmp_path / "run"
    out.mkdir()
    args = fit.make_parser().parse_args(fit_argv("unused", out))
    old = {k: v for k, v in vars(args).items() if k not in ("stream", "examples_per_epoch")}
    (out / "run.json").write_text(json.dumps({"status": "running", "args": old}))
    record, epoch = fit.prepare_run_folder(args)
    assert epoch == 0 and record["args"]["stream"] is False
    args.examples_per_epoch = 64  # now differs from the default the old run had
    with pytest.raises(fit.UsageError, match=r"examples_per_epoch=80000 \(now 64\)"):
        fit.prepare_run_folder(args)


def test_fit_streams_simulated_examples_and_validates_on_the_stored_split(data_dir, tmp_path):
    out = tmp_path / "run"
    argv = fit_argv(data_dir, out, "--stream", "--examples_per_epoch", "8", "--stream_workers", "1",
                    "--epochs", "2", "--fine_tune_epochs", "0")
    cmd, kwargs = lens_fit(argv)
    result = subprocess.run(cmd, **kwargs, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "streaming 8 simulated examples an epoch from seed 3000000000" in result.stdout
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "finished"
    assert run["stream"] == {"first_seed": 3_000_000_000, "examples_per_epoch": 8}
    rows = read_rows(out / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    # Validation is the stored split: its accuracy is a multiple of 1/16.
    for r in rows:
        correct = float(r["val_accuracy"]) * N_EXAMPLES
        assert correct == pytest.approx(round(correct), abs=1e-4)


def test_stream_refuses_train_examples_and_partial_batches(data_dir, tmp_path, capsys):
    err = run_main_expecting_error(fit_argv(data_dir, tmp_path / "a", "--stream", "--train_examples", "8"), capsys)
    assert "--stream trains on simulated examples" in err
    err = run_main_expecting_error(fit_argv(data_dir, tmp_path / "b", "--stream", "--examples_per_epoch", "10"),
                                   capsys)
    assert "must be a multiple of the global batch 4" in err


# ------------------------------------------------------------------ --min_train_m_high

CUT = 1e9  # M_sun: between the two m_high halves, so the tiny split holds substructure on both sides


def raw_truth(data_dir, split):
    """(labels, m_high in M_sun, centre pixels) of a split straight from tfds, in file order."""
    exs = list(tfds.as_numpy(tfds.load(f"substructure/{CONFIG}", data_dir=data_dir, split=split)))
    return (np.array([e["label"] for e in exs]), np.array([e["m_high"] for e in exs]),
            np.array([e["image"][39, 39, 0] for e in exs]))


def builder_version():
    from lens_tfds.substructure.substructure_dataset_builder import Builder

    return str(Builder.VERSION)


def test_cut_pipeline_trains_on_every_macro_only_and_no_light_substructure_image(data_dir):
    labels, m_high, centres = raw_truth(data_dir, "train")
    kept = (labels == 0) | (m_high >= CUT)
    assert 0 < np.sum(~kept) < np.sum(labels)  # the cut drops some substructure images, not all
    want = sorted(centres[kept].tolist())
    for cache in (True, False):
        ds = data.get_dataset(CONFIG, data_dir, "train", batch_size=3, training=True, seed=5,
                              cache=cache, augmentation="d4", min_m_high=CUT)
        assert ds.cardinality().numpy() == math.ceil(kept.sum() / 3)
        for _ in range(2):  # each epoch: exactly the kept examples, each once, with their labels
            batches = list(ds.as_numpy_iterator())
            images = np.concatenate([b[0] for b in batches])
            got = images[:, 39, 39, 0]  # the centre pixel survives the 8 symmetries
            assert sorted(got.tolist()) == want
            index = [int(np.flatnonzero(centres == c)[0]) for c in got]
            np.testing.assert_array_equal(np.concatenate([b[1] for b in batches]), labels[index])
            assert np.all(m_high[index][labels[index] == 1] >= CUT)
            assert np.sum(labels[index] == 0) == np.sum(labels == 0)
    # The cut applies to the first --train_examples: the first 6 in file order, then the cut.
    first = data.get_dataset(CONFIG, data_dir, "train[:6]", 16, True, min_m_high=CUT)
    [(images, _)] = list(first.as_numpy_iterator())
    assert sorted(images[:, 39, 39, 0].tolist()) == sorted(centres[:6][kept[:6]].tolist())
    # Validation as fit builds it takes no cut: every image, as stored.
    val_images, _ = raw_split(data_dir, "validation")
    val = data.get_dataset(CONFIG, data_dir, "validation", 5, False)
    np.testing.assert_array_equal(np.concatenate([b[0] for b in val.as_numpy_iterator()]), val_images)


def test_cut_class_weights_are_n_over_n_c_of_what_is_kept(data_dir):
    labels, m_high, _ = raw_truth(data_dir, "train")
    kept = labels[(labels == 0) | (m_high >= CUT)]
    n_c = np.bincount(kept, minlength=2)
    assert n_c[0] == np.sum(labels == 0) and 0 < n_c[1] < np.sum(labels == 1)
    expected = {0: len(kept) / n_c[0], 1: len(kept) / n_c[1]}
    assert data.class_weights(CONFIG, data_dir, "train", CUT) == pytest.approx(expected)
    np.testing.assert_array_equal(data.label_counts(CONFIG, data_dir, "train", CUT), n_c)
    assert expected[1] > expected[0]  # fewer substructure images left: each weighs more
    with pytest.raises(data.DataError, match="leaves no substructure example"):
        data.class_weights(CONFIG, data_dir, "train", float(m_high.max()) * 1.01)


def test_cut_shares_of_two_input_pipelines_cover_the_kept_examples_once(data_dir):
    """What the multi-worker loop reads: each pipeline's share of the kept examples, and its size."""
    from training import multiworker

    labels, m_high, centres = raw_truth(data_dir, "train")
    kept = (labels == 0) | (m_high >= CUT)
    sizes = data.shard_sizes(CONFIG, data_dir, "train", 2, CUT)
    assert sum(sizes) == kept.sum() and max(sizes) - min(sizes) <= 1
    shares = []
    for i in range(2):
        context = tf.distribute.InputContext(num_input_pipelines=2, input_pipeline_id=i)
        ds = data.get_dataset(CONFIG, data_dir, "train", 2, True, seed=1, input_context=context,
                              min_m_high=CUT)
        shares.append(np.concatenate([b[0] for b in ds.as_numpy_iterator()])[:, 39, 39, 0])
        assert len(shares[-1]) == sizes[i]
    assert sorted(np.concatenate(shares).tolist()) == sorted(centres[kept].tolist())
    args = fit.make_parser().parse_args(fit_argv(data_dir, "unused", "--min_train_m_high", str(CUT)))
    assert multiworker.steps_per_epoch(args, 2, "train", 4) == min(sizes) * 2 // 4
    assert multiworker.steps_per_epoch(args, 1, "train", 4) == math.ceil(kept.sum() / 4)


def test_fit_with_a_cut_weights_classes_after_it_and_validates_on_the_whole_split(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    argv = fit_argv(data_dir, out, "--epochs", "1", "--fine_tune_epochs", "0", "--min_train_m_high", "1e9")
    assert fit.main(argv) == 0
    labels, m_high, _ = raw_truth(data_dir, "train")
    n_c = np.bincount(labels[(labels == 0) | (m_high >= CUT)], minlength=2)
    weights = {0: float(n_c.sum() / n_c[0]), 1: float(n_c.sum() / n_c[1])}
    assert f"class weights: {weights}" in capsys.readouterr().out
    run = json.loads((out / "run.json").read_text())
    assert run["args"]["min_train_m_high"] == CUT
    assert run["class_weights"] == {str(k): v for k, v in weights.items()}
    assert run["data_version"] == builder_version()
    # The logged validation is the saved model's on all 16 validation images.
    import models  # noqa: F401  registers the custom layers
    model = keras.models.load_model(out / "model.keras")
    val = data.get_dataset(CONFIG, data_dir, "validation", 4, False, cache=False)
    loss, accuracy = model.evaluate(val, verbose=0)
    row = read_rows(out / "metrics.csv")[0]
    assert float(row["val_loss"]) == pytest.approx(loss, rel=1e-5)
    assert float(row["val_accuracy"]) * N_EXAMPLES == pytest.approx(round(accuracy * N_EXAMPLES), abs=1e-4)


def test_a_run_without_a_cut_records_null(tmp_path):
    out = tmp_path / "run"
    args = fit.make_parser().parse_args(fit_argv("unused", out))
    fit.prepare_run_folder(args, data_version="1.2.3")
    text = (out / "run.json").read_text()
    assert '"min_train_m_high": null' in text and json.loads(text)["data_version"] == "1.2.3"


def test_resume_with_another_cut_or_data_version_is_refused(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    args = fit.make_parser().parse_args(fit_argv(data_dir, out, "--min_train_m_high", "1e9"))
    (out / "run.json").write_text(json.dumps({"status": "running", "args": vars(args),
                                              "data_version": builder_version()}))
    err = run_main_expecting_error(fit_argv(data_dir, out, "--min_train_m_high", "5e8"), capsys)
    assert "holds a different run (min_train_m_high=1000000000.0 (now 500000000.0))" in err
    err = run_main_expecting_error(fit_argv(data_dir, out), capsys)
    assert "min_train_m_high=1000000000.0 (now None)" in err
    # A run recorded before the option existed had the paper's mix.
    old = {k: v for k, v in vars(args).items() if k != "min_train_m_high"}
    (out / "run.json").write_text(json.dumps({"status": "running", "args": old}))
    err = run_main_expecting_error(fit_argv(data_dir, out, "--min_train_m_high", "1e9"), capsys)
    assert "min_train_m_high=None (now 1000000000.0)" in err
    # Data of another builder version: the resumed epochs would train on other images.
    (out / "run.json").write_text(json.dumps({"status": "running", "args": vars(args), "data_version": "0.0.1"}))
    err = run_main_expecting_error(fit_argv(data_dir, out, "--min_train_m_high", "1e9"), capsys)
    assert f"trained on builder 0.0.1 data, and the data is now {builder_version()}" in err
    # A run that records no version was made before lens-fit recorded it: on older data.
    (out / "run.json").write_text(json.dumps({"status": "running", "args": vars(args)}))
    err = run_main_expecting_error(fit_argv(data_dir, out, "--min_train_m_high", "1e9"), capsys)
    assert f"trained on unrecorded builder data, and the data is now {builder_version()}" in err


@pytest.mark.parametrize("value, message", [
    ("-5", "must be positive, got -5.0"), ("0", "must be positive, got 0.0"),
    ("heavy", "'heavy' is not a number"), ("inf", "must be finite, got inf")])
def test_bad_cuts_are_usage_errors(tmp_path, capsys, value, message):
    err = run_main_expecting_error(fit_argv("unused", tmp_path / "run", f"--min_train_m_high={value}"), capsys)
    assert err.splitlines()[-1] == f"lens-fit: error: argument --min_train_m_high: {message}"
    assert not (tmp_path / "run").exists()


def test_a_cut_above_every_substructure_image_is_refused_before_a_run_folder(data_dir, tmp_path, capsys):
    err = run_main_expecting_error(fit_argv(data_dir, tmp_path / "run", "--min_train_m_high", "2e11"), capsys)
    assert err.strip() == ("lens-fit: error: --min_train_m_high 2e+11 leaves no substructure example in "
                           f"{CONFIG} train (its largest m_high is below it)")
    err = run_main_expecting_error(fit_argv(data_dir, tmp_path / "stream", "--stream", "--min_train_m_high",
                                            "2e11"), capsys)
    assert "leaves no substructure example of single_p01 to stream" in err
    assert not (tmp_path / "run").exists() and not (tmp_path / "stream").exists()


def test_fit_streams_with_a_cut_and_records_the_simulators_version(data_dir, tmp_path):
    out = tmp_path / "run"
    argv = fit_argv(data_dir, out, "--stream", "--examples_per_epoch", "4", "--stream_workers", "1",
                    "--epochs", "1", "--fine_tune_epochs", "0", "--min_train_m_high", "3e9")
    cmd, kwargs = lens_fit(argv)
    result = subprocess.run(cmd, **kwargs, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert ("streaming 4 simulated examples an epoch from seed 3000000000; substructure seeds with "
            "m_high < 3e+09 M_sun skipped") in result.stdout
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "finished" and run["args"]["min_train_m_high"] == 3e9
    assert run["class_weights"] == {"0": 2.0, "1": 2.0}  # every streamed batch is half of each class
    assert run["data_version"] == builder_version()


class FirstWeights(keras.callbacks.Callback):
    """Keeps the model's weights as training begins."""

    def on_train_begin(self, logs=None):
        self.weights = [np.array(w) for w in self.model.get_weights()]


def test_init_model_starts_from_a_saved_network_of_the_same_layers(data_dir, tmp_path, capsys):
    first = tmp_path / "first"
    fit.train(fit.make_parser().parse_args(fit_argv(data_dir, first, "--epochs", "1", "--fine_tune_epochs", "0")))
    saved = keras.models.load_model(first / "model.keras", compile=False).get_weights()
    seen = FirstWeights()
    argv = fit_argv(data_dir, tmp_path / "second", "--epochs", "1", "--fine_tune_epochs", "0", "--seed", "7",
                    "--init_model", str(first / "model.keras"))
    state = fit.train(fit.make_parser().parse_args(argv), extra_callbacks=[seen])
    assert state["args"]["init_model"] == str(first / "model.keras")
    assert len(seen.weights) == len(saved)
    for got, want in zip(seen.weights, saved):
        np.testing.assert_array_equal(got, want)
    # a fresh network of that seed starts elsewhere
    fresh = FirstWeights()
    fit.train(fit.make_parser().parse_args(fit_argv(data_dir, tmp_path / "third", "--epochs", "1",
                                                    "--fine_tune_epochs", "0", "--seed", "7")),
              extra_callbacks=[fresh])
    assert not np.array_equal(fresh.weights[0], saved[0])
    # another architecture, or no file, is a usage error before any run folder
    err = run_main_expecting_error(fit_argv(data_dir, tmp_path / "deep", "--model", "paper_cnn_deep",
                                            "--init_model", str(first / "model.keras")), capsys)
    assert "do not fit --model paper_cnn_deep" in err and not (tmp_path / "deep").exists()
    err = run_main_expecting_error(fit_argv(data_dir, tmp_path / "none", "--init_model", str(tmp_path / "x.keras")),
                                   capsys)
    assert "--init_model" in err and "no such file" in err and not (tmp_path / "none").exists()


def test_stop_patience_ends_the_first_phase_early_and_fine_tunes_from_there(data_dir, tmp_path):
    from training.callbacks import fine_tune_start

    out = tmp_path / "run"
    argv = fit_argv(data_dir, out, "--epochs", "6", "--fine_tune_epochs", "1", "--patience", "3",
                    "--stop_patience", "1")
    state = fit.train(fit.make_parser().parse_args(argv))
    assert state["args"]["stop_patience"] == 1
    rows = read_rows(out / "metrics.csv")
    val = {int(r["epoch"]): float(r["val_accuracy"]) for r in rows}
    start = fine_tune_start(val, 6, 1)
    assert start < 6  # 16 validation images: the accuracy stalls within 6 epochs
    assert [float(r["learning_rate"]) for r in rows] == pytest.approx([1e-3] * start + [1e-4])
