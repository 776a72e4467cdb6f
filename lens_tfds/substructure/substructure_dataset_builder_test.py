"""The substructure builder through TFDS's own test harness, on a tiny variant."""
import dataclasses
import tempfile

import pytest
import tensorflow_datasets as tfds

from lens_tfds.config import CONFIGS
from lens_tfds.substructure import substructure_dataset_builder as builder_lib

pytestmark = pytest.mark.slow  # builds the variant

TINY = dataclasses.replace(CONFIGS["single_p01"], num_examples=20)  # 16 / 2 / 2


class SubstructureTest(tfds.testing.DatasetBuilderTestCase):
    """Generates, encodes and reads back every feature of a 20-image variant."""

    DATASET_CLASS = builder_lib.Builder
    BUILDER_CONFIG_NAMES_TO_TEST = [builder_lib.SubstructureConfig(name="tiny_single_p01", variant=TINY)]
    SPLITS = {"train": 16, "validation": 2, "test": 2}
    EXAMPLE_DIR = tempfile.mkdtemp()  # nothing is downloaded: the images are simulated
    SKIP_CHECKSUMS = True


if __name__ == "__main__":
    tfds.testing.test_main()
