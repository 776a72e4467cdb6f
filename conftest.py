import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def pytest_collection_modifyitems(config, items):
    # tf.test.TestCase.test_session is a deprecated context manager, not a test: pytest would
    # collect it from TFDS's DatasetBuilderTestCase and report it as skipped.
    kept = [item for item in items if item.name != "test_session"]
    if len(kept) != len(items):
        config.hook.pytest_deselected(items=[item for item in items if item.name == "test_session"])
        items[:] = kept
