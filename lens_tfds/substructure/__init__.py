"""TFDS `substructure` dataset (see README.md in this folder)."""
