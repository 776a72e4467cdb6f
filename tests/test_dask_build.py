"""Builds on a Dask cluster: `tfds build` on Beam's DaskRunner against a real `dask scheduler` and
two `dask worker` processes on 127.0.0.1 (`lens_tfds.dask_runner`, docs/BENCHMARKS.md "Builds on Dask")."""
import pathlib
import subprocess
import sys
import time

import apache_beam as beam
import numpy as np
import pytest
from apache_beam.options.pipeline_options import PipelineOptions, StandardOptions

import lens_tfds  # noqa: F401  (registers the builder)
import tensorflow_datasets as tfds
from lens_tfds import dask_runner

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from dask_build import Cluster  # noqa: E402  (the cluster benchmarks/dask_build.py builds on)

CONFIG = "nsub_p01"
SPLITS = ("train", "validation", "test")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    # The workers import this module by name, for the functions of the small pipelines below, and
    # dask_build, for the function that counts the examples they made.
    c = Cluster(tmp_path_factory.mktemp("dask"), 2, pythonpath=[REPO / "tests", REPO / "benchmarks"])
    try:
        yield c
    finally:
        c.close()


def build_cmd(data_dir, n, *extra):
    return ["tfds", "build", "lens_tfds/substructure", "--config", CONFIG, "--data_dir", str(data_dir),
            f"--max_examples_per_split={n}", *extra]


def on_dask(address):
    return f"--beam_pipeline_options=runner=DaskRunner,dask_client_address={address}"


def build(data_dir, n, *extra):
    r = subprocess.run(build_cmd(data_dir, n, *extra), capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]


def decoded(data_dir):
    """{(split, seed): example}, and {split: [seeds in file order]}."""
    out, order = {}, {}
    for split in SPLITS:
        ds = tfds.as_numpy(tfds.load(f"substructure/{CONFIG}", data_dir=str(data_dir), split=split))
        order[split] = []
        for ex in ds:
            out[(split, int(ex["seed"]))] = ex
            order[split].append(int(ex["seed"]))
    return out, order


def leaves(example, prefix=""):
    for key, value in sorted(example.items()):
        if isinstance(value, dict):
            yield from leaves(value, f"{prefix}{key}/")
        else:
            yield prefix + key, value


def assert_identical(a, b):
    (ex_a, order_a), (ex_b, order_b) = a, b
    assert order_a == order_b  # the same seeds in the same order, split by split
    for key in ex_a:
        la, lb = dict(leaves(ex_a[key])), dict(leaves(ex_b[key]))
        assert sorted(la) == sorted(lb)
        for name in la:  # image, label, m_high, seed, subhalos/mass, ...: every array, bit for bit
            np.testing.assert_array_equal(la[name], lb[name], err_msg=f"{key} {name}")


def assert_not_loadable(data_dir):
    with pytest.raises(AssertionError, match="Dataset substructure: could not find data in"):
        tfds.load(f"substructure/{CONFIG}", data_dir=str(data_dir), split="train", download=False)


@pytest.mark.slow  # starts a Dask cluster
def test_dask_build_gives_the_examples_of_a_build_without_beam(cluster, tmp_path):
    n = 8
    before = cluster.made()
    build(tmp_path / "dask", n, on_dask(cluster.address))
    # Each example made once over the cluster: Beam's DaskRunner alone makes them again for every
    # side input of TFDS's writer (lens_tfds.dask_runner).
    assert cluster.made() - before == 3 * n
    build(tmp_path / "plain", n)
    dask_build, plain = decoded(tmp_path / "dask"), decoded(tmp_path / "plain")
    assert len(plain[0]) == 3 * n
    assert_identical(dask_build, plain)


@pytest.mark.slow  # starts a Dask cluster
def test_beams_dask_runner_runs_one_branch_and_ours_runs_all(cluster, tmp_path):
    """The reproduction in docs/BENCHMARKS.md: two independent branches, each touching files."""

    def branches(p, folder):
        for name in ("a", "b"):
            (p | f"Create {name}" >> beam.Create([1, 2])
             | f"Touch {name}" >> beam.Map(_touch, folder=folder, name=name))

    def run(runner, folder):
        return sorted(run_on_cluster(cluster, runner, folder, branches))

    assert run(dask_runner.BEAM_DASK_RUNNER, tmp_path / "beams") == ["b-1", "b-2"]
    assert run(dask_runner.QUALIFIED_NAME, tmp_path / "ours") == ["a-1", "a-2", "b-1", "b-2"]


@pytest.mark.slow  # starts a Dask cluster
def test_a_side_input_does_not_compute_its_source_again(cluster, tmp_path):
    def side_input(p, folder):
        made = p | beam.Create(range(300)) | "Make" >> beam.Map(_touch, folder=folder, name="made")
        total = beam.pvalue.AsSingleton(made | beam.CombineGlobally(_total))
        _ = (made | "Use" >> beam.Map(_plus, total=total)
             | "Count uses" >> beam.Map(_touch, folder=folder, name="used"))

    def run(runner, folder):
        names = run_on_cluster(cluster, runner, folder, side_input)
        return sum(n.startswith("made") for n in names), sum(n.startswith("used") for n in names)

    assert run(dask_runner.BEAM_DASK_RUNNER, tmp_path / "beams")[0] > 300  # once more for the side input
    assert run(dask_runner.QUALIFIED_NAME, tmp_path / "ours") == (300, 300)


@pytest.mark.slow  # starts a Dask cluster
def test_a_bag_read_by_several_transforms_is_freed_once_they_are_done(cluster, tmp_path):
    """40 MB of elements read by two transforms and a side input, as TFDS's serialized examples: once
    the pipeline is done, the cluster holds only what the side input made (bytes, not elements)."""
    options = PipelineOptions([f"--runner={dask_runner.QUALIFIED_NAME}", f"--dask_client_address={cluster.address}"])
    with beam.Pipeline(options=options) as p:
        made = p | beam.Create(range(40)) | "Make" >> beam.Map(_megabyte)
        largest = beam.pvalue.AsSingleton(made | beam.Map(len) | beam.CombineGlobally(max))
        _ = made | "Check" >> beam.Map(_at_most, largest=largest)
        _ = made | "Count" >> beam.combiners.Count.Globally()
    try:
        held = cluster.client.run_on_scheduler(_bytes_in_memory)
    finally:
        p.result.client.close()
    assert 0 < held < 2 ** 20, held  # the side input's few bytes; 40 MB if the client held `made`


@pytest.mark.slow  # starts a Dask cluster
def test_bags_have_partitions_per_worker_thread_unless_the_options_say(cluster, tmp_path):
    """Each partition is one bundle: 3,000 elements on two one-thread workers are 8 bundles on ours
    (24 on Beam's, 128 elements each), and `dask_npartitions` is kept."""

    def bundles(runner, folder, *extra):
        folder.mkdir()
        options = PipelineOptions([f"--runner={runner}", f"--dask_client_address={cluster.address}", *extra])
        with beam.Pipeline(options=options) as p:
            _ = p | beam.Create(range(3000)) | beam.ParDo(_TouchPerBundle(str(folder)))
        p.result.client.close()
        return len(list(folder.iterdir()))

    assert bundles(dask_runner.BEAM_DASK_RUNNER, tmp_path / "beams") == 24
    assert bundles(dask_runner.QUALIFIED_NAME, tmp_path / "ours") == 2 * dask_runner.PARTITIONS_PER_THREAD
    assert bundles(dask_runner.QUALIFIED_NAME, tmp_path / "asked", "--dask_npartitions=3") == 3


class _TouchPerBundle(beam.DoFn):
    """Leaves one file per bundle (a random name: bundles run at once on both workers)."""

    def __init__(self, folder):
        self.folder = folder

    def start_bundle(self):
        import uuid

        (pathlib.Path(self.folder) / uuid.uuid4().hex).write_text("")

    def process(self, x):
        yield x


def _megabyte(x):
    return bytes([x]) * 2 ** 20


def _at_most(x, largest):
    assert len(x) <= largest
    return len(x)


def _bytes_in_memory(dask_scheduler):
    return sum(ts.nbytes for ts in dask_scheduler.tasks.values() if ts.state == "memory")


def run_on_cluster(cluster, runner, folder, pipeline):
    """Runs on the cluster, with this Beam runner, what `pipeline(p, folder)` adds to a pipeline `p`;
    returns the names of the files it left in `folder` (made new)."""
    folder.mkdir()
    options = PipelineOptions([f"--runner={runner}", f"--dask_client_address={cluster.address}"])
    with beam.Pipeline(options=options) as p:
        pipeline(p, str(folder))
    p.result.client.close()  # the client DaskRunner made for this pipeline
    return [f.name for f in folder.iterdir()]


def _touch(x, folder, name):
    """Leaves one file per call (a new one each time: calls are counted, not elements)."""
    path = pathlib.Path(folder) / f"{name}-{x}"
    while path.exists():
        path = path.with_name(path.name + "+")
    path.write_text("")
    return x


def _total(values):
    return sum(values)


def _plus(x, total):
    return x + total


def test_the_runner_is_swapped_only_for_dask_and_restored():
    def seen(options, runner=None):
        config = tfds.download.DownloadConfig(beam_options=options, beam_runner=runner)
        with dask_runner.every_branch_computed(config):
            inside = (config.beam_options.view_as(StandardOptions).runner if config.beam_options else None,
                      type(config.beam_runner).__module__ if config.beam_runner else None)
        after = config.beam_options.view_as(StandardOptions).runner if config.beam_options else None
        return inside, after, config.beam_runner is runner

    for name in ("DaskRunner", "dask", dask_runner.BEAM_DASK_RUNNER):
        assert seen(PipelineOptions(runner=name)) == ((dask_runner.QUALIFIED_NAME, None), name, True)
    for name in ("FnApiRunner", "DirectRunner", dask_runner.QUALIFIED_NAME):
        assert seen(PipelineOptions(runner=name)) == ((name, None), name, True)
    assert seen(None) == ((None, None), None, True)
    from apache_beam.runners.dask.dask_runner import DaskRunner
    assert seen(None, DaskRunner()) == ((None, "lens_tfds.dask_runner"), None, True)
    ours = dask_runner.DaskRunner()
    assert isinstance(ours, DaskRunner) and type(ours).__module__ == "lens_tfds.dask_runner"


@pytest.mark.slow  # starts a Dask cluster
def test_a_worker_killed_mid_build_the_build_completes_with_the_same_examples(cluster, tmp_path):
    """What happens, measured: the scheduler runs the dead worker's tasks again on the other one,
    and makes again the partitions it held; the build completes and holds the examples of a build
    without Beam. (Had it lost them, `check_split_sizes` would fail the build and keep nothing.)"""
    n = 400
    before = cluster.made_by_worker()
    log = open(tmp_path / "build.log", "w")
    proc = subprocess.Popen(build_cmd(tmp_path / "dask", n, on_dask(cluster.address)), stdout=log,
                            stderr=subprocess.STDOUT, cwd=REPO)
    at_kill = None
    deadline = time.time() + 300
    try:
        while proc.poll() is None and time.time() < deadline:
            made = {g: k - before.get(g, 0) for g, k in cluster.made_by_worker().items()}
            if at_kill is None and sum(made.values()) >= 3 * n // 4:  # a quarter made: simulating
                at_kill = made
                victim = max(made, key=made.get)
                cluster.kill(next(w for w in cluster.workers if w.pid == victim))
            time.sleep(0.1)
        rc = proc.wait(timeout=max(1, deadline - time.time()))
        after = cluster.made_by_worker()
    finally:
        if proc.poll() is None:
            proc.kill()
        cluster.replace_dead()
    assert rc == 0, (tmp_path / "build.log").read_text()[-3000:]
    assert at_kill is not None and sum(at_kill.values()) < 3 * n, "the build ended before a worker was killed"
    survivor = next(g for g in at_kill if g != victim)
    # More examples made than the build holds: the dead worker's share was made again.
    assert after[survivor] - before.get(survivor, 0) + at_kill[victim] > 3 * n
    build(tmp_path / "plain", n)
    assert_identical(decoded(tmp_path / "dask"), decoded(tmp_path / "plain"))
