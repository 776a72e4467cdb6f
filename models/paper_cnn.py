"""The CNN of Diaz Rivero & Dvorkin (2019, arXiv:1910.00015), Table I.

| layer            | output       |
|------------------|--------------|
| input            | 79 x 79 x 1  |
| conv 7x7/2, 16   | 37 x 37 x 16 | + batch norm + ReLU
| conv 4x4/3, 16   | 12 x 12 x 16 | + batch norm + ReLU
| flatten          | 2304         |
| 4 x dense 75     | 75           | ReLU
| dense 2          | 2            | softmax

No padding, no pooling, Glorot-normal ("normal Xavier") weights: 195,103 trainable parameters.
"""
from __future__ import annotations

import keras
import numpy as np
from keras import layers, ops

INPUT_SHAPE = (79, 79, 1)
NUM_CLASSES = 2
INIT = keras.initializers.GlorotNormal  # the paper's "normal Xavier"


@keras.saving.register_keras_serializable(package="models")
class Standardize(layers.Layer):
    """Per-image standardisation: (x - mean(x)) / std(x) over each image's pixels.

    Why inside the model and why per image: raw images are counts/s on a scale set by the
    source brightness, far from the unit scale that Glorot weights and Adam's default step
    assume (and 250 times apart between builders 1.x and 2.0.0), and their overall
    brightness changes from lens to lens while the noise level is set relative to the arc
    signal. Standardising each image makes the network see contrast, not absolute flux, with no
    statistic taken from a training set, so a saved model takes raw images from any source.
    (`tf.image.per_image_standardization` is not used: it floors the std at 1/sqrt(pixels),
    about 0.013, larger than a dim image's std (nsub_p01_dim), so there it would silently
    become a fixed scale.)
    """

    def __init__(self, epsilon: float = 1e-12, **kwargs):
        super().__init__(**kwargs)
        self.epsilon = epsilon

    def call(self, x):
        x = ops.cast(x, "float32")
        mean = ops.mean(x, axis=(1, 2, 3), keepdims=True)
        std = ops.std(x, axis=(1, 2, 3), keepdims=True)
        return (x - mean) / ops.maximum(std, self.epsilon)

    def compute_output_shape(self, input_shape):
        return input_shape

    def get_config(self):
        return {**super().get_config(), "epsilon": self.epsilon}


def features(inputs, dense_units: int = 75, num_dense: int = 4, dense_batchnorm: bool = False,
             filters: int = 16, third_conv: bool = False):
    """Returns the paper's network up to its output layer: standardise, two convolutions with
    batch norm and ReLU, flatten, `num_dense` ReLU dense layers (a (B, dense_units) tensor).

    dense_batchnorm: batch norm between each dense layer and its ReLU, as the convolutions have
    it (not in the paper's Table I): it keeps the dense units from dying in training
    (docs/experiments/dead_units.md).
    filters: channels of each convolution (the paper's 16).
    third_conv: a third convolution (3x3, stride 1, padded: still 12 x 12) with batch norm and
    ReLU after the second, so the flattened size and the dense layers stay the paper's."""
    x = Standardize(name="standardize")(inputs)
    convs = [(7, 2, "valid"), (4, 3, "valid")] + ([(3, 1, "same")] if third_conv else [])
    for i, (size, stride, padding) in enumerate(convs, start=1):
        x = layers.Conv2D(filters, size, strides=stride, padding=padding, kernel_initializer=INIT(),
                          name=f"conv{i}")(x)
        x = layers.BatchNormalization(name=f"bn{i}")(x)
        x = layers.ReLU(name=f"relu{i}")(x)
    x = layers.Flatten(name="flatten")(x)
    for i in range(1, num_dense + 1):
        if dense_batchnorm:
            x = layers.Dense(dense_units, kernel_initializer=INIT(), name=f"dense{i}_linear")(x)
            x = layers.BatchNormalization(name=f"dense{i}_bn")(x)
            x = layers.ReLU(name=f"dense{i}")(x)
        else:
            x = layers.Dense(dense_units, activation="relu", kernel_initializer=INIT(),
                             name=f"dense{i}")(x)
    return x


def dense_unit_layers(model: keras.Model) -> list[str]:
    """Names of the layers whose outputs are the dense ReLU units (`features`' dense1, dense2, ...)."""
    return [layer.name for layer in model.layers
            if layer.name.startswith("dense") and layer.name[5:].isdigit()]


def with_dense_units(model: keras.Model) -> tuple[keras.Model, list[str]]:
    """A model of the same weights whose outputs are [the network's output, then the units of each
    dense ReLU layer that `dense_unit_layers` names], and those names ([] and `model` itself for a
    network without them)."""
    names = dense_unit_layers(model)
    if not names:
        return model, []
    return keras.Model(model.inputs, [model.output, *(model.get_layer(n).output for n in names)]), names


def dense_unit_outputs(model: keras.Model, images, batch_size: int = 256):
    """The network's output on `images` (N, 79, 79, 1) as numpy (N, classes), and {dense ReLU
    layer of `dense_unit_layers`: its units (N, units)} ({} for a network without them); one pass."""
    joint, names = with_dense_units(model)
    return split_outputs(joint.predict(images, batch_size=batch_size, verbose=0), names)


def split_outputs(outputs, names: list[str]) -> tuple[np.ndarray, dict]:
    """`with_dense_units`' model's outputs on a batch, as numpy: (the network's output, {dense
    layer in `names`: its units}). Keras gives the bare output when `names` is []."""
    if not names:
        return np.asarray(outputs), {}
    output, *units = outputs
    return np.asarray(output), {n: np.asarray(u) for n, u in zip(names, units)}


def blind_images(units: dict, n: int) -> np.ndarray:
    """(n,) bool from `dense_unit_outputs`' units of n images: True where some dense ReLU layer is
    zero in every unit. Everything after that layer is then fixed, so the network gives every image
    where that layer is off the same output, whatever it holds: it has seen nothing in it. All
    False without units."""
    blind = np.zeros(n, bool)
    for u in units.values():
        blind |= ~(u.reshape(n, -1) > 0).any(axis=1)
    return blind


def make_model(input_shape=INPUT_SHAPE, num_classes: int = NUM_CLASSES, dense_units: int = 75,
               num_dense: int = 4, dense_batchnorm: bool = False, filters: int = 16,
               third_conv: bool = False, name: str = "paper_cnn") -> keras.Model:
    """Returns the paper's CNN (uncompiled) mapping raw images to class probabilities; the
    keywords past num_classes are `features`'."""
    inputs = keras.Input(shape=input_shape, name="image")
    x = features(inputs, dense_units, num_dense, dense_batchnorm, filters, third_conv)
    outputs = layers.Dense(num_classes, activation="softmax", kernel_initializer=INIT(),
                           name="probabilities")(x)
    return keras.Model(inputs, outputs, name=name)
