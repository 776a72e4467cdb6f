"""What the simulator's tools (`lens_tfds`) and the training tools (`training`) share.

- `lens_common.cli`: the tools' exit codes, the usage error and the one-line failure on stderr;
- `lens_common.built`: whether a `substructure` config is built in a data_dir (`check_built`),
  read from the prepared files, and `DataError`.

A package of its own, below both, because importing any module inside `lens_tfds` runs
`lens_tfds/__init__.py`: the simulator (seconds of imports) and the builder's registration with
TFDS, after which `tfds.builder` builds from the code's version instead of reading the prepared
files. The training tools need neither. Nothing here imports `training` or `models`; `built`
imports `lens_tfds.config` only on an error path, to name the configs there are.
"""
