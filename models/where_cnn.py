"""`paper_cnn_where`: the paper's CNN trained to say *where* the most massive subhalo is.

The network is `paper_cnn` up to its last layer; its head is a softmax over 145 classes: the
144 cells of a 12 x 12 grid over the image ("the most massive subhalo lies in this cell") and
`NONE` ("no substructure"). Like every model here it returns (B, 2) probabilities of
(macro_only, substructure), with P(substructure) = 1 - P(NONE), so the tools use it unchanged.
Only training differs: `train_step` fits the 145-way head to the cell of each training image
(`training.data.get_dataset(..., target="cell")`), which tells the network where to look.
Validation and evaluation use the binary labels.
"""
from __future__ import annotations

import keras
from keras import layers, ops

from models.paper_cnn import INIT, INPUT_SHAPE, features

CELLS = 12  # cells along each side: the size of paper_cnn's last feature map
NONE = CELLS * CELLS  # the class "no substructure"
TARGET = "cell"  # what training.data must give this model as labels


def cell_of_pixel(rows, cols, num_pixels: int = INPUT_SHAPE[0]):
    """Returns the class of pixel (row, col) (int arrays or tensors): row_cell * 12 + col_cell.

    The cells split each side into 12 equal lengths, so the grid is symmetric about the image
    centre; a pixel's cell is the one that holds its centre (the centre pixel of 79 goes to 6).
    """
    def cell(i):
        return ops.clip(ops.floor((ops.cast(i, "float32") + 0.5) * CELLS / num_pixels), 0, CELLS - 1)

    return ops.cast(cell(rows) * CELLS + cell(cols), "int64")


def cell_class_weights(weights: dict) -> dict:
    """Returns binary class weights {0: w_macro, 1: w_sub} keyed by cell label instead: every
    cell gets w_sub and NONE gets w_macro."""
    return {**{c: weights[1] for c in range(NONE)}, NONE: weights[0]}


@keras.saving.register_keras_serializable(package="models")
class SubstructureFromCells(layers.Layer):
    """(B, 145) cell probabilities -> (B, 2) probabilities (P(NONE), 1 - P(NONE))."""

    def call(self, cells):
        none = cells[:, NONE:]
        return ops.concatenate([none, 1.0 - none], axis=-1)

    def compute_output_shape(self, input_shape):
        return (input_shape[0], 2)


@keras.saving.register_keras_serializable(package="models")
class WhereModel(keras.Model):
    """A functional model whose output is (B, 2) and whose training step fits its layer
    "cells" (B, 145) to integer cell labels (NONE for macro-only images)."""

    def train_step(self, data):
        """Keras' step (keras/src/backend/tensorflow/trainer.py) with the loss on "cells"."""
        import tensorflow as tf

        x, y, sample_weight = keras.utils.unpack_x_y_sample_weight(data)
        # A view of the same layers, made per trace and never stored, so it is not saved twice.
        cells_of = keras.Model(self.inputs, self.get_layer("cells").output)
        with tf.GradientTape() as tape:
            cells = cells_of(x, training=True)
            # The loss is divided by the replica count (Keras' Loss), the tracker gets it whole.
            loss = self.compute_loss(x=x, y=y, y_pred=cells, sample_weight=sample_weight)
            scaled = self.optimizer.scale_loss(loss)
        gradients = tape.gradient(scaled, self.trainable_variables)
        self.optimizer.apply_gradients(zip(gradients, self.trainable_variables))
        replicas = tf.distribute.get_replica_context().num_replicas_in_sync
        for metric in self.metrics:
            if metric.name == "loss":
                metric.update_state(loss * replicas, sample_weight=tf.shape(x)[0])
        binary = ops.cast(ops.not_equal(y, NONE), "int64")
        return self.compute_metrics(x, binary, SubstructureFromCells()(cells), sample_weight)


def make_model(input_shape=INPUT_SHAPE, dense_units: int = 75, num_dense: int = 4,
               name: str = "paper_cnn_where") -> keras.Model:
    """Returns `paper_cnn_where` (uncompiled): raw images -> (B, 2) class probabilities."""
    inputs = keras.Input(shape=input_shape, name="image")
    x = features(inputs, dense_units, num_dense)
    cells = layers.Dense(NONE + 1, activation="softmax", kernel_initializer=INIT(), name="cells")(x)
    outputs = SubstructureFromCells(name="probabilities")(cells)
    return WhereModel(inputs, outputs, name=name)
