"""Strong-lens images with and without dark-matter subhalos, as the TFDS dataset `substructure`.

Importing this package registers the `substructure` builder with TFDS.
"""
from lens_tfds.config import CONFIGS, VariantConfig, get_config
from lens_tfds.example import generate_example, generate_from_seed, render_noiseless, render_reference

__all__ = ["CONFIGS", "VariantConfig", "get_config", "generate_example", "generate_from_seed",
           "render_noiseless", "render_reference"]


def _register_builder():
    from lens_tfds.substructure import substructure_dataset_builder  # noqa: F401


_register_builder()
