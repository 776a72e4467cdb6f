"""Runs `lens-fit` as a cluster of worker processes on this machine, through TF_CONFIG.

    python scripts/local_cluster.py --workers 2 -- --config nsub_p01 --data_dir DATA --out RUN

Each worker's output lines are prefixed with "[worker i]". The exit code is the first non-zero
one of the workers (0 when all finish). On several machines, run the same `lens-fit` command on
each with its own TF_CONFIG instead (README, "Several machines").
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from training.multiworker import local_cluster  # noqa: E402


def relay(i: int, stream) -> None:
    for line in stream:
        sys.stdout.write(f"[worker {i}] {line}")
        sys.stdout.flush()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2, help="worker processes (>= 1)")
    parser.add_argument("fit_args", nargs=argparse.REMAINDER, help="-- then lens-fit's arguments")
    args = parser.parse_args(argv)
    fit_args = args.fit_args[1:] if args.fit_args[:1] == ["--"] else args.fit_args
    if args.workers < 1 or not fit_args:
        parser.error("give --workers N >= 1, then -- and lens-fit's arguments")
    procs = []
    for i, tf_config in enumerate(local_cluster(args.workers)):
        env = {**os.environ, "TF_CONFIG": tf_config}
        proc = subprocess.Popen([sys.executable, "-m", "training.fit", *fit_args], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=relay, args=(i, proc.stdout), daemon=True).start()
        procs.append(proc)
    codes = [p.wait() for p in procs]
    return next((c for c in codes if c), 0)


if __name__ == "__main__":
    sys.exit(main())
