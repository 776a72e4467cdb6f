"""Markdown tables of lens-evaluate results, as docs/RESULTS.md shows them.

    python scripts/results_tables.py eval/nsub_p01/metrics.json [more metrics.json ...]
    python scripts/results_tables.py --side_by_side eval/nsub_p01/metrics.json eval/nsub_p33/metrics.json
    python scripts/results_tables.py --runs runs/a runs/b     # training curves side by side
    python scripts/results_tables.py --schedule runs/a runs/b # epochs at each rate, best epochs
    python scripts/results_tables.py --paper WORK/eval        # the paper's statements, judged
    python scripts/results_tables.py --overview training/shipped  # one row per network of the study

For each file: overall accuracy, ROC AUC, macro-only accuracy, calibration, then one table per
m_high bin and one per ideal-observer delta_chi2 bin (accuracy %, 95% Wilson interval, TPR at
fixed FPR). Numbers are printed as measured; nothing is typed in by hand.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from pathlib import Path

import paper_statements
import reproduce
from training.callbacks import read_metrics


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _interval(ci) -> str:
    return "-" if not ci or ci[0] is None else f"{100 * ci[0]:.1f} - {100 * ci[1]:.1f}"


def _high(edge) -> str:
    return edge if isinstance(edge, str) else f"{edge:g}"  # JSON has no inf: the last edge is "inf"


def _mass(b) -> str:
    return f"{b['m_low']:.0e} - {b['m_high']:.0e}"


def _fprs(metrics: dict) -> tuple[str, ...]:
    """The FPR keys of metrics.json's tpr_at_fpr, in order (evaluations before the 20% entry have
    1, 5 and 10% only)."""
    rates = next((b["tpr_at_fpr"] for b in metrics["substructure_bins"] if b.get("tpr_at_fpr")), {})
    return tuple(sorted(rates, key=float))


def _rates(tpr, keys) -> str:
    return " / ".join(_pct((tpr or {}).get(k)) for k in keys)


def _rates_head(keys) -> str:
    return "TPR % at FPR " + " / ".join(f"{100 * float(k):g}" for k in keys) + "%"


def tables(metrics: dict) -> str:
    """The markdown block of one metrics.json."""
    mo = metrics["macro_only"]
    split = metrics.get("split", "test")  # evaluations before the split was recorded were of test
    lines = [f"{split.capitalize()} split: {metrics['n']} images. Overall accuracy {_pct(metrics['accuracy'])}%, "
             f"ROC AUC {metrics['roc_auc']:.3f}; macro-only images {_pct(mo['accuracy'])}% "
             f"({mo['n']} images, {_interval(mo.get('ci'))})."]
    cal = metrics.get("calibration")
    if cal:
        lines.append(f"Temperature fitted on validation: T = {cal['temperature']:.3f}; expected calibration "
                     f"error on {split} {cal['ece_raw']:.4f} raw, {cal['ece_calibrated']:.4f} calibrated.")
    blind = metrics.get("blind")  # absent from evaluations before it was counted
    if blind:
        lines.append(f"Blind to {blind['n']} {split} images ({blind['macro_only']} macro-only, "
                     f"{blind['substructure']} with substructure): a whole dense layer off, so "
                     "p is fixed by the layers after it.")
    keys = _fprs(metrics)
    lines += ["", f"| m_high bin (M_sun) | n | accuracy % | 95% interval | {_rates_head(keys)} | "
              "AUC against macro-only |", "|---|---|---|---|---|---|"]
    aucs = metrics.get("roc_auc_by_bin") or [{}] * len(metrics["substructure_bins"])
    for b, a in zip(metrics["substructure_bins"], aucs):
        rates = _rates(b.get("tpr_at_fpr"), keys)
        auc = "-" if a.get("roc_auc") is None else f"{a['roc_auc']:.3f}"
        lines.append(f"| {_mass(b)} | {b['n']} | {_pct(b['accuracy'])} | "
                     f"{_interval(b['ci'])} | {rates} | {auc} |")
    limit = metrics.get("limit")
    if limit:
        # The limit curve beside the network, per m_high bin: the network's TPR at FPR 10% on the
        # whole split, the fractions of the limit's n images that no smooth model explains.
        lines += ["", f"Marginal ideal observer (`--limit`, the first {limit['n']} substructure images):",
                  "", "| m_high bin (M_sun) | n | delta_chi2_marginal >= 25 % | >= 100 % | "
                  "stored delta_chi2 >= 25 % | network TPR % at FPR 10% |", "|---|---|---|---|---|---|"]
        examples = limit.get("examples", [])
        for b, net in zip(limit["bins"], metrics["substructure_bins"]):
            inside = [e for e in examples if b["m_low"] <= e["m_high"] < b["m_high"]
                      or (b is limit["bins"][-1] and e["m_high"] == b["m_high"])]
            known = sum(e["delta_chi2"] >= 25 for e in inside) / len(inside) if inside else None
            lines.append(f"| {_mass(b)} | {b['n']} | {_pct(b['frac_ge_25'])} | "
                         f"{_pct(b['frac_ge_100'])} | {_pct(known)} | "
                         f"{_pct((net.get('tpr_at_fpr') or {}).get('0.1'))} |")
        by_chi2 = limit.get("network_by_delta_chi2_marginal")
        if by_chi2:
            # The same images by the evidence that no smooth model explains: where it is ample and
            # the network still misses, the network, not the image, is the limit.
            lines += ["", f"| delta_chi2_marginal bin | n | network {_rates_head(keys)} |", "|---|---|---|"]
            for b in by_chi2:
                rates = _rates(b["tpr_at_fpr"], keys)
                lines.append(f"| {b['low']:g} - {_high(b['high'])} | {b['n']} | {rates} |")
    lines += ["", f"| ideal-observer delta_chi2 bin | n | accuracy % | 95% interval | {_rates_head(keys)} |",
              "|---|---|---|---|---|"]
    for b in metrics["delta_chi2_bins"]:
        rates = _rates(b.get("tpr_at_fpr"), keys)
        lines.append(f"| {b['low']:g} - {_high(b['high'])} | {b['n']} | {_pct(b['accuracy'])} | "
                     f"{_interval(b['ci'])} | {rates} |")
    return "\n".join(lines)


def side_by_side(named: dict) -> str:
    """The markdown table of several metrics.json ({label: metrics}) per m_high bin: accuracy at
    the threshold and TPR at FPR 10% of each, with their macro-only accuracy and ROC AUC; then,
    for those with a `limit`, its fractions per bin side by side."""

    def row(label, ns, cells) -> str:  # one n where the splits agree (the same truths), else each
        n = str(ns[0]) if len(set(ns)) == 1 else " / ".join(map(str, ns))
        return f"| {label} | {n} | " + " | ".join(cells) + " |"

    evals = list(named.values())
    head = " | ".join(f"{n} acc % | {n} TPR % at FPR 10%" for n in named)
    lines = [f"| m_high bin (M_sun) | n | {head} |", "|---|---|" + "---|---|" * len(named)]
    lines.append(row("macro-only", [m["macro_only"]["n"] for m in evals],
                     [f"{_pct(m['macro_only']['accuracy'])} | -" for m in evals]))
    for i, b in enumerate(evals[0]["substructure_bins"]):
        cells = [m["substructure_bins"][i] for m in evals]
        lines.append(row(_mass(b), [c["n"] for c in cells], [
            f"{_pct(c['accuracy'])} | {_pct((c.get('tpr_at_fpr') or {}).get('0.1'))}" for c in cells]))
    lines.append(row("ROC AUC", [m["n"] for m in evals], [f"{m['roc_auc']:.3f} | -" for m in evals]))
    limits = {n: m["limit"] for n, m in named.items() if m.get("limit")}
    if limits:  # the marginal ideal observer of those that ran it, side by side
        head = " | ".join(f"{n} delta_chi2_marginal >= 25 % | >= 100 %" for n in limits)
        lines += ["", f"| m_high bin (M_sun) | limit n | {head} |", "|---|---|" + "---|---|" * len(limits)]
        for i, b in enumerate(next(iter(limits.values()))["bins"]):
            cells = [lim["bins"][i] for lim in limits.values()]
            lines.append(row(_mass(b), [c["n"] for c in cells],
                             [f"{_pct(c['frac_ge_25'])} | {_pct(c['frac_ge_100'])}" for c in cells]))
    return "\n".join(lines)


def overview(folder: str, configs) -> str:
    """The markdown table of the study's networks in FOLDER (FOLDER/<config>/metrics.json, with
    run.json beside it where there is one), one row per config of CONFIGS found there: the builder
    versions it was trained and evaluated on ("unrecorded" for records made before builder 3.0.0,
    which added the key), test AUC, macro-only accuracy % and, per m_high bin, accuracy % at the
    threshold / TPR % at FPR 10%."""
    rows = []
    for config in configs:
        path = os.path.join(folder, config)
        if not os.path.exists(os.path.join(path, "metrics.json")):
            continue
        with open(os.path.join(path, "metrics.json")) as f:
            m = json.load(f)
        run = reproduce.run_record(Path(path))  # {} where there is none
        rows.append((config, paper_statements.data_version(run), paper_statements.data_version(m), m))
    if not rows:
        raise ValueError(f"no <config>/metrics.json of the study's configs in {folder}")
    bins = " | ".join(_mass(b) for b in rows[0][3]["substructure_bins"])
    lines = [f"| config | trained on | evaluated on | test AUC | macro-only % | {bins} |",
             "|---" * (5 + len(rows[0][3]["substructure_bins"])) + "|"]
    for config, trained, evaluated, m in rows:
        cells = " | ".join(f"{_pct(b['accuracy'])} / {_pct((b.get('tpr_at_fpr') or {}).get('0.1'))}"
                           for b in m["substructure_bins"])
        lines.append(f"| {config} | {trained} | {evaluated} | {m['roc_auc']:.3f} | "
                     f"{_pct(m['macro_only']['accuracy'])} | {cells} |")
    return "\n".join(lines)


def _history(run: str) -> list[dict]:
    """Returns the rows of a lens-fit run folder's metrics.csv, one per finished epoch (values as
    float, epoch as int)."""
    path = os.path.join(run, "metrics.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    return read_metrics(path)


def _name(run: str) -> str:
    return os.path.basename(os.path.normpath(run))


def curves(runs: list[str]) -> str:
    """The markdown table of validation accuracy and loss per epoch of several lens-fit runs
    (their metrics.csv), over the epochs that all of them have finished."""
    rows = [_history(run) for run in runs]
    lines = ["| epoch | " + " | ".join(f"{n} val acc % | {n} val loss" for n in map(_name, runs)) + " |",
             "|---" * (1 + 2 * len(runs)) + "|"]
    for epoch in range(min(len(r) for r in rows)):
        cells = [f"{100 * r[epoch]['val_accuracy']:.2f} | {r[epoch]['val_loss']:.4f}" for r in rows]
        lines.append(f"| {rows[0][epoch]['epoch']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def schedules(runs: list[str]) -> str:
    """The markdown table of how each lens-fit run's schedule went, from its metrics.csv: epochs
    in all and at each learning rate in turn, the best epoch by validation accuracy (the one
    lens-fit keeps) with its accuracy %, and the best at the first rate."""
    lines = ["| run | epochs | at each rate | best epoch | its val acc % | best at the first rate |",
             "|---|---|---|---|---|---|"]
    for run in runs:
        rows = _history(run)
        if not rows:
            raise ValueError(f"{run}/metrics.csv has no epochs")
        stages = []  # [rate, epochs] for each run of equal rates
        for r in rows:
            rate = r["learning_rate"]
            if stages and abs(rate - stages[-1][0]) <= 1e-6 * rate:  # float32 rates written as float64
                stages[-1][1] += 1
            else:
                stages.append([rate, 1])
        best = max(rows, key=lambda r: r["val_accuracy"])  # max keeps the first of equals
        first = max(rows[:stages[0][1]], key=lambda r: r["val_accuracy"])
        at = ", ".join(f"{n} at {rate:.0e}".replace("e-0", "e-") for rate, n in stages)
        lines.append(f"| {_name(run)} | {len(rows)} | {at} | {best['epoch']} | "
                     f"{100 * best['val_accuracy']:.2f} | {first['epoch']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("metrics", nargs="*", help="metrics.json files written by lens-evaluate")
    parser.add_argument("--runs", nargs="+", default=[], help="lens-fit run folders: their curves side by side")
    parser.add_argument("--schedule", nargs="+", default=[], metavar="RUN",
                        help="lens-fit run folders: epochs at each learning rate and the best epochs, one row each")
    parser.add_argument("--side_by_side", action="store_true",
                        help="one table of the metrics files side by side, each named by its folder")
    parser.add_argument("--paper", metavar="EVAL", help="the study's evaluations (EVAL/<config>/metrics.json, "
                        "as scripts/reproduce.sh writes them): the paper's statements beside them")
    parser.add_argument("--overview", metavar="DIR", help="the study's networks in DIR (DIR/<config>/metrics.json, "
                        "as in training/shipped): one row each, with the builder versions they were trained and "
                        "evaluated on")
    args = parser.parse_args(argv)
    tables_asked = (  # (what was asked, the table it gives), in the order they print
        (args.overview, lambda: overview(args.overview, reproduce.CONFIGS)),
        (args.paper, lambda: paper_statements.table(
            functools.partial(paper_statements.study_metrics, args.paper), reproduce.CONFIGS)),
        (args.runs, lambda: curves(args.runs)),
        (args.schedule, lambda: schedules(args.schedule)))
    for asked, table in tables_asked:
        if not asked:
            continue
        try:
            print(table())
        except (OSError, KeyError, ValueError) as err:
            print(f"results_tables: {err}", file=sys.stderr)
            return 1
    loaded = []
    for path in args.metrics:
        try:
            with open(path) as f:
                loaded.append((path, json.load(f)))
        except (OSError, ValueError) as err:
            print(f"results_tables: {path}: {err}", file=sys.stderr)
            return 1
    if args.side_by_side:
        named = {os.path.basename(os.path.dirname(os.path.abspath(path))): m for path, m in loaded}
        if len(named) != len(loaded):
            print("results_tables: --side_by_side needs files in folders of distinct names", file=sys.stderr)
            return 1
        print(side_by_side(named))
        return 0
    for path, metrics in loaded:
        print(f"### {metrics.get('config', path)}\n\n{tables(metrics)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
