"""Beam's DaskRunner made fit for TFDS builds on a Dask cluster: every branch computed, once.

Beam's DaskRunner (`apache_beam.runners.dask`, a partial runner) turns the pipeline into Dask bags
and hands Dask the bag of the last transform it visited. Two things follow for a TFDS build:

1. Only one branch runs. TFDS's pipeline has one writer per split, each ending in a split-info file
   that nothing reads; with the last of them computed alone, `tfds build` fails on a missing
   `substructure-train.split_info.json`.
2. Every side input is computed again from the pipeline's start, in a nested Dask computation for
   each bundle that reads it. TFDS's writer reads four (the largest key, the total size, the number
   of shards, the non-empty shards), and the examples were simulated 7 times over in a build of 8
   per split (168 made for 24 written); at full size, once more per bundle.

This module's `DaskRunner` is Beam's with its bag visitor wrapped: before the visit it counts the
transforms that read each PCollection; a bag that is read as a side input or by more than one
transform is persisted on the cluster as soon as it is made (so it is computed once, and what
reads it reads the stored partitions); and the bag it leaves last depends on every bag that no
transform reads (the leaves), without bringing their elements back to the client. Only the side
inputs (small aggregates in a TFDS build) are held by the client to the end; a bag read by several
transforms as their main input is freed by the scheduler once they are done (TFDS's serialized
examples and its shards grouped by key: held to the end, they were two copies of the split).
Unless the pipeline options set `dask_npartitions` or `dask_partition_size`, every bag has
PARTITIONS_PER_THREAD partitions per worker thread of the cluster, so the number of tasks grows
with the cluster, not with the dataset.

Beam 2.78 does not resolve `runner=DaskRunner` either (the name is missing from
`StandardOptions.KNOWN_RUNNER_NAMES`): the builder runs its pipelines inside
`every_branch_computed`, which puts this module's runner in place of Beam's, by whichever name it
was asked for. docs/BENCHMARKS.md, "Builds on Dask", has the reproductions. This module imports
neither Beam nor Dask until the runner is needed; the runner needs the `dask` extra.
"""
from __future__ import annotations

import collections
import contextlib
import functools
from collections.abc import Iterator

BEAM_DASK_RUNNER = "apache_beam.runners.dask.dask_runner.DaskRunner"
# `--runner` values that mean Beam's DaskRunner (compared in lower case).
RUNNER_NAMES = {"dask", "daskrunner", BEAM_DASK_RUNNER.lower()}
QUALIFIED_NAME = f"{__name__}.DaskRunner"
_SIDE = 2  # a side input counts as two readers: its bag is persisted whoever else reads it
# Bag partitions per worker thread when neither `dask_npartitions` nor `dask_partition_size` is
# given. Beam's default, 128 elements each, gave a full-size split 625 partitions, and each of
# TFDS's GroupByKeys a tasks shuffle of tens of thousands of tasks, whose specs filled the workers'
# memory (docs/BENCHMARKS.md, "Full size").
PARTITIONS_PER_THREAD = 4


def _nothing(partition) -> list:
    return []


def readers(root) -> tuple[collections.Counter, set]:
    """({id(PCollection): how many primitive transforms under `root` read it} (a side input: 2),
    {id(PCollection) read as a side input})."""
    counts: collections.Counter = collections.Counter()
    sides = set()
    stack = [root]
    while stack:
        node = stack.pop()
        if node.parts:
            stack.extend(node.parts)
            continue
        counts.update(id(v) for v in node.inputs)
        for side in node.side_inputs:
            counts[id(side.pvalue)] += _SIDE
            sides.add(id(side.pvalue))
    return counts, sides


@functools.cache
def _runner_class():
    try:
        from apache_beam.runners.dask import dask_runner as beam_dask
    except ImportError as e:
        raise ImportError("Beam's DaskRunner needs Dask: pip install -e \".[dask]\"") from e
    from apache_beam.pipeline import PipelineVisitor
    from dask import bag as db

    class Visitor(PipelineVisitor):
        """Beam's bag visitor, plus: persist the bags read more than once, end on every leaf."""

        def __init__(self, inner: PipelineVisitor, persisted: list):
            self.inner = inner
            self.bags = inner.bags  # what DaskRunner.run_pipeline reads after the visit
            self.readers: collections.Counter = collections.Counter()
            self.sides: set = set()
            self.persisted = persisted

        def enter_composite_transform(self, transform_node) -> None:
            if transform_node.parent is None:  # the pipeline's root: entered first
                self.readers, self.sides = readers(transform_node)
            self.inner.enter_composite_transform(transform_node)

        def leave_composite_transform(self, transform_node) -> None:
            self.inner.leave_composite_transform(transform_node)
            if transform_node.parent is not None:  # not the root: not done yet
                return
            leaves = [bag for node, bag in self.bags.items() if isinstance(bag, db.Bag)
                      and not any(self.readers[id(out)] for out in node.outputs.values())]
            if len(leaves) > 1:
                self.bags[Visitor] = db.concat([leaf.map_partitions(_nothing) for leaf in leaves])

        def visit_transform(self, transform_node) -> None:
            self.inner.visit_transform(transform_node)
            bag = self.bags.get(transform_node)
            if isinstance(bag, db.Bag) and max(
                    (self.readers[id(out)] for out in transform_node.outputs.values()), default=0) > 1:
                from distributed import get_client  # the client that DaskRunner.run_pipeline made

                self.bags[transform_node] = get_client().persist(bag)
                if any(id(out) in self.sides for out in transform_node.outputs.values()):
                    self.persisted.append(self.bags[transform_node])

    class DaskRunner(beam_dask.DaskRunner):
        """Beam's DaskRunner: computes every leaf, and each bag read more than once only once."""

        def to_dask_bag_visitor(self, bag_kwargs=None, lazy_side_inputs: bool = False) -> PipelineVisitor:
            if not bag_kwargs:  # neither dask_npartitions nor dask_partition_size
                from distributed import get_client

                threads = sum(get_client().nthreads().values())
                bag_kwargs = {"npartitions": PARTITIONS_PER_THREAD * max(threads, 1)}
            inner = beam_dask.DaskRunner.to_dask_bag_visitor(bag_kwargs, lazy_side_inputs)
            return Visitor(inner, self._persisted)

        def run_pipeline(self, pipeline, options):
            self._persisted = []
            result = super().run_pipeline(pipeline, options)
            # A persisted bag lives on the cluster while the client holds it or a task still needs it.
            # Side inputs are reached from inside tasks (not as graph dependencies): hold them while
            # the result lives.
            result.persisted, self._persisted = self._persisted, []
            return result

    DaskRunner.__module__ = __name__
    return DaskRunner


def __getattr__(name: str):
    # `lens_tfds.dask_runner.DaskRunner`, the name that Beam's `--runner` resolves, made on first use.
    if name == "DaskRunner":
        return _runner_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _is_beams(runner) -> bool:
    return f"{type(runner).__module__}.{type(runner).__qualname__}" == BEAM_DASK_RUNNER


@contextlib.contextmanager
def every_branch_computed(download_config) -> Iterator[None]:
    """Within this context, a TFDS build asked to run on Beam's DaskRunner (`runner=DaskRunner`,
    `runner=Dask`, its qualified name, or a `beam_runner` object of that class) runs on this
    module's instead. Other runners are not affected. Restores `download_config` on exit.
    """
    options, runner = download_config.beam_options, download_config.beam_runner
    standard = None
    if runner is None and options is not None:
        from apache_beam.options.pipeline_options import StandardOptions

        standard = options.view_as(StandardOptions)
        if not (isinstance(standard.runner, str) and standard.runner.lower() in RUNNER_NAMES):
            standard = None
    if standard is None and not (runner is not None and _is_beams(runner)):
        yield
        return
    saved = standard.runner if standard is not None else None
    if standard is not None:
        _runner_class()  # a missing `dask` extra is an error here rather than Beam's AttributeError
        standard.runner = QUALIFIED_NAME
    else:
        download_config.beam_runner = _runner_class()()
    try:
        yield
    finally:
        if standard is not None:
            standard.runner = saved
        download_config.beam_runner = runner
