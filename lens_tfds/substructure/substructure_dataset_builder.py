"""The `substructure` dataset: strong-lens images with and without dark-matter subhalos.

A thin TFDS builder: it maps (config, split, index) to `lens_tfds.generate_example` and nothing
more. All physics lives in `lens_tfds`; see the dataset card (README.md beside this file).
"""
from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import tensorflow_datasets as tfds

from lens_tfds import config as config_lib
from lens_tfds import dask_runner
from lens_tfds import example as example_lib
from lens_tfds import local_runner

_FLOATS = lambda names: tfds.features.FeaturesDict({n: np.float32 for n in names})  # noqa: E731
_CATALOG = lambda names: tfds.features.FeaturesDict(  # noqa: E731
    {n: tfds.features.Tensor(shape=(None,), dtype=np.float32) for n in names})


@dataclasses.dataclass
class SubstructureConfig(tfds.core.BuilderConfig):
    """A builder config wrapping one `lens_tfds.config.VariantConfig`."""

    variant: config_lib.VariantConfig | None = None


def check_split_sizes(sizes: dict[str, int], max_examples: int | None, written: dict[str, int]) -> None:
    """Raise RuntimeError naming every split whose written count is not the one asked for.

    Why: TFDS does not compare the count with what the builder generates, and a runner can
    lose examples without an error (Beam's local runner did, see `lens_tfds.local_runner`).
    """
    wrong = [f"{split}: {written.get(split, 0)} written, {min(n, max_examples or n)} asked for"
             for split, n in sizes.items() if written.get(split, 0) != min(n, max_examples or n)]
    if wrong:
        raise RuntimeError("incomplete build, nothing was kept (" + "; ".join(wrong) + "). The runner lost "
                           "examples on the way to the files: build again, or build without Beam (one "
                           "process per config)")


class Builder(tfds.core.GeneratorBasedBuilder):
    """Simulated strong-lens images, macro-only (label 0) and with subhalos (label 1)."""

    VERSION = tfds.core.Version("3.0.0")
    # One or two lines per version; the dataset card's "Versions" gives each in full.
    RELEASE_NOTES = {
        "1.0.0": "First release: the 12 variants of Diaz Rivero & Dvorkin (2019).",
        "1.1.0": "Adaptive supersampling (2 -> 4 -> 8 rays per pixel side where an error estimate asks); "
                 "subhalos below 1e8 M_sun through an interpolated field.",
        "1.2.0": "Compiled ray tracing; one ray per pixel first, refined where the midpoint-rule error "
                 "estimate asks; the macro-only Einstein radius in closed form.",
        "1.3.0": "Refined rays take the smooth deflection from a cubic Taylor model; one light-subhalo "
                 "field for the rays, the sheet and the effective Einstein radius.",
        "1.4.0": "The image stored as raw float32 bytes; NFW sums from a table of G(u); refinement "
                 "tolerances in units of the arcs' mean signal.",
        "1.5.0": "Looser refinement tolerances (38% fewer refined rays); the light-subhalo field on nodes "
                 "every 5 pixels. Macro models, sources and subhalo catalogs differ from 1.4.0's.",
        "2.0.0": "Source clumps at amp 1 per pixel, the paper's unit (250 times brighter); the extra "
                 "config nsub_p01_dim keeps 1.5.0's brightness.",
        "3.0.0": "sigma = p x the mean over the whole annulus theta_E +- 0.35\"; subhalo masses and source "
                 "radii in lenstronomy's 2019 conventions; the light-subhalo field on nodes every 2 pixels.",
    }
    BUILDER_CONFIGS = [
        SubstructureConfig(name=v.name, variant=v, description=(
            f"population={v.population}, p={v.p:g} (sigma over the {v.sigma_region}), correlation length="
            f"{v.correlation_length:g} arcsec, source amp {v.source_amp:g} per {v.source_amp_unit}, NFW "
            f"{v.nfw_convention}, R_sersic {'semi-major' if v.sersic_major_axis else 'product-average'}"))
        for v in config_lib.CONFIGS.values()
    ]

    def _info(self) -> tfds.core.DatasetInfo:
        n = self.builder_config.variant.num_pixels
        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict({
                # As raw bytes, which build faster than a float list (docs/BENCHMARKS.md); it
                # decodes to the same float32 tensor.
                "image": tfds.features.Tensor(shape=(n, n, 1), dtype=np.float32,
                                              encoding=tfds.features.Encoding.BYTES),
                "label": tfds.features.ClassLabel(names=["macro_only", "substructure"]),
                "m_high": np.float32,
                "n_sub": np.int32,
                "f_sub": np.float32,
                "x_high": np.float32,
                "y_high": np.float32,
                "lens": _FLOATS(example_lib.LENS_KEYS),
                "subhalos": _CATALOG(example_lib.SUBHALO_KEYS),
                "source": _CATALOG(example_lib.SOURCE_KEYS),
                "noise": _FLOATS(example_lib.NOISE_KEYS),
                "seed": np.int64,
                "delta_chi2": np.float32,
                "rejections": tfds.features.FeaturesDict({k: np.int32 for k in example_lib.REJECTION_KEYS}),
            }),
            supervised_keys=("image", "label"),
            homepage="https://arxiv.org/abs/1910.00015",
        )

    def _download_and_prepare(self, dl_manager, download_config):
        # TFDS caps generator splits itself but not Beam ones, and picks Beam only from what
        # `_generate_examples` returns: remember both so the two paths give the same examples.
        self._use_beam = bool(download_config.beam_options or download_config.beam_runner)
        self._max_examples = download_config.max_examples_per_split
        with local_runner.size_flushed_data_plane() if self._use_beam else contextlib.nullcontext(), \
                dask_runner.every_branch_computed(download_config):  # a no-op off DaskRunner
            result = super()._download_and_prepare(dl_manager, download_config)
        # Before TFDS marks the build complete: a short split fails the build instead.
        check_split_sizes(self.builder_config.variant.split_sizes, self._max_examples,
                          {name: info.num_examples for name, info in self.info.splits.items()})
        return result

    def _split_generators(self, dl_manager):
        sizes = self.builder_config.variant.split_sizes
        return {split: self._generate_examples(split, n) for split, n in sizes.items()}

    def _generate_examples(self, split: str, num_examples: int):
        variant = self.builder_config.variant
        if getattr(self, "_use_beam", False):
            beam = tfds.core.lazy_imports.apache_beam
            n = min(num_examples, self._max_examples or num_examples)
            # Reshuffle splits the indices into bundles, so that every worker gets a share.
            return (f"Indices {split}" >> beam.Create(range(n))
                    | f"Spread {split}" >> beam.Reshuffle()
                    | f"Simulate {split}" >> beam.Map(example_lib.keyed_example, config=variant, split=split))
        return (example_lib.keyed_example(i, variant, split) for i in range(num_examples))
