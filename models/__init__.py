"""Keras models that classify lens images: a small registry behind `build_model(name)`.

Every model takes raw images (79, 79, 1) in counts/s and returns softmax probabilities over
(macro_only, substructure); any input scaling lives inside the model. Importing this package
registers the custom layers, so `keras.models.load_model("RUN/model.keras")` works after
`import models`.
"""
from __future__ import annotations

import functools

from models import paper_cnn, resnet, where_cnn
from models.paper_cnn import INPUT_SHAPE, NUM_CLASSES

_REGISTRY = {
    "paper_cnn": paper_cnn.make_model,
    "paper_cnn_bn": functools.partial(paper_cnn.make_model, dense_batchnorm=True, name="paper_cnn_bn"),
    # More capacity at the paper's resolution (issue "A detector beyond the paper's recipe"):
    # twice the channels, with the dense batch norm (a 48-channel net without it collapsed), or
    # a third convolution.
    "paper_cnn_wide": functools.partial(paper_cnn.make_model, filters=32, dense_batchnorm=True,
                                        name="paper_cnn_wide"),
    "paper_cnn_deep": functools.partial(paper_cnn.make_model, third_conv=True, name="paper_cnn_deep"),
    "paper_cnn_where": where_cnn.make_model,
    "resnet": resnet.make_model,
}
_TARGETS = {"paper_cnn_where": where_cnn.TARGET}  # models that train on more than the label


def available_models() -> list[str]:
    """Returns the registered model names, sorted."""
    return sorted(_REGISTRY)


def target(name: str) -> str:
    """Returns what model `name` trains on: "label" (0 macro-only, 1 substructure) or "cell"
    (`where_cnn`: the cell of the most massive subhalo, `where_cnn.NONE` for macro-only)."""
    return _TARGETS.get(name, "label")


def build_model(name: str, **kwargs):
    """Returns a fresh, uncompiled `keras.Model` called `name`; kwargs go to its builder.

    Raises ValueError for an unknown name (the message lists the known ones).
    """
    try:
        make = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(available_models())}") from None
    return make(**kwargs)


__all__ = ["INPUT_SHAPE", "NUM_CLASSES", "available_models", "build_model", "target"]
