"""The paper's statements about its Fig. 4 (section III), each judged on the study's metrics.json.

`results_tables.py --paper EVAL` prints them: one row per statement, with the numbers it rests on
and yes / **no** / pending (a config not yet evaluated, or the configs evaluated on different
builder versions: their images differ, so they are not compared). The paper gives no numbers for these
statements, so each one is judged by a rule written beside it here.
"""
from __future__ import annotations

import functools
import json
import math
import os
from typing import Callable

POPULATIONS = ("single", "nsub", "fsub")
NOISE = ("p01", "p10", "p33")
SIMILAR = 0.10  # "very similar in all three data sets": within 10 points of each other per bin
FALLS_ABOVE = 0.60  # "falls" is judged where the lower-noise network is above 60% (issue 14's bar)
SHOWN = 1e9  # the paper's Fig. 4 omits m_high below 1e9 M_sun ("below 50%")
CHANCE_SE = 3.0  # at chance: ROC AUC within 3 standard errors of 0.5
UNRECORDED = "unrecorded"  # the data_version of a record made before builder 3.0.0 added the key


def data_version(record: dict) -> str:
    """Returns the builder version a run.json or metrics.json records, UNRECORDED without one."""
    return record.get("data_version", UNRECORDED)


def by_version(found: dict[str, dict]) -> dict[str, list[str]]:
    """Returns {builder version: configs} of {config: metrics.json}, in the order given."""
    versions = {}
    for config, metrics in found.items():
        versions.setdefault(data_version(metrics), []).append(config)
    return versions


def study_metrics(eval_dir: str, config: str) -> dict | None:
    """Returns EVAL/<config>/metrics.json, None if there is none; raises ValueError if it is not
    an evaluation of a network trained on that config, on that config."""
    return config_metrics(os.path.join(eval_dir, config, "metrics.json"), config)


def config_metrics(path: str, config: str) -> dict | None:
    """Returns the metrics.json at PATH, None if there is none; raises ValueError if it is not an
    evaluation of a network trained on `config`, on `config`."""
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        metrics = json.load(f)
    if (metrics.get("config"), metrics.get("trained_on")) != (config, config):
        raise ValueError(f"{path} evaluates a network trained on {metrics.get('trained_on')} on "
                         f"{metrics.get('config')}, not the study's {config} on {config}")
    return metrics


def _bins(metrics: dict) -> dict[tuple[float, float], dict]:
    return {(b["m_low"], b["m_high"]): b for b in metrics["substructure_bins"]}


def _name(edges) -> str:
    return f"{edges[0]:.0e} - {edges[1]:.0e}"


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _verdict(ok: bool) -> str:
    return "yes" if ok else "**no**"


def chance_se(metrics: dict) -> float:
    """Returns the standard error of ROC AUC under the null (Mann-Whitney, no ties):
    sqrt((n0 + n1 + 1) / (12 n0 n1)), n0 macro-only and n1 substructure images."""
    n0 = metrics["macro_only"]["n"]
    n1 = metrics["n"] - n0
    return math.sqrt((n0 + n1 + 1) / (12 * n0 * n1))


def _chance(metrics: dict) -> tuple[str, bool]:
    """Returns the AUC and its distance from 0.5 in standard errors, and whether it is at chance."""
    z = abs(metrics["roc_auc"] - 0.5) / chance_se(metrics)
    return f"AUC {metrics['roc_auc']:.3f}, {z:.1f} standard errors from 0.5", z <= CHANCE_SE


def statements(load: Callable[[str], dict | None]) -> list[tuple[str, str, str]]:
    """Returns (statement, measured, agrees) rows; load(config) gives its metrics.json or None."""
    rows = []

    def row(statement: str, configs: list[str], judge: Callable[..., tuple[str, bool]]) -> None:
        found = {c: load(c) for c in configs}
        missing = [c for c, m in found.items() if m is None]
        if missing:
            # A comparison of three shows the two that are evaluated, judged when all are.
            have = {c: m for c, m in found.items() if m is not None}
            measured = (", ".join(have) + ": " + judge(*have.values())[0]) if len(have) >= 2 else "-"
            rows.append((statement, measured, "pending: " + ", ".join(missing) + " not evaluated"))
            return
        measured, ok = judge(*found.values())
        versions = by_version(found)
        if len(versions) > 1:
            rows.append((statement, measured, "pending: evaluated on different builders, " + "; ".join(
                f"{v} ({', '.join(cs)})" for v, cs in versions.items())))
            return
        rows.append((statement, measured, _verdict(ok)))

    def below_1e9(m):
        low = [b for e, b in sorted(_bins(m).items()) if e[1] <= SHOWN]
        return " / ".join(_pct(b["accuracy"]) for b in low), all(b["accuracy"] < 0.5 for b in low)

    def lowest_shown(m):
        edges, b = next((e, b) for e, b in sorted(_bins(m).items()) if e[0] >= SHOWN)
        return f"{_pct(b['accuracy'])} in {_name(edges)}", b["accuracy"] > 0.5

    def from_5e9(m):
        top = {e: b for e, b in _bins(m).items() if e[0] >= 5e9}
        return (", ".join(f"{_pct(b['accuracy'])} in {_name(e)}" for e, b in sorted(top.items())),
                all(b["accuracy"] >= 0.75 for b in top.values()))

    for pop in POPULATIONS:
        c = f"{pop}_p01"
        row(f"{c}: below 50% in the bins under 1e9 M_sun", [c], below_1e9)
        row(f"{c}: above 50% in the lowest bin shown, (1 - 5) x 1e9 M_sun", [c], lowest_shown)
        row(f"{c}: >= 75% from (0.5 - 1) x 1e10 M_sun up", [c], from_5e9)

    def similar(*ms):
        bins = [_bins(m) for m in ms]
        spreads = {}
        for e in bins[0]:
            if e[0] >= SHOWN:
                acc = [b[e]["accuracy"] for b in bins]
                spreads[e] = max(acc) - min(acc)
        worst = max(spreads, key=spreads.get)
        return (f"largest spread {_pct(spreads[worst])} points, in {_name(worst)}",
                spreads[worst] <= SIMILAR)

    for p in NOISE:
        row(f"{p[1:].lstrip('0')}% noise: single, nsub and fsub very similar (within {100 * SIMILAR:.0f} "
            "points in every bin shown)", [f"{pop}_{p}" for pop in POPULATIONS], similar)

    def falls(*ms):
        # Each step up in noise is lower in every bin where the step below it is above 60%.
        bins = [_bins(m) for m in ms]
        judged, parts = True, []
        for e in sorted(bins[0]):
            acc = [b[e]["accuracy"] for b in bins]
            if acc[0] > FALLS_ABOVE:
                parts.append(f"{_name(e)}: " + " / ".join(map(_pct, acc)))
            judged &= all(hi < lo for lo, hi in zip(acc, acc[1:]) if lo > FALLS_ABOVE)
        aucs = " / ".join(f"{m['roc_auc']:.3f}" for m in ms)
        if not parts:
            return f"no bin above {100 * FALLS_ABOVE:.0f}% at 1%; AUC {aucs}", False
        return "; ".join(parts) + f"; AUC {aucs}", judged

    for pop in POPULATIONS:
        row(f"{pop}: accuracy falls as noise rises, 1 / 10 / 33% (bins above {100 * FALLS_ABOVE:.0f}%)",
            [f"{pop}_{p}" for p in NOISE], falls)
    # "very similar in all three data sets for the three levels of uncorrelated noise", read as
    # the spec does (issue 37): each population's accuracy alike at 1, 10 and 33%.
    for pop in POPULATIONS:
        row(f"{pop}: very similar at the three noise levels, 1 / 10 / 33% (within {100 * SIMILAR:.0f} "
            "points in every bin shown)", [f"{pop}_{p}" for p in NOISE], similar)

    def correlated(*ms):
        bins = [_bins(m) for m in ms]
        cells = {"macro-only": [m["macro_only"]["accuracy"] for m in ms]}
        for e in sorted(bins[0]):
            if e[0] >= SHOWN:
                cells[_name(e)] = [b[e]["accuracy"] for b in bins]
        lower = [all(b < a for a, b in zip(acc, acc[1:])) for acc in cells.values()]
        return ("; ".join(f"{k}: " + " / ".join(map(_pct, v)) for k, v in cells.items()),
                all(lower))

    lengths = ["single_p10", "single_p10_l005", "single_p10_l010"]
    row('single, 10%: correlated noise (L = 0, 0.05", 0.1") lowers every bin shown and macro-only',
        lengths, correlated)

    def first_75(m):
        first = next((e for e, b in sorted(_bins(m).items()) if b["accuracy"] >= 0.75), None)
        return ("first bin at >= 75%: " + (_name(first) if first else "none"),
                first is not None and first[0] == 1e10)

    row('single, 10%, L = 0.1": >= 75% first in (1 - 5) x 1e10 M_sun', ["single_p10_l010"], first_75)

    def same_top(*ms):
        top = [max(_bins(m).items())[1] for m in ms]
        text = " / ".join(f"{_pct(b['accuracy'])} ({_pct(b['ci'][0])} - {_pct(b['ci'][1])})" for b in top)
        return text, max(b["ci"][0] for b in top) <= min(b["ci"][1] for b in top)

    row("nsub: the top bin the same at all three noise levels, 1 / 10 / 33% (95% intervals overlap)",
        [f"nsub_{p}" for p in NOISE], same_top)

    row(f"the null test (anywhere) at chance (AUC within {CHANCE_SE:g} standard errors of 0.5)",
        ["anywhere_p01"], _chance)
    return rows


def failures(load: Callable[[str], dict | None], configs: list[str]) -> list[tuple[str, str]]:
    """Returns (config, AUC text) for each evaluated config but the null test whose network is at
    chance (AUC within CHANCE_SE standard errors of 0.5): the paper finds signal in all of them."""
    found = []
    for c in configs:
        m = load(c)
        if m is not None and not c.startswith("anywhere"):
            text, at_chance = _chance(m)
            if at_chance:
                found.append((c, text))
    return found


def table(load: Callable[[str], dict | None], configs: list[str]) -> str:
    """The markdown table of `statements(load)`, then the networks of `configs` at chance, then the
    builder versions the evaluated ones were evaluated on."""
    load = functools.cache(load)  # each config's metrics.json read once, not once a statement
    lines = ["| paper's statement (section III) | measured (accuracy %, at the threshold) | agrees? |",
             "|---|---|---|"]
    lines += [f"| {s} | {m} | {v} |" for s, m, v in statements(load)]
    failed = failures(load, configs)
    lines += ["", "Networks at chance where the paper finds signal: " + (
        "; ".join(f"**{c}** ({auc})" for c, auc in failed) + ": failures" if failed else "none")]
    versions = by_version({c: m for c in configs if (m := load(c)) is not None})
    lines += ["", "Evaluated on builder " + "; ".join(
        f"{v + ' (before 3.0.0)' if v == UNRECORDED else v}: {', '.join(cs)}" for v, cs in versions.items())]
    return "\n".join(lines)
