"""Does Beam's local runner deliver every element? With and without `lens_tfds.local_runner`.

A pure-Beam pipeline shaped like TFDS's default writer: N elements of SIZE random bytes, a
count and a largest key as side inputs, a stage that reads the materialised elements with
those side inputs (TFDS's AssignShard), and a count of what reached it. Prints, per run, the
elements made and the elements the side-input stage saw.

    python benchmarks/beam_transfer.py [--n 80000] [--size 30000] [--workers 2] [--runs 3]
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import tempfile
import time

import apache_beam as beam
from apache_beam.options.pipeline_options import PipelineOptions

from lens_tfds import local_runner


def make(i: int, size: int) -> tuple[int, bytes]:
    key = int.from_bytes(hashlib.blake2b(str(i).encode(), digest_size=8).digest(), "big") >> 1  # int64
    return key, os.urandom(size)


def assign(keyed: tuple[int, bytes], largest: list[int], n_shards: int) -> tuple[int, int]:
    return keyed[0] * n_shards // (largest[0] + 1), keyed[0]


def save(count: int, path: str) -> None:
    with open(path, "w") as f:
        f.write(str(count))


def run(n: int, size: int, workers: int) -> tuple[int, int, float]:
    """Returns (elements made, elements the side-input stage saw, seconds)."""
    options = PipelineOptions(runner="FnApiRunner", direct_running_mode="multi_processing",
                              direct_num_workers=workers)
    with tempfile.TemporaryDirectory() as tmp:
        made, seen = os.path.join(tmp, "made"), os.path.join(tmp, "seen")
        start = time.perf_counter()
        with beam.Pipeline(options=options) as p:
            elements = p | beam.Create(range(n)) | beam.Reshuffle() | beam.Map(make, size=size)
            largest = elements | beam.Keys() | beam.combiners.Top.Largest(1)
            count = elements | "Count made" >> beam.combiners.Count.Globally()
            count | "Save made" >> beam.Map(save, path=made)
            (elements
             | beam.Map(assign, largest=beam.pvalue.AsSingleton(largest), n_shards=16)
             | "Count seen" >> beam.combiners.Count.Globally()
             | "Save seen" >> beam.Map(save, path=seen))
        seconds = time.perf_counter() - start
        return int(open(made).read()), int(open(seen).read()), seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=80000, help="elements (default 80000, a full training split)")
    parser.add_argument("--size", type=int, default=30000, help="bytes per element (default 30000)")
    parser.add_argument("--workers", type=int, default=2, help="direct_num_workers (default 2)")
    parser.add_argument("--runs", type=int, default=3, help="runs per setting (default 3)")
    args = parser.parse_args()
    print(f"apache-beam {beam.__version__}; {args.n} elements of {args.size} bytes, {args.workers} workers")
    for name, context in (("Beam as installed", contextlib.nullcontext),
                          ("size_flushed_data_plane", local_runner.size_flushed_data_plane)):
        for _ in range(args.runs):
            with context():
                made, seen, seconds = run(args.n, args.size, args.workers)
            print(f"{name:24s} made {made:7d}  seen by the side-input stage {seen:7d}  "
                  f"lost {made - seen:6d}  ({seconds:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
