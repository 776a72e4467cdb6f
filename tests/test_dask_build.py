"""Builds on a Dask cluster: `tfds build` on Beam's DaskRunner against a real `dask scheduler` and
two `dask worker` processes on 127.0.0.1 (`lens_tfds.dask_runner`, docs/BENCHMARKS.md "Builds on Dask")."""
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import apache_beam as beam
import numpy as np
import pytest
from apache_beam.options.pipeline_options import PipelineOptions, StandardOptions
from distributed import Client

import lens_tfds  # noqa: F401  (registers the builder)
import tensorflow_datasets as tfds
from lens_tfds import dask_runner

REPO = pathlib.Path(__file__).resolve().parents[1]
CONFIG = "nsub_p01"
SPLITS = ("train", "validation", "test")


class LocalCluster:
    """A `dask scheduler` and `dask worker` processes on 127.0.0.1, each in its own process group
    (a worker is its nanny and the worker process it starts); the scheduler picks a free port."""

    def __init__(self, folder: pathlib.Path, n_workers: int = 2):
        self.folder, self.procs, self.workers = folder, [], []
        info = folder / "scheduler.json"
        self.procs.append(self._start("scheduler", ["dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                                                    "--no-dashboard", "--scheduler-file", str(info)]))
        deadline = time.time() + 60
        while not info.exists() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(0.2)  # written whole
        self.address = json.loads(info.read_text())["address"]
        for i in range(n_workers):
            worker = self._start(f"worker{i}", self._worker_cmd(f"w{i}"))
            self.procs.append(worker)
            self.workers.append(worker)
        self.client = Client(self.address, timeout=60)
        self.client.wait_for_workers(n_workers, timeout=120)

    def _start(self, name, cmd):
        log = open(self.folder / f"{name}.log", "w")
        # The workers import this module by name, for the functions of the small pipelines below.
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]))
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=self.folder, env=env,
                                start_new_session=True)

    def made(self) -> dict[int, int]:
        """{process group of a live worker: examples its worker process has made so far}; a worker
        that does not answer (just killed, still listed by the scheduler) is left out."""
        return {os.getpgid(pid): n for pid, n in self.client.run(_made_here, on_error="ignore").values()}

    def kill(self, worker: subprocess.Popen) -> None:
        """SIGKILL to a worker's nanny and worker process, as when its machine goes down."""
        os.killpg(worker.pid, signal.SIGKILL)
        worker.wait()

    def replace_dead(self) -> None:
        """A new worker in place of each dead one (so that later tests find the cluster whole)."""
        for i, worker in enumerate(self.workers):
            if worker.poll() is not None:
                self.workers[i] = self._start(f"worker{i}-again", self._worker_cmd(f"w{i}-again"))
                self.procs.append(self.workers[i])
        self.client.wait_for_workers(len(self.workers), timeout=120)

    def _worker_cmd(self, name):
        return ["dask", "worker", self.address, "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1",
                "--name", name, "--death-timeout", "60"]

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            for proc in reversed(self.procs):  # workers first, the scheduler last
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGTERM)
            for proc in self.procs:
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()

    def log(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(self.folder.glob("*.log")))


def _made_here():
    """Runs in a worker: (pid, examples lens_tfds has made in this process)."""
    mod = sys.modules.get("lens_tfds.example")
    return os.getpid(), (mod._MADE["n"] if mod else 0)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = LocalCluster(tmp_path_factory.mktemp("dask"))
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
    before = sum(cluster.made().values())
    build(tmp_path / "dask", n, on_dask(cluster.address))
    # Each example made once over the cluster: Beam's DaskRunner alone makes them again for every
    # side input of TFDS's writer (lens_tfds.dask_runner).
    assert sum(cluster.made().values()) - before == 3 * n
    build(tmp_path / "plain", n)
    dask_build, plain = decoded(tmp_path / "dask"), decoded(tmp_path / "plain")
    assert len(plain[0]) == 3 * n
    assert_identical(dask_build, plain)


@pytest.mark.slow  # starts a Dask cluster
def test_beams_dask_runner_runs_one_branch_and_ours_runs_all(cluster, tmp_path):
    """The reproduction in docs/BENCHMARKS.md: two independent branches, each touching files."""

    def run(runner, folder):
        folder.mkdir()
        options = PipelineOptions([f"--runner={runner}", f"--dask_client_address={cluster.address}"])
        with beam.Pipeline(options=options) as p:
            for name in ("a", "b"):
                (p | f"Create {name}" >> beam.Create([1, 2])
                 | f"Touch {name}" >> beam.Map(_touch, folder=str(folder), name=name))
        p.result.client.close()  # the client DaskRunner made for this pipeline
        return sorted(f.name for f in folder.iterdir())

    assert run(dask_runner.BEAM_DASK_RUNNER, tmp_path / "beams") == ["b-1", "b-2"]
    assert run(dask_runner.QUALIFIED_NAME, tmp_path / "ours") == ["a-1", "a-2", "b-1", "b-2"]


@pytest.mark.slow  # starts a Dask cluster
def test_a_side_input_does_not_compute_its_source_again(cluster, tmp_path):
    def run(runner, folder):
        folder.mkdir()
        options = PipelineOptions([f"--runner={runner}", f"--dask_client_address={cluster.address}"])
        with beam.Pipeline(options=options) as p:
            made = p | beam.Create(range(300)) | "Make" >> beam.Map(_touch, folder=str(folder), name="made")
            total = beam.pvalue.AsSingleton(made | beam.CombineGlobally(_total))
            _ = (made | "Use" >> beam.Map(_plus, total=total)
                 | "Count uses" >> beam.Map(_touch, folder=str(folder), name="used"))
        p.result.client.close()  # the client DaskRunner made for this pipeline
        names = [f.name for f in folder.iterdir()]
        return sum(n.startswith("made") for n in names), sum(n.startswith("used") for n in names)

    assert run(dask_runner.BEAM_DASK_RUNNER, tmp_path / "beams")[0] > 300  # once more for the side input
    assert run(dask_runner.QUALIFIED_NAME, tmp_path / "ours") == (300, 300)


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
    before = cluster.made()
    log = open(tmp_path / "build.log", "w")
    proc = subprocess.Popen(build_cmd(tmp_path / "dask", n, on_dask(cluster.address)), stdout=log,
                            stderr=subprocess.STDOUT, cwd=REPO)
    at_kill = None
    deadline = time.time() + 300
    try:
        while proc.poll() is None and time.time() < deadline:
            made = {g: k - before.get(g, 0) for g, k in cluster.made().items()}
            if at_kill is None and sum(made.values()) >= 3 * n // 4:  # a quarter made: simulating
                at_kill = made
                victim = max(made, key=made.get)
                cluster.kill(next(w for w in cluster.workers if w.pid == victim))
            time.sleep(0.1)
        rc = proc.wait(timeout=max(1, deadline - time.time()))
        after = cluster.made()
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
