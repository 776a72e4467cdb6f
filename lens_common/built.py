"""Whether a `substructure` config is built in a TFDS data_dir, read from its prepared files.

`check_built` reads the builder from the prepared files (`dataset_info.json`), so the simulator
(`lens_tfds`, slow to import, and its registration of the builder with TFDS) is not needed: the
training tools call it before every read, and `lens-plots appendix` before reading a built config.
TensorFlow's gfile reads the folders, so a data_dir may be gs:// too.
"""
from __future__ import annotations

import os

import tensorflow as tf
import tensorflow_datasets as tfds

DATASET = "substructure"


class DataError(ValueError):
    """A dataset that cannot be used: unknown config, missing data_dir, never built."""


def built_configs(data_dir: str) -> list[str]:
    """Returns the names of the configs with a prepared version in data_dir."""
    root = os.path.join(data_dir, DATASET)
    if not tf.io.gfile.isdir(root):
        return []
    return sorted(c for c in tf.io.gfile.listdir(root)
                  if tf.io.gfile.glob(os.path.join(root, c.rstrip("/"), "*", "dataset_info.json")))


def known_configs() -> list[str]:
    """Returns the config names the simulator defines (lens_tfds.CONFIGS), or [] without it.

    Only error paths call this: importing the simulator takes seconds, and training needs none.
    """
    try:
        from lens_tfds.config import CONFIGS
    except ImportError:
        return []
    return list(CONFIGS)


def check_built(config_name: str, data_dir: str | None) -> tfds.core.DatasetBuilder:
    """Returns the TFDS builder of a prepared `substructure/config_name` in data_dir (None: TFDS's
    default folder).

    The builder is read from the prepared files, so `lens_tfds` (the simulator, slow to import)
    is not needed to train. Raises DataError with a message that says how to build it.
    """
    if data_dir is None:
        data_dir = tfds.core.constants.DATA_DIR  # TFDS's own default ($TFDS_DATA_DIR)
    if not tf.io.gfile.isdir(data_dir):
        raise DataError(f"data_dir {data_dir!r} does not exist")
    try:
        builder = tfds.builder(f"{DATASET}/{config_name}", data_dir=data_dir)
        prepared = builder.is_prepared()
    except (tfds.core.registered.DatasetNotFoundError, ValueError, FileNotFoundError):
        prepared = False
    if not prepared:
        known = known_configs()
        if known and config_name not in known:
            raise DataError(f"unknown config {config_name!r}; the configs are: {', '.join(known)}")
        built = built_configs(data_dir)
        raise DataError(
            f"config {config_name!r} is not built in {data_dir!r} (built there: "
            f"{', '.join(built) if built else 'none'}); build it with: "
            f"tfds build lens_tfds/substructure --config {config_name} --data_dir {data_dir}")
    return builder
