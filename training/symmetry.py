"""Predictions averaged over the 8 exact symmetries of the square pixel grid (test-time `d4`).

Every network here is trained with `d4` augmentation, so the quarter turns and flips of an image
are equally valid views of one lens, and the class does not depend on which one the network sees.
Its output still does, a little; the mean over the 8 views removes that part
(docs/experiments/test_time_symmetry.md has what it buys).
"""
from __future__ import annotations

import numpy as np

TTA_CHOICES = ("none", "d4")  # lens-evaluate and lens-predict --tta


def d4_orbit(images) -> list[np.ndarray]:
    """The 8 views of `images` (N, H, W, C) as numpy arrays of the same shape: quarter turns
    k = 0 .. 3 of the grid, then of its left-right mirror; the first is `images` itself."""
    images = np.asarray(images)
    mirrored = images[:, :, ::-1]
    return [np.ascontiguousarray(np.rot90(x, k, axes=(1, 2))) for x in (images, mirrored) for k in range(4)]


def averaged(predict, images, tta: str) -> tuple[np.ndarray, np.ndarray]:
    """`predict(images)` -> (probs (N, classes), blind (N,) bool), averaged as `tta` says: "none"
    is `predict` itself, "d4" the mean probabilities over `d4_orbit`, blind where the network is
    blind to all 8 views (then every view gets its one constant output). `predict` is called once,
    on the 8 views stacked (8 N images)."""
    if tta not in TTA_CHOICES:
        raise ValueError(f"--tta {tta!r} is not one of {', '.join(TTA_CHOICES)}")
    if tta == "none":
        return predict(images)
    views = d4_orbit(images)
    probs, blind = predict(np.concatenate(views))
    n = len(views[0])
    return probs.reshape(len(views), n, -1).mean(axis=0), blind.reshape(len(views), n).all(axis=0)
