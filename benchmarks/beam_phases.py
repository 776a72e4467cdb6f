"""Where the time of a Beam build goes: start-up, the stages that make the examples, TFDS's writer.

    python benchmarks/beam_phases.py [--config nsub_p01] [--n 10000] [--workers 2]

Builds the config in a temporary folder exactly as `tfds build lens_tfds/substructure --config C
--beam_pipeline_options=runner=FnApiRunner,direct_running_mode=multi_processing,
direct_num_workers=W [--max_examples_per_split N]` does (the builder's `download_and_prepare`
with those Beam options), timing every bundle Beam's local runner executes, and prints one JSON
line of seconds: `total`; `setup`, until the first bundle that makes examples; `generation`, from
there to the end of the last one (the bundles that draw, render and serialize the examples, all
splits one after the other); `writer`, from there to the end (TFDS's default writer: it assigns
every serialized example to a shard with the split's largest key and size as side inputs, groups
the shards and writes them, and each of those stages moves every example through the runner's
own process). A build that fails exits non-zero, as `tfds build` does.
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time

import tensorflow_datasets as tfds
from apache_beam.options.pipeline_options import PipelineOptions
from apache_beam.runners.portability.fn_api_runner import fn_runner

import lens_tfds  # noqa: F401  (registers the builder)


def timed_build(config_name: str, n: int | None, workers: int) -> dict:
    """Build the config through Beam; returns the phases (s) described in the module docstring."""
    bundles = []  # (start, end, stage name), perf_counter seconds
    execute = fn_runner.FnApiRunner._execute_bundle

    def timed(self, context, manager, bundle_input):
        start = time.perf_counter()
        try:
            return execute(self, context, manager, bundle_input)
        finally:
            bundles.append((start, time.perf_counter(), manager.stage.name))

    data_dir = tempfile.mkdtemp()
    options = PipelineOptions(["--runner=FnApiRunner", "--direct_running_mode=multi_processing",
                               f"--direct_num_workers={workers}"])
    fn_runner.FnApiRunner._execute_bundle = timed  # private: this script measures, nothing ships it
    try:
        t0 = time.perf_counter()
        tfds.builder(f"substructure/{config_name}", data_dir=data_dir).download_and_prepare(
            download_config=tfds.download.DownloadConfig(beam_options=options, max_examples_per_split=n))
        end = time.perf_counter()
    finally:
        fn_runner.FnApiRunner._execute_bundle = execute
        shutil.rmtree(data_dir, ignore_errors=True)
    # The builder names its example-making stage "Simulate <split>".
    making = [(a, b) for a, b, name in bundles if "Simulate" in name]
    if not making:
        raise RuntimeError("no bundle of a stage named 'Simulate <split>' ran: the builder's stage names "
                           "changed, or Beam's FnApiRunner no longer runs bundles through _execute_bundle")
    first, last = min(a for a, _ in making), max(b for _, b in making)
    return {"total": end - t0, "setup": first - t0, "generation": last - first, "writer": end - last}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="nsub_p01")
    parser.add_argument("--n", type=int, default=None, help="examples per split (default: the whole config)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    print(json.dumps({k: round(v, 2) for k, v in timed_build(args.config, args.n, args.workers).items()}))


if __name__ == "__main__":
    main()
