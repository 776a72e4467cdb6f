"""One config built twice, on a local Dask cluster and on Beam's local runner: wall time and peak memory.

    python benchmarks/dask_build.py [--config nsub_p01] [--max_examples_per_split N] [--workers 2]
                                    [--workdir DIR] [--keep]

1. Dask: starts `dask scheduler` on 127.0.0.1 (a free port) and `--workers` `dask worker` processes
   (one thread each), waits for them, then runs, timed,
       tfds build lens_tfds/substructure --config C --data_dir D1 [--max_examples_per_split N]
         --beam_pipeline_options=runner=DaskRunner,dask_client_address=tcp://127.0.0.1:PORT
   and stops the cluster. The cluster's start is timed apart, not in the build's wall time.
2. Beam's local runner: the same build into D2 with
       --beam_pipeline_options=runner=FnApiRunner,direct_running_mode=multi_processing,direct_num_workers=W

Peak memory is the largest sum of resident set sizes (RSS) over the processes of a run, sampled every
`--every` seconds (psutil): the `tfds build` process and its children (for FnApiRunner: the runner and
its worker processes), plus, on Dask, the scheduler and the workers (each a nanny and its worker
process). The peak of each part is printed too (parts peak at different times: they need not add up
to the whole). It also prints how many examples the Dask workers made (each once: 3 x N), and checks
that the two builds hold the same test split, array for array and in the same order; it exits 1 if
they differ or a build fails. Each build goes into its own folder under `--workdir` (a temporary
folder by default), removed at the end unless `--keep`.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import psutil

REPO = pathlib.Path(__file__).resolve().parents[1]
MIB = 2 ** 20


class PeakRSS:
    """Samples, on a thread, the RSS summed over named process trees; keeps the peaks."""

    def __init__(self, every: float):
        self.every, self.roots, self.peak, self.peaks = every, {}, 0, {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def watch(self, part: str, pid: int) -> None:
        self.roots.setdefault(part, []).append(pid)

    @staticmethod
    def _tree_rss(pid: int) -> int:
        try:
            proc = psutil.Process(pid)
            procs = [proc, *proc.children(recursive=True)]
        except psutil.NoSuchProcess:
            return 0
        total = 0
        for p in procs:
            try:
                total += p.memory_info().rss
            except psutil.NoSuchProcess:
                pass
        return total

    def sample(self) -> None:
        parts = {part: sum(self._tree_rss(pid) for pid in pids) for part, pids in list(self.roots.items())}
        self.peak = max(self.peak, sum(parts.values()))
        for part, rss in parts.items():
            self.peaks[part] = max(self.peaks.get(part, 0), rss)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.every)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


class Cluster:
    """`dask scheduler` and `--workers` `dask worker` processes on 127.0.0.1, each in its own process group
    (a worker is its nanny and the worker process it starts); the scheduler picks a free port. Each
    process logs to NAME.log in `folder`. `pythonpath`: folders put first on the processes' PYTHONPATH,
    for modules the workers must import by name (a function sent to them from an imported module, not
    from a script: tests/test_dask_build.py passes its own folder and this one)."""

    def __init__(self, folder: pathlib.Path, n_workers: int, pythonpath=()):
        self.folder, self.procs, self.workers = folder, [], []
        self.env = None if not pythonpath else dict(
            os.environ, PYTHONPATH=os.pathsep.join([*map(str, pythonpath), os.environ.get("PYTHONPATH", "")]))
        info = folder / "scheduler.json"
        self.scheduler = self._start("scheduler", ["dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                                                   "--no-dashboard", "--scheduler-file", str(info)])
        deadline = time.time() + 120
        while not info.exists():
            if time.time() > deadline or self.scheduler.poll() is not None:
                raise RuntimeError(f"the scheduler did not start; see {folder / 'scheduler.log'}")
            time.sleep(0.2)
        time.sleep(0.2)  # written whole
        self.address = json.loads(info.read_text())["address"]
        self.workers = [self._start_worker(f"worker{i}", f"w{i}") for i in range(n_workers)]
        from distributed import Client

        self.client = Client(self.address, timeout=120)
        self.client.wait_for_workers(n_workers, timeout=300)

    def _start(self, name, cmd):
        log = open(self.folder / f"{name}.log", "w")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=self.folder, env=self.env,
                                start_new_session=True)
        self.procs.append(proc)
        return proc

    def _start_worker(self, log_name, name):
        return self._start(log_name, ["dask", "worker", self.address, "--nthreads", "1", "--no-dashboard",
                                      "--host", "127.0.0.1", "--name", name, "--death-timeout", "60"])

    def made(self) -> int:
        """Examples lens_tfds has made in the workers' processes."""
        return sum(n for _, n in self.client.run(_made_here, on_error="ignore").values())

    def made_by_worker(self) -> dict[int, int]:
        """{process group of a live worker: examples its worker process has made so far}; a worker
        that does not answer (just killed, still listed by the scheduler) is left out."""
        return {os.getpgid(pid): n for pid, n in self.client.run(_made_here, on_error="ignore").values()}

    def kill(self, worker: subprocess.Popen) -> None:
        """SIGKILL to a worker's nanny and worker process, as when its machine goes down."""
        os.killpg(worker.pid, signal.SIGKILL)
        worker.wait()

    def replace_dead(self) -> None:
        """A new worker in place of each dead one, and waits for the cluster to be whole again."""
        for i, worker in enumerate(self.workers):
            if worker.poll() is not None:
                self.workers[i] = self._start_worker(f"worker{i}-again", f"w{i}-again")
        self.client.wait_for_workers(len(self.workers), timeout=300)

    def log(self) -> str:
        """The end of each process's log."""
        return "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(self.folder.glob("*.log")))

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            for proc in reversed(self.procs):  # workers first, the scheduler last
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGTERM)
            for proc in self.procs:
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()


def _made_here() -> tuple[int, int]:
    """Runs in a worker: (pid, examples lens_tfds has made in this process)."""
    mod = sys.modules.get("lens_tfds.example")
    return os.getpid(), (mod._MADE["n"] if mod else 0)


def tfds_build(config: str, data_dir: pathlib.Path, n: int | None, beam: str, peak: PeakRSS, log: pathlib.Path):
    """Runs `tfds build` with these Beam options, watched by `peak`; returns (seconds, exit code)."""
    cmd = ["tfds", "build", "lens_tfds/substructure", "--config", config, "--data_dir", str(data_dir),
           f"--beam_pipeline_options={beam}"] + ([f"--max_examples_per_split={n}"] if n else [])
    start = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        peak.watch("tfds build", proc.pid)
        rc = proc.wait()
    seconds = time.perf_counter() - start
    peak.sample()
    return seconds, rc


def test_split(config: str, data_dir: pathlib.Path) -> list[dict]:
    import lens_tfds  # noqa: F401  (registers the builder)
    import tensorflow_datasets as tfds

    return list(tfds.as_numpy(tfds.load(f"substructure/{config}", data_dir=str(data_dir), split="test")))


def leaves(example: dict, prefix: str = ""):
    for key, value in sorted(example.items()):
        if isinstance(value, dict):
            yield from leaves(value, f"{prefix}{key}/")
        else:
            yield prefix + key, value


def differences(a: list[dict], b: list[dict]) -> list[str]:
    """What differs between two lists of examples (empty when identical, order included)."""
    if len(a) != len(b):
        return [f"{len(a)} against {len(b)} examples"]
    out = []
    for i, (x, y) in enumerate(zip(a, b)):
        lx, ly = dict(leaves(x)), dict(leaves(y))
        if sorted(lx) != sorted(ly):
            out.append(f"example {i}: features {sorted(lx)} against {sorted(ly)}")
            continue
        out += [f"example {i} (seed {int(x['seed'])}): {k}" for k in lx if not np.array_equal(lx[k], ly[k])]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="nsub_p01")
    parser.add_argument("--max_examples_per_split", type=int, default=None, help="default: the full config")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--every", type=float, default=0.25, help="seconds between memory samples")
    parser.add_argument("--workdir", default=None, help="where the two data dirs go (default: a temporary folder)")
    parser.add_argument("--keep", action="store_true", help="keep the data dirs and logs")
    args = parser.parse_args(argv)
    n, w = args.max_examples_per_split, args.workers

    root = pathlib.Path(tempfile.mkdtemp(prefix="dask_build_", dir=args.workdir))
    rows, ok = {}, True
    try:
        # 1. Dask
        (root / "cluster").mkdir()
        start = time.perf_counter()
        cluster = Cluster(root / "cluster", w)
        cluster_start = time.perf_counter() - start
        try:
            with PeakRSS(args.every) as peak:
                peak.watch("scheduler", cluster.scheduler.pid)
                for worker in cluster.workers:
                    peak.watch("workers", worker.pid)
                seconds, rc = tfds_build(args.config, root / "dask", n, f"runner=DaskRunner,dask_client_address="
                                         f"{cluster.address}", peak, root / "dask.log")
            made = cluster.made()
        finally:
            cluster.close()
        rows["dask"] = dict(seconds=seconds, rc=rc, peak=peak.peak, parts=peak.peaks, made=made)
        # 2. Beam's local runner
        with PeakRSS(args.every) as peak:
            seconds, rc = tfds_build(args.config, root / "fnapi", n, "runner=FnApiRunner,direct_running_mode="
                                     f"multi_processing,direct_num_workers={w}", peak, root / "fnapi.log")
        rows["fnapi"] = dict(seconds=seconds, rc=rc, peak=peak.peak, parts=peak.peaks)

        for name, row in rows.items():
            if row["rc"]:
                ok = False
                print(f"{name} build failed (exit {row['rc']}); the end of {root / (name + '.log')}:")
                print((root / f"{name}.log").read_text()[-3000:])
        if ok:
            on_dask = test_split(args.config, root / "dask")
            diff, n_test = differences(on_dask, test_split(args.config, root / "fnapi")), len(on_dask)
            ok = not diff

        from lens_tfds.config import get_config

        sizes = get_config(args.config).split_sizes
        total = sum(min(s, n or s) for s in sizes.values())
        d, f = rows["dask"], rows["fnapi"]
        print(f"{args.config}, {total:,} images ({'full size' if not n else f'{n} per split'}), {w} workers each; "
              f"{os.cpu_count()} CPUs")
        print(f"{'':40s}{'Dask (' + str(w) + ' workers)':>22s}{'FnApiRunner (' + str(w) + ' workers)':>28s}")
        print(f"{'wall time of the build (s)':40s}{d['seconds']:22.1f}{f['seconds']:28.1f}")
        print(f"{'images per second':40s}{total / d['seconds']:22.1f}{total / f['seconds']:28.1f}")
        print(f"{'peak RSS, all processes (MiB)':40s}{d['peak'] / MIB:22.0f}{f['peak'] / MIB:28.0f}")
        print(f"{'  peak of the tfds build process tree':40s}{d['parts'].get('tfds build', 0) / MIB:22.0f}"
              f"{f['parts'].get('tfds build', 0) / MIB:28.0f}")
        print(f"{'  peak of the scheduler':40s}{d['parts'].get('scheduler', 0) / MIB:22.0f}{'-':>28s}")
        print(f"{'  peak of the workers (nanny + worker)':40s}{d['parts'].get('workers', 0) / MIB:22.0f}{'-':>28s}")
        print(f"Dask cluster start (not in the wall time): {cluster_start:.1f} s; examples made on its workers: "
              f"{d['made']:,} for {total:,} written")
        if rows["dask"]["rc"] == 0 and rows["fnapi"]["rc"] == 0:
            print(f"test split: {n_test:,} examples, " + (
                "identical (every array, same order)" if not diff else f"DIFFERENT: {'; '.join(diff[:5])}"))
        if args.keep:
            print(f"kept: {root}")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
