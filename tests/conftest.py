"""Shared fixtures: tiny built datasets in temporary folders."""
import pytest
import tensorflow_datasets as tfds

TINY_CONFIG = "single_p01"
TINY_EXAMPLES = 16  # per split


@pytest.fixture(scope="session")
def tiny_data_dir(tmp_path_factory):
    """A TFDS data_dir holding `substructure/single_p01` built with 16 examples in each split."""
    import lens_tfds  # noqa: F401  registers the builder

    root = str(tmp_path_factory.mktemp("tfds"))
    tfds.builder(f"substructure/{TINY_CONFIG}", data_dir=root).download_and_prepare(
        download_config=tfds.download.DownloadConfig(max_examples_per_split=TINY_EXAMPLES))
    return root

# Fixtures that build a dataset: a test that needs one belongs to the slow tier.
BUILDING_FIXTURES = {"tiny_data_dir", "data_dir"}


def pytest_collection_modifyitems(config, items):
    """Marks `slow` every test that needs a built dataset (pytest -m "not slow" skips them)."""
    for item in items:
        if BUILDING_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
