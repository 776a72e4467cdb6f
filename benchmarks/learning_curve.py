"""A learning curve for one recipe-search candidate: validation TPR at 10% FPR against training images.

    python benchmarks/learning_curve.py --data_dir D --out WORK/curve [--candidate cut_1e9]
        [--sizes 10000 20000 40000 80000] [--epochs 20] [--target 0.75] [--table] [--figure PATH]

Each size N is one `benchmarks/recipe_search.py` run of the candidate on the first N training
images (the search's protocol: seed 0, `--epochs` at 1e-3, best epoch on the whole validation
split), in OUT/n<N>/<candidate>; done sizes are skipped, so a killed curve resumes. A candidate
already run by the search at some N is reused by copying its folder to OUT/n<N>/.

The projection: for each bin, logit(TPR) is fitted as a straight line in log10(N) over the sizes
done (least squares), and the N where the line reaches `--target` is printed. Three or four points
and a straight line make a rough extrapolation; it says how far off the target is, not when it is met.
`--figure` draws TPR against N per bin, with the fitted lines and the target.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import recipe_search  # noqa: E402  (the protocol and its records)

PROJECTED_BIN = (1e9, 5e9)  # the moonshot: >= 75% at 10% FPR in (1 - 5) x 1e9 M_sun


def size_folder(out: Path, n: int) -> Path:
    return out / f"n{n}"


def search_argv(args, n: int, table: bool = False) -> list[str]:
    return ["--config", args.config, "--data_dir", args.data_dir, "--out", str(size_folder(args.out, n)),
            "--train_examples", str(n), "--epochs", str(args.epochs), "--seed", str(args.seed),
            "--candidates", args.candidate] + (["--table"] if table else [])


def points(args) -> list[tuple[int, dict]]:
    """[(N, recipe_search.summary row)] for the sizes done, smallest first."""
    rows = [(n, recipe_search.summary(args.candidate, size_folder(args.out, n))) for n in sorted(args.sizes)]
    return [(n, row) for n, row in rows if row]


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def projection(sizes, tprs, target: float) -> tuple[float, float, float | None] | None:
    """Least-squares line logit(TPR) = a + b log10(N) through the points with 0 < TPR < 1:
    (a, b, the N where it reaches `target`, None if b <= 0), or None with fewer than two points."""
    xy = [(math.log10(n), logit(t)) for n, t in zip(sizes, tprs) if t is not None and 0 < t < 1]
    if len(xy) < 2:
        return None
    mx, my = sum(x for x, _ in xy) / len(xy), sum(y for _, y in xy) / len(xy)
    sxx = sum((x - mx) ** 2 for x, _ in xy)
    if sxx == 0:
        return None
    b = sum((x - mx) * (y - my) for x, y in xy) / sxx
    a = my - b * mx
    return a, b, (10 ** ((logit(target) - a) / b) if b > 0 else None)


def curve_table(args) -> str:
    done = points(args)
    if not done:
        return "no size done yet"
    edges = sorted({b for _, r in done for b in r["tpr_10"]})
    lines = ["| training images (before the cut) | validation AUC | "
             + " | ".join(f"TPR@10% {lo:.0e}-{hi:.0e}" for lo, hi in edges) + " |",
             "|" + "---|" * (2 + len(edges))]
    for n, r in done:
        lines.append(f"| {n:,} | {r['auc']:.3f} | " + " | ".join(recipe_search.percent(r["tpr_10"].get(b))
                                                                for b in edges) + " |")
    lines.append("")
    for edge in edges:
        fit = projection([n for n, _ in done], [r["tpr_10"].get(edge) for _, r in done], args.target)
        name = f"{edge[0]:.0e}-{edge[1]:.0e}"
        if fit is None:
            lines.append(f"{name}: fewer than two sizes with 0 < TPR < 1; no projection")
            continue
        a, b, n_target = fit
        reach = f"{n_target:,.0f} images" if n_target else "never (TPR does not grow with N)"
        lines.append(f"{name}: logit(TPR) = {a:.2f} + {b:.2f} log10(N); {100 * args.target:.0f}% at {reach}")
    return "\n".join(lines)


def draw(args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    done = points(args)
    edges = sorted({b for _, r in done for b in r["tpr_10"] if b[0] >= 1e9})
    fig, ax = plt.subplots(figsize=(6, 4))
    sizes = [n for n, _ in done]
    grid = np.logspace(math.log10(min(sizes)), math.log10(max(sizes)) + 1, 50)
    for edge in edges:
        tprs = [r["tpr_10"].get(edge) for _, r in done]
        line, = ax.plot(sizes, [100 * (t or 0) for t in tprs], "o-", label=f"{edge[0]:.0e} - {edge[1]:.0e}")
        fit = projection(sizes, tprs, args.target)
        if fit:
            a, b, _ = fit
            ax.plot(grid, 100 / (1 + np.exp(-(a + b * np.log10(grid)))), "--", color=line.get_color(), lw=0.8)
    ax.axhline(100 * args.target, color="k", lw=0.8, ls=":")
    ax.set(xscale="log", xlabel="training images (before the cut)", ylabel="validation TPR at 10% FPR (%)",
           ylim=(0, 100), title=f"{args.candidate}, {args.epochs} epochs; dashed: logit-linear fit")
    ax.legend(title="m_high (M_sun)", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="nsub_p01")
    parser.add_argument("--data_dir", required=True)
    parser.add_argument("--out", type=Path, required=True, help="one folder per size: n<N>/<candidate>/")
    parser.add_argument("--candidate", default="cut_1e9", choices=list(recipe_search.CANDIDATES))
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 20_000, 40_000, 80_000])
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", type=float, default=0.75, help="the TPR the projection aims at")
    parser.add_argument("--table", action="store_true", help="print the curve of the sizes done and stop")
    parser.add_argument("--figure", type=Path, default=None, help="draw the curve into this PNG")
    args = parser.parse_args(argv)
    if not 0 < args.target < 1:
        parser.error(f"--target {args.target} is not a TPR strictly between 0 and 1")
    if not args.table:
        for n in sorted(args.sizes):
            print(f"--- {n:,} training images", flush=True)
            recipe_search.main(search_argv(args, n))
    print(curve_table(args))
    if args.figure and points(args):
        draw(args, args.figure)
        print(f"figure: {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
