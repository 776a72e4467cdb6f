"""training.symmetry: the 8 views of an image, as training's d4 augmentation makes them, and
outputs averaged over them."""
import math

import numpy as np
import pytest

from training import symmetry
from training.data import rotate


def test_the_orbit_is_the_eight_transforms_that_training_draws_from():
    images = np.random.default_rng(0).normal(size=(3, 79, 79, 1)).astype(np.float32)
    views = symmetry.d4_orbit(images)
    assert len(views) == 8 and np.array_equal(views[0], images)
    for flip in (False, True):
        for turns in range(4):
            drawn = rotate(images, np.full(3, turns * math.pi / 2), "nearest", np.full(3, flip)).numpy()
            np.testing.assert_array_equal(drawn, views[4 * flip + turns])
    # 8 different images: none of the symmetries is the identity on a random image.
    assert len({v.tobytes() for v in views}) == 8


def test_averaged_probabilities_are_the_mean_over_the_views_and_blind_only_if_blind_to_all():
    # p = the top-left pixel: over the 8 views it visits each corner twice.
    images = np.zeros((2, 5, 5, 1))
    images[0, 0, 0], images[0, 0, -1], images[0, -1, 0], images[0, -1, -1] = 0.1, 0.2, 0.3, 0.6
    images[1, 0, 0] = 1.0

    def predict(x):
        p = x[:, 0, 0, 0]
        return np.stack([1 - p, p], axis=1), p == 0  # "blind" where the pixel is dark

    probs, blind = symmetry.averaged(predict, images, "d4")
    np.testing.assert_allclose(probs[:, 1], [0.3, 0.25])
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    assert blind.tolist() == [False, False]  # image 1 is dark in the top-left of 6 views only
    probs, blind = symmetry.averaged(predict, images, "none")
    assert probs[:, 1].tolist() == [0.1, 1.0] and blind.tolist() == [False, False]
    _, blind = symmetry.averaged(predict, np.zeros((1, 5, 5, 1)), "d4")
    assert blind.tolist() == [True]
    with pytest.raises(ValueError, match="--tta 'd8' is not one of none, d4"):
        symmetry.averaged(predict, images, "d8")
