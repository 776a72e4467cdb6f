"""`resnet`: a residual network for 79 x 79 lens images that keeps the full resolution first.

| stage            | output            |
|------------------|-------------------|
| standardise      | 79 x 79 x 1       |
| conv 3x3/1       | 79 x 79 x w       | + batch norm + ReLU
| blocks[0] blocks | 79 x 79 x w       | (the paper's CNN strides by 2 in its first layer)
| blocks[1] blocks | 40 x 40 x 2w      | the first one strides by 2
| blocks[2] blocks | 20 x 20 x 4w      |
| blocks[3] blocks | 10 x 10 x 8w      |
| avg and max pool | 16w               | both over the map: a subhalo is one local defect
| dense 2          | 2                 | softmax

A block is two 3x3 convolutions with batch norm, added to its input (He et al. 2016); a block
that strides or widens projects its input with a 1x1 convolution. "Same" padding, He-normal
weights. Only keras.layers and keras.ops, so it runs on every Keras backend.
"""
from __future__ import annotations

import keras
from keras import layers

from models.paper_cnn import INPUT_SHAPE, NUM_CLASSES, Standardize


def _block(x, width: int, stride: int, name: str):
    """Returns a basic residual block's output (B, H/stride, W/stride, width)."""
    conv = dict(padding="same", use_bias=False, kernel_initializer="he_normal")
    y = layers.Conv2D(width, 3, strides=stride, name=f"{name}_conv1", **conv)(x)
    y = layers.BatchNormalization(name=f"{name}_bn1")(y)
    y = layers.ReLU(name=f"{name}_relu1")(y)
    y = layers.Conv2D(width, 3, name=f"{name}_conv2", **conv)(y)
    y = layers.BatchNormalization(name=f"{name}_bn2")(y)
    if stride != 1 or x.shape[-1] != width:
        x = layers.Conv2D(width, 1, strides=stride, name=f"{name}_project", **conv)(x)
        x = layers.BatchNormalization(name=f"{name}_project_bn")(x)
    return layers.ReLU(name=f"{name}_out")(layers.Add(name=f"{name}_add")([x, y]))


def make_model(input_shape=INPUT_SHAPE, num_classes: int = NUM_CLASSES, width: int = 16,
               blocks: tuple[int, ...] = (2, 2, 2, 2), name: str = "resnet") -> keras.Model:
    """Returns the residual network (uncompiled) mapping raw images to class probabilities."""
    inputs = keras.Input(shape=input_shape, name="image")
    x = Standardize(name="standardize")(inputs)
    x = layers.Conv2D(width, 3, padding="same", use_bias=False, kernel_initializer="he_normal",
                      name="stem_conv")(x)
    x = layers.ReLU(name="stem_relu")(layers.BatchNormalization(name="stem_bn")(x))
    for stage, count in enumerate(blocks):
        for i in range(count):
            stride = 2 if stage > 0 and i == 0 else 1
            x = _block(x, width * 2 ** stage, stride, f"stage{stage + 1}_block{i + 1}")
    x = layers.Concatenate(name="pool")([layers.GlobalAveragePooling2D(name="avg_pool")(x),
                                         layers.GlobalMaxPooling2D(name="max_pool")(x)])
    outputs = layers.Dense(num_classes, activation="softmax", name="probabilities")(x)
    return keras.Model(inputs, outputs, name=name)
