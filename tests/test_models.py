"""The model registry and the paper's CNN against Table I of arXiv:1910.00015."""
import math

import keras
import numpy as np
import pytest

import models
from models import paper_cnn
from models.paper_cnn import Standardize


@pytest.fixture(scope="module")
def cnn():
    keras.utils.set_random_seed(0)
    return models.build_model("paper_cnn")


def test_registry_lists_and_rejects_names():
    assert "paper_cnn" in models.available_models()
    with pytest.raises(ValueError, match="unknown model 'resnet9000'.*paper_cnn"):
        models.build_model("resnet9000")


def test_paper_cnn_shapes_follow_the_table(cnn):
    assert cnn.input_shape == (None, 79, 79, 1)
    assert cnn.output_shape == (None, 2)
    shapes = {layer.name: layer.output.shape[1:] for layer in cnn.layers}
    assert shapes["conv1"] == (37, 37, 16)
    assert shapes["conv2"] == (12, 12, 16)
    assert shapes["flatten"] == (2304,)
    dense = [layer for layer in cnn.layers if isinstance(layer, keras.layers.Dense)]
    assert [d.units for d in dense] == [75, 75, 75, 75, 2]
    assert [d.activation.__name__ for d in dense] == ["relu"] * 4 + ["softmax"]


def test_input_shape_is_every_datasets_image_shape(cnn, tmp_path):
    """models and lens_tfds do not import each other, so their (79, 79, 1) meet only here: the
    network's input is what every config's builder declares and generate_example makes."""
    import tensorflow_datasets as tfds

    import lens_tfds
    assert cnn.input_shape[1:] == paper_cnn.INPUT_SHAPE
    for name, config in lens_tfds.CONFIGS.items():
        info = tfds.builder(f"substructure/{name}", data_dir=str(tmp_path)).info
        assert info.features["image"].shape == (config.num_pixels, config.num_pixels, 1) == paper_cnn.INPUT_SHAPE
    assert lens_tfds.generate_example("single_p01", "train", 0)["image"].shape == paper_cnn.INPUT_SHAPE


def test_paper_cnn_layers_are_conv_bn_relu_without_padding_or_pooling(cnn):
    convs = [layer for layer in cnn.layers if isinstance(layer, keras.layers.Conv2D)]
    assert [(c.filters, c.kernel_size, c.strides, c.padding) for c in convs] == [
        (16, (7, 7), (2, 2), "valid"), (16, (4, 4), (3, 3), "valid")]
    kinds = [type(layer).__name__ for layer in cnn.layers]
    assert kinds[kinds.index("Conv2D"):kinds.index("Flatten")] == [
        "Conv2D", "BatchNormalization", "ReLU"] * 2
    assert not any("Pooling" in k for k in kinds)


def test_paper_cnn_parameter_count(cnn):
    trainable = sum(int(np.prod(w.shape)) for w in cnn.trainable_weights)
    assert trainable == 195_103


def test_paper_cnn_bn_adds_batch_norm_before_each_dense_relu(cnn):
    bn = models.build_model("paper_cnn_bn")
    kinds = [type(layer).__name__ for layer in bn.layers]
    assert kinds[kinds.index("Flatten") + 1:-1] == ["Dense", "BatchNormalization", "ReLU"] * 4
    # Each of the 4 dense layers gains a scale and an offset per unit: 4 x 2 x 75 trainable.
    assert sum(int(np.prod(w.shape)) for w in bn.trainable_weights) == 195_103 + 4 * 2 * 75
    assert paper_cnn.dense_unit_layers(cnn) == paper_cnn.dense_unit_layers(bn) == [
        "dense1", "dense2", "dense3", "dense4"]
    assert bn.get_layer("dense1").output.shape == (None, 75)


def test_the_wide_and_deep_paper_cnns_keep_the_paper_s_resolution():
    wide, deep = models.build_model("paper_cnn_wide"), models.build_model("paper_cnn_deep")
    assert wide.get_layer("relu2").output.shape == (None, 12, 12, 32)
    assert deep.get_layer("relu3").output.shape == (None, 12, 12, 16)
    # wide: conv1 7*7*32+32, conv2 4*4*32*32+32, bn 2 x 2 x 32, dense1 4608*75+75, 3 x (75*75+75),
    # dense bn 4 x 2 x 75, output 75*2+2.
    assert sum(int(np.prod(w.shape)) for w in wide.trainable_weights) == (
        7 * 7 * 32 + 32 + 16 * 32 * 32 + 32 + 4 * 32 + 4608 * 75 + 75 + 3 * (75 * 75 + 75) + 600 + 152)
    # deep: the paper's 195,103 plus a 3x3 16 -> 16 convolution and its batch norm.
    assert sum(int(np.prod(w.shape)) for w in deep.trainable_weights) == 195_103 + 9 * 16 * 16 + 16 + 2 * 16
    images = np.random.default_rng(0).gamma(2.0, size=(3, 79, 79, 1)).astype(np.float32)
    for net in (wide, deep):
        p = net.predict(images, verbose=0)
        np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-5)


def test_a_network_with_a_dense_layer_off_is_blind_to_every_image():
    keras.utils.set_random_seed(0)
    model = models.build_model("paper_cnn")
    images = np.random.default_rng(1).gamma(2.0, size=(6, 79, 79, 1)).astype(np.float32)
    output, units = paper_cnn.dense_unit_outputs(model, images)
    np.testing.assert_allclose(output, model.predict(images, verbose=0), atol=1e-6)
    assert list(units) == ["dense1", "dense2", "dense3", "dense4"] and units["dense1"].shape == (6, 75)
    assert not paper_cnn.blind_images(units, 6).any()
    assert len(np.unique(output[:, 1].round(6))) == 6
    # dense3 off in every unit: what follows is fixed, so every image gets dense4's bias path.
    kernel, bias = model.get_layer("dense3").get_weights()
    model.get_layer("dense3").set_weights([kernel, np.full_like(bias, -1e6)])
    output, units = paper_cnn.dense_unit_outputs(model, images)
    assert paper_cnn.blind_images(units, 6).all()
    np.testing.assert_allclose(output, np.broadcast_to(output[0], output.shape), atol=1e-7)
    plain = keras.Sequential([keras.Input((79, 79, 1)), keras.layers.Flatten(), keras.layers.Dense(2)])
    output, units = paper_cnn.dense_unit_outputs(plain, images)
    assert output.shape == (6, 2) and units == {} and not paper_cnn.blind_images(units, 6).any()


def test_paper_cnn_uses_glorot_normal(cnn):
    layers = [layer for layer in cnn.layers if isinstance(layer, (keras.layers.Conv2D, keras.layers.Dense))]
    assert all(isinstance(layer.kernel_initializer, keras.initializers.GlorotNormal) for layer in layers)
    # The drawn weights have the Glorot std sqrt(2 / (fan_in + fan_out)) and are centred.
    kernel = np.asarray(cnn.get_layer("dense1").kernel)
    expected = math.sqrt(2.0 / (2304 + 75))
    assert abs(kernel.std() / expected - 1) < 0.03
    assert abs(kernel.mean()) < 0.05 * expected


def test_model_takes_raw_images_and_ignores_overall_scale(cnn):
    rng = np.random.default_rng(0)
    images = (rng.normal(size=(4, 79, 79, 1)) * 1e-3 + 2e-3).astype("float32")
    p = np.asarray(cnn(images, training=False))
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-5)
    # Per-image standardisation: a brighter copy of an image gets the same probabilities.
    np.testing.assert_allclose(np.asarray(cnn(images * 37.0, training=False)), p, atol=1e-5)


def test_standardize_gives_zero_mean_unit_std():
    x = np.random.default_rng(1).normal(3e-3, 5e-4, size=(3, 79, 79, 1)).astype("float32")
    y = np.asarray(Standardize()(x))
    np.testing.assert_allclose(y.mean(axis=(1, 2, 3)), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.std(axis=(1, 2, 3)), 1.0, rtol=1e-4)


def test_saved_model_loads_after_import_models(cnn, tmp_path):
    path = tmp_path / "model.keras"
    cnn.save(path)
    loaded = keras.models.load_model(path)
    x = np.random.default_rng(2).normal(1e-3, 1e-3, size=(2, 79, 79, 1)).astype("float32")
    np.testing.assert_allclose(np.asarray(loaded(x)), np.asarray(cnn(x)), atol=1e-6)


def test_resnet_keeps_full_resolution_first_and_takes_raw_images(tmp_path):
    keras.utils.set_random_seed(0)
    net = models.build_model("resnet")
    assert net.output_shape == (None, 2)
    shapes = {layer.name: layer.output.shape[1:] for layer in net.layers}
    assert shapes["stem_conv"] == (79, 79, 16) and shapes["stage1_block2_out"] == (79, 79, 16)
    assert shapes["stage4_block2_out"] == (10, 10, 128) and shapes["pool"] == (256,)
    assert sum(math.prod(w.shape) for w in net.trainable_weights) == 700_402
    images = np.random.default_rng(3).normal(2e-3, 1e-3, size=(2, 79, 79, 1)).astype("float32")
    p = np.asarray(net(images, training=False))
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(net(images * 37.0, training=False)), p, atol=1e-5)
    net.save(tmp_path / "resnet.keras")
    np.testing.assert_allclose(np.asarray(keras.models.load_model(tmp_path / "resnet.keras")(images)), p,
                               atol=1e-6)
