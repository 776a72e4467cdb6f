"""models/where_cnn.py and its cell labels (training.data, target="cell")."""
import numpy as np
import pytest
import tensorflow as tf

import models
from conftest import TINY_CONFIG
from models import where_cnn
from models.where_cnn import CELLS, NONE
from training import data, fit


def test_the_pixel_grid_is_the_simulators():
    from lens_tfds.config import get_config, pixel_centres

    config = get_config("nsub_p01")
    assert data.NUM_PIXELS == config.num_pixels == models.INPUT_SHAPE[0]
    assert data.PIXEL_SCALE == pytest.approx(config.pixel_scale, rel=1e-12)
    centres = pixel_centres(config.num_pixels, config.pixel_scale)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-2.4, 2.4, (2, 500))
    want = np.abs(centres[None] - y[:, None]).argmin(1) * 79 + np.abs(centres[None] - x[:, None]).argmin(1)
    got = data.subhalo_pixel(np.ones(500, np.int64), x, y).numpy()
    np.testing.assert_array_equal(got, want)
    assert data.subhalo_pixel(0, 1.0, 1.0).numpy() == -1


def test_cells_split_each_side_in_twelve_symmetric_about_the_centre():
    i = np.arange(79)
    cells = where_cnn.cell_of_pixel(i, i).numpy() // CELLS
    assert cells[0] == 0 and cells[-1] == CELLS - 1 and cells[39] == 6
    off_centre = i != 39  # every other pixel's mirror image lies in the mirror cell
    counts = np.bincount(cells[off_centre])
    assert set(counts) == {6, 7} and np.array_equal(counts, counts[::-1])
    assert np.array_equal(cells[off_centre], (CELLS - 1 - cells[::-1])[off_centre])


@pytest.mark.parametrize("augmentation", ["d4", "rotate", "none"])
def test_the_cell_label_moves_with_the_image(augmentation):
    """An image that is one bright pixel at the subhalo: after any transform its cell label is
    the cell of the pixel where the image now peaks."""
    rng = np.random.default_rng(1)
    rows, cols = rng.integers(12, 67, (2, 64))  # away from the corners a rotation reflects in
    pixels = rows * 79 + cols
    pixels[::4] = -1  # macro-only
    images = np.zeros((64, 79, 79, 1), np.float32)
    images[np.arange(64), rows, cols, 0] = 1.0
    moved, cells = data.augment_with_cells(tf.constant(images), tf.constant(pixels, tf.int64),
                                           tf.constant([3, 4], tf.int64), augmentation)
    alone = data.augment(tf.constant(images), tf.constant([3, 4], tf.int64), augmentation)
    np.testing.assert_array_equal(moved.numpy(), np.asarray(alone))  # the same transforms
    peak = moved.numpy().reshape(64, -1).argmax(1)
    want = np.where(pixels >= 0, where_cnn.cell_of_pixel(peak // 79, peak % 79).numpy(), NONE)
    np.testing.assert_array_equal(cells.numpy(), want)
    if augmentation == "none":
        np.testing.assert_array_equal(peak[pixels >= 0], pixels[pixels >= 0])


def test_the_model_returns_substructure_probabilities_and_saves(tmp_path):
    model = models.build_model("paper_cnn_where")
    assert model.output_shape == (None, 2) and model.get_layer("cells").output.shape == (None, NONE + 1)
    assert models.target("paper_cnn_where") == "cell" and models.target("paper_cnn") == "label"
    model.compile(optimizer="adam", loss="sparse_categorical_crossentropy", metrics=["accuracy"])
    rng = np.random.default_rng(2)
    x = rng.poisson(50, (32, 79, 79, 1)).astype(np.float32)
    cells = rng.integers(0, NONE + 1, 32)
    logs = model.fit(x, cells, batch_size=16, epochs=1, verbose=0).history
    assert np.isfinite(logs["loss"][0]) and logs["loss"][0] > 3  # ~ ln 145 at the start: the cell loss
    p = model.predict(x, verbose=0)
    import keras
    cell_probs = keras.Model(model.inputs, model.get_layer("cells").output).predict(x, verbose=0)
    np.testing.assert_allclose(p[:, 0], cell_probs[:, NONE], rtol=1e-6)
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=1e-6)
    model.save(tmp_path / "m.keras")
    again = keras.models.load_model(tmp_path / "m.keras")
    np.testing.assert_allclose(again.predict(x, verbose=0), p, rtol=1e-5)
    assert type(again).__name__ == "WhereModel"


def test_cell_class_weights_key_the_binary_weights_by_cell():
    weights = where_cnn.cell_class_weights({0: 1.8, 1: 2.2})
    assert len(weights) == NONE + 1 and weights[NONE] == 1.8 and weights[0] == weights[NONE - 1] == 2.2


def test_lens_fit_trains_the_where_model_on_stored_positions(tiny_data_dir, tmp_path, capsys):
    ds = data.get_dataset(TINY_CONFIG, tiny_data_dir, "train", 16, True, augmentation="none",
                          target="cell")
    (_, cells), = ds.take(1).as_numpy_iterator()
    raw = data.load_split(TINY_CONFIG, tiny_data_dir, "train", target="pixel")
    pixels = np.sort([p for _, p in raw.as_numpy_iterator()])
    want = np.sort(np.where(pixels >= 0, where_cnn.cell_of_pixel(pixels // 79, pixels % 79).numpy(), NONE))
    np.testing.assert_array_equal(np.sort(cells), want)  # the same examples, shuffled
    assert (pixels >= 0).sum() == 8 and len(set(want[want < NONE])) > 1
    with pytest.raises(data.DataError, match="target"):
        data.get_dataset(TINY_CONFIG, tiny_data_dir, "validation", 4, False, target="cell")

    out = tmp_path / "run"
    argv = ["--config", TINY_CONFIG, "--data_dir", tiny_data_dir, "--out", str(out), "--model",
            "paper_cnn_where", "--batch_size", "4", "--epochs", "2", "--fine_tune_epochs", "0",
            "--num_log_images", "0"]
    assert fit.main(argv) == 0
    import keras
    model = keras.models.load_model(out / "model.keras")
    images = np.stack([im for im, _ in data.load_split(TINY_CONFIG, tiny_data_dir, "test").as_numpy_iterator()])
    p = model.predict(images, verbose=0)
    assert p.shape == (16, 2) and np.allclose(p.sum(1), 1.0, rtol=1e-5)
    with pytest.raises(SystemExit):
        fit.main(argv[:-6] + ["--out", str(tmp_path / "s"), "--stream", "--examples_per_epoch", "8"])
    assert "does not take --stream" in capsys.readouterr().err


def test_two_cpu_replicas_log_the_whole_cell_loss(tiny_data_dir, tmp_path):
    """The custom step divides the loss by the replica count for the gradient; the logged loss
    must not be: one step of 16 images at a negligible rate logs the same loss on 1 and 2 replicas."""
    import subprocess
    import sys

    def first_loss(replicas):
        out = tmp_path / f"r{replicas}"
        argv = ["--config", TINY_CONFIG, "--data_dir", tiny_data_dir, "--out", str(out), "--model",
                "paper_cnn_where", "--batch_size", str(16 // replicas), "--epochs", "1",
                "--fine_tune_epochs", "0", "--learning_rate", "1e-12", "--augment", "none",
                "--num_log_images", "0", "--cpu_replicas", str(replicas)]
        done = subprocess.run([sys.executable, "-m", "training.fit", *argv], capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        assert f"replicas: {replicas}" in done.stdout
        rows = (out / "metrics.csv").read_text().splitlines()
        header = rows[0].split(",")
        return float(rows[1].split(",")[header.index("loss")])

    one, two = first_loss(1), first_loss(2)
    # Class weights N/N_c = 2 on a near-uniform 145-way softmax: about 2 ln 145 = 9.95.
    assert 8 < one < 12
    # Batch norm takes its statistics per replica (8 images, not 16): close, not equal.
    assert two == pytest.approx(one, rel=0.1)
