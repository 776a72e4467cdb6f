"""benchmarks/compare.py: the count of alive dense units, on a network with units killed by hand."""
import importlib.util
from pathlib import Path

import keras
import numpy as np

import models

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "compare.py"
_SPEC = importlib.util.spec_from_file_location("compare", _PATH)
compare = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(compare)


def test_alive_units_counts_units_that_fire_on_some_image():
    keras.utils.set_random_seed(0)
    images = np.random.default_rng(0).gamma(2.0, size=(32, 79, 79, 1)).astype(np.float32)
    assert list(compare.alive_units(models.build_model("paper_cnn_bn"), images)) == [
        "dense1", "dense2", "dense3", "dense4"]
    model = models.build_model("paper_cnn")
    before = compare.alive_units(model, images)
    assert all(0 < alive <= units == 75 for alive, units in before.values()), before
    # Ten units of dense2 that fire get a bias no input can overcome: they never fire again.
    kernel, bias = model.get_layer("dense2").get_weights()
    fired = keras.Model(model.input, model.get_layer("dense2").output).predict(images, verbose=0).max(axis=0) > 0
    bias[np.flatnonzero(fired)[:10]] = -1e6
    model.get_layer("dense2").set_weights([kernel, bias])
    assert compare.alive_units(model, images)["dense2"] == [before["dense2"][0] - 10, 75]
    plain = keras.Sequential([keras.Input((79, 79, 1)), keras.layers.Flatten(), keras.layers.Dense(2)])
    assert compare.alive_units(plain, images) == {}
