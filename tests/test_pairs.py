"""benchmarks/pairs.py: the substructure seeds under a cut, and the builder's image for each."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import pairs  # noqa: E402

from lens_tfds.config import get_config  # noqa: E402
from lens_tfds.example import generate_from_seed, m_high_from_seed  # noqa: E402


def test_the_cut_keeps_the_first_odd_seeds_at_or_above_it():
    config = get_config("nsub_p01")
    every = pairs.substructure_seeds("nsub_p01", 10)
    assert every == [pairs.FIRST_SEED + 2 * k + 1 for k in range(10)]
    kept = pairs.substructure_seeds("nsub_p01", 5, 1e9)
    assert len(kept) == 5 and all(s % 2 == 1 for s in kept)
    assert all(m_high_from_seed(config, s) >= 1e9 for s in kept)
    skipped = [s for s in range(pairs.FIRST_SEED + 1, kept[-1], 2) if s not in kept]
    assert skipped and all(m_high_from_seed(config, s) < 1e9 for s in skipped)


def test_the_substructure_image_is_the_builders_and_its_twin_differs():
    seed = pairs.substructure_seeds("nsub_p01", 1, 1e10)[0]
    image, twin = pairs.substructure_and_twin("nsub_p01", seed)
    np.testing.assert_array_equal(image, generate_from_seed(get_config("nsub_p01"), seed)["image"][..., 0])
    assert twin.shape == image.shape and not np.array_equal(twin, image)
