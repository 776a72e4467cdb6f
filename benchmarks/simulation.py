"""Simulation benchmark: the project's path against the plain lenstronomy path, in one run.

    python benchmarks/simulation.py [--n 20] [--scaling 3000] [--full]

Per population it prints the cost of one example as the builder makes it
(`lens_tfds.generate_example`, one process), of rendering only its noiseless image with the
datasets' renderer (its subhalo field included), and of rendering the same
truth through the plain lenstronomy path at supersampling 2 (one NFW entry per subhalo, PSF on
the pixel grid), the two speed-ups, and the error of each against the converged render
(lenstronomy at supersampling 8, PSF on the fine grid) in units of the image's 1%-noise sigma
(RMS over the image). Each cost is the best of 3 timings of that example (the VM's speed drifts
with its neighbours' load; both paths are timed alike, one right after the other). Then the
Beam build throughput with 1 and 2 worker processes (marginal: builds of --scaling and of a
tenth of it per split, each the best of two) beside what two processes gain without Beam, and
where the time of the larger build goes (`benchmarks/beam_phases.py`: start-up, the stages that
make the examples, TFDS's writer stages), with --full the same for whole full-size builds, the
peak memory of a worker, and the separable against the dense Cholesky sampler of the correlated
noise.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np
import threadpoolctl

import lens_tfds
from lens_tfds import noise, render
from lens_tfds.config import CONFIGS

POPULATIONS = ("single_p01", "nsub_p01", "fsub_p01", "anywhere_p01")


def sigma_1pct(example) -> float:
    return float(example["noise"]["sigma"]) / float(example["noise"]["p"]) * 0.01


def _best_of(repeats: int, fn) -> float:
    """Least wall time (s) of `repeats` calls: the machine is a shared VM whose speed drifts, and
    the minimum is the estimate least disturbed by other tenants (timeit's rule)."""
    best = float("inf")
    for _ in range(repeats):
        render._FIELD_CACHE.clear()  # each call makes its subhalo field afresh
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def compare(config_name: str, n: int, repeats: int = 3) -> dict:
    ours, render_only, plain, err_ours, err_plain = [], [], [], [], []
    for i in range(n):
        ex = lens_tfds.generate_example(config_name, "train", i)
        ours.append(_best_of(repeats, lambda i=i: lens_tfds.generate_example(config_name, "train", i)))
        render_only.append(_best_of(repeats, lambda ex=ex: lens_tfds.render_noiseless(ex)))
        plain.append(_best_of(repeats, lambda ex=ex: lens_tfds.render_reference(
            ex, supersampling_factor=2, supersampling_convolution=False)))
        coarse = lens_tfds.render_reference(ex, supersampling_factor=2, supersampling_convolution=False)
        converged = lens_tfds.render_reference(ex)
        s = sigma_1pct(ex)
        err_ours.append(np.sqrt(np.mean((lens_tfds.render_noiseless(ex) - converged) ** 2)) / s)
        err_plain.append(np.sqrt(np.mean((coarse - converged) ** 2)) / s)
    return dict(ours=np.array(ours), render=np.array(render_only), plain=np.array(plain), err_ours=np.array(err_ours),
                err_plain=np.array(err_plain))


_PHASES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "beam_phases.py")


def beam_build(config_name: str, n: int | None, workers: int) -> dict:
    """Seconds of one Beam build with `workers` processes, n examples per split (None: the full
    config), in a fresh process as `tfds build` runs it: {total, setup, generation, writer} (see
    `benchmarks/beam_phases.py`). A build that fails (an incomplete split among them) raises."""
    out = subprocess.run([sys.executable, _PHASES, "--config", config_name, "--workers", str(workers)]
                         + ([f"--n={n}"] if n else []), check=True, capture_output=True, text=True,
                         cwd=os.path.dirname(os.path.dirname(_PHASES))).stdout
    return json.loads(out.splitlines()[-1])


def beam_throughput(config_name: str, n: int, workers: int, repeats: int = 2) -> tuple[float, dict]:
    """Marginal images per second of a Beam build: the extra images of a build of n examples per
    split over one of n / 10, divided by the extra time, so that start-up (imports, the workers'
    TensorFlow import at their first shard) does not count. Each build is timed `repeats` times
    and the least time kept, as for the costs above. Also returns the phases of that fastest
    build of n per split."""
    small = max(n // 10, 1)
    big = min((beam_build(config_name, n, workers) for _ in range(repeats)), key=lambda p: p["total"])
    extra = big["total"] - min(beam_build(config_name, small, workers)["total"] for _ in range(repeats))
    return 3 * (n - small) / extra, big


def phase_line(label: str, one: dict, two: dict) -> str:
    """A 1- and a 2-worker build's phases (s, `beam_build`) side by side with each one's ratio, and
    the most the whole build could gain were its example-making stages to scale by exactly 2
    while the rest took what it took with 2 workers."""
    parts = ", ".join(f"{k} {one[k]:.0f} / {two[k]:.0f} s ({one[k] / two[k]:.2f}x)"
                      for k in ("setup", "generation", "writer", "total"))
    best = one["total"] / (two["setup"] + one["generation"] / 2 + two["writer"])
    return f"{label}, 1 / 2 workers: {parts}; at most {best:.2f}x with generation at exactly 2x"


_SPIN = ("import time\nt = time.perf_counter()\ns = 0\nfor i in range(10_000_000): s += i * i\n"
         "print(time.perf_counter() - t)")


def _two_over_one(args: list[str], repeats: int) -> float:
    """Throughput of two processes running `python args` at once over one's, each timing the
    best of `repeats`; every process prints the seconds its work took as its last word."""
    def seconds(k: int) -> float:
        procs = [subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, text=True) for _ in range(k)]
        return max(float(p.communicate()[0].split()[-1]) for p in procs)
    one = min(seconds(1) for _ in range(repeats))
    two = min(seconds(2) for _ in range(repeats))
    return 2 * one / two


def cpu_scaling() -> float:
    """Throughput of two pure-Python processes at once over one: what the cores allow."""
    return _two_over_one(["-c", _SPIN], repeats=1)


_MAKE = ("import sys, time, threadpoolctl, lens_tfds\nthreadpoolctl.threadpool_limits(1, 'blas')\n"
         "config, n = sys.argv[1], int(sys.argv[2])\n"
         "lens_tfds.generate_example(config, 'train', 0)\nt = time.perf_counter()\n"
         "[lens_tfds.generate_example(config, 'train', i) for i in range(1, n + 1)]\n"
         "print(time.perf_counter() - t)")


def generation_scaling(config_name: str, n: int, repeats: int = 2) -> float:
    """Throughput of two processes making the same n examples at once, over one process's, best
    of `repeats`: what the cores give the examples themselves, without Beam."""
    return _two_over_one(["-c", _MAKE, config_name, str(n)], repeats)


def worker_peak_memory(config_name: str, n: int) -> float:
    """Peak resident memory (MiB) of a fresh process that makes n examples of the config."""
    code = ("import resource, lens_tfds\n"
            f"[lens_tfds.generate_example({config_name!r}, 'train', i) for i in range({n})]\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return int(out.split()[-1]) / 1024


def correlated_noise_speed() -> tuple[float, float, float]:
    """(dense set-up s, dense ms per sample, separable ms per sample) at L = 0.1"."""
    cfg = CONFIGS["single_p10_l010"]
    n, d, L = cfg.num_pixels, cfg.pixel_scale, cfg.correlation_length
    g = d * np.arange(n)
    x, y = np.meshgrid(g, g)
    pts = np.stack([y.ravel(), x.ravel()], 1)
    t0 = time.perf_counter()
    k = np.exp(-((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1) / (2 * L**2))
    chol = np.linalg.cholesky(k + noise.JITTER * np.eye(n * n))
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(20):
        chol @ rng.standard_normal(n * n)
    dense = (time.perf_counter() - t0) / 20
    noise.kernel_cholesky(n, d, L)
    t0 = time.perf_counter()
    for _ in range(200):
        noise.gaussian(rng, (n, n), 1.0, L, d)
    separable = (time.perf_counter() - t0) / 200
    return setup, dense * 1e3, separable * 1e3


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=20, help="examples per population for cost and error")
    parser.add_argument("--scaling", type=int, default=3000, help="examples per split for the Beam scaling run")
    parser.add_argument("--scaling_config", default="nsub_p01")
    parser.add_argument("--full", action="store_true",
                        help="also time whole full-size builds (100,000 images) of the scaling config with 1 and "
                             "2 workers (about 25 min)")
    args = parser.parse_args(argv)
    # BLAS on one thread, as every build process runs it (`lens_tfds.example.keyed_example`): the
    # renderer's 79 x 79 products gain nothing from a second thread, whose spinning on the other
    # core slows an example down (docs/BENCHMARKS.md); the plain path is timed under the same limit.
    threadpoolctl.threadpool_limits(limits=1, user_api="blas")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    lens_tfds.generate_example("nsub_p01", "train", 1)  # compile the kernels first
    print(f"{'config':14s} {'ours ms':>8s} {'render ms':>9s} {'plain ss2 ms':>12s} {'speed-up':>8s} "
          f"{'render x':>8s} {'err ours':>13s} {'err plain':>12s}   (per image, mean; errors in 1%-noise sigma, "
          "mean [max])")
    for name in POPULATIONS:
        r = compare(name, args.n)
        print(f"{name:14s} {r['ours'].mean() * 1e3:8.1f} {r['render'].mean() * 1e3:9.1f} "
              f"{r['plain'].mean() * 1e3:12.1f} "
              f"{r['plain'].sum() / r['ours'].sum():8.1f} {r['plain'].sum() / r['render'].sum():8.1f} "
              f"{r['err_ours'].mean():5.3f} [{r['err_ours'].max():.3f}] "
              f"{r['err_plain'].mean():5.2f} [{r['err_plain'].max():.2f}]", flush=True)
    (one, one_phases), (two, two_phases) = (beam_throughput(args.scaling_config, args.scaling, w) for w in (1, 2))
    print(f"Beam build of {args.scaling_config} (marginal, start-up excluded): 1 worker {one:.1f} img/s, "
          f"2 workers {two:.1f} img/s ({two / one:.2f}x; two plain CPU-bound processes here: "
          f"{cpu_scaling():.2f}x, two processes making {args.scaling_config} examples without Beam: "
          f"{generation_scaling(args.scaling_config, 1000):.2f}x); 100,000 images at 2 workers: "
          f"{100_000 / two / 60:.0f} min")
    print(phase_line(f"phases of the fastest build of {args.scaling} per split", one_phases, two_phases))
    if args.full:
        phases = {}
        for workers in (1, 2):
            try:
                phases[workers] = beam_build(args.scaling_config, None, workers)
                outcome = f"{phases[workers]['total'] / 60:.1f} min, whole"
            except subprocess.CalledProcessError as err:  # a short split, or a failed pipeline
                lines = [line for line in err.stderr.splitlines()
                         if "incomplete build" in line or "exceeds GRPC limit" in line]
                outcome = "failed: " + (lines[-1].split("Error: ")[-1][:120] if lines else f"exit {err.returncode}")
            print(f"full-size Beam build of {args.scaling_config} (100,000 images), {workers} worker(s): {outcome}",
                  flush=True)
        if len(phases) == 2:
            print(phase_line("phases of the full-size builds", phases[1], phases[2]))
    print(f"peak memory of one worker making 40 fsub_p01 examples: {worker_peak_memory('fsub_p01', 40):.0f} MiB")
    setup, dense, separable = correlated_noise_speed()
    print(f"correlated noise: dense 6241 x 6241 Cholesky {setup:.1f} s set-up and {dense:.1f} ms a sample; "
          f"separable {separable:.2f} ms a sample ({dense / separable:.0f}x per sample)")
    print(f"(this process's peak memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB)")


if __name__ == "__main__":
    main()
