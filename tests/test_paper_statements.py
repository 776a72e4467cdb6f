"""scripts/paper_statements.py: the paper's statements judged on a study's metrics.json files."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import paper_statements  # noqa: E402
import reproduce  # noqa: E402
import results_tables  # noqa: E402

EDGES = [(1e8, 5e8), (5e8, 1e9), (1e9, 5e9), (5e9, 1e10), (1e10, 5e10), (5e10, 1e11)]
# Accuracies (%) per m_high bin that agree with every statement of the paper.
AGREE = {
    "p01": [30, 35, 55, 80, 90, 95], "p10": [25, 30, 52, 75, 85, 94], "p33": [20, 25, 51, 71, 81, 93],
    "l005": [22, 28, 50, 65, 80, 90], "l010": [20, 25, 45, 60, 78, 85],
}


def fake(config: str, acc: list[float], macro=80.0, auc=0.7, half_width=3.0) -> dict:
    """A metrics.json of `config` with these accuracies (%) per bin and 95% intervals of +- half_width."""
    bins = [{"m_low": lo, "m_high": hi, "n": 800, "accuracy": a / 100,
             "ci": [(a - half_width) / 100, (a + half_width) / 100]} for (lo, hi), a in zip(EDGES, acc)]
    return {"config": config, "trained_on": config, "n": 10000, "roc_auc": auc,
            "macro_only": {"n": 5000, "accuracy": macro / 100}, "substructure_bins": bins}


def agreeing() -> dict:
    study = {}
    for config in reproduce.PAPER_CONFIGS:
        key = config.split("_")[-1]
        macro = {"l005": 78.0, "l010": 76.0}.get(key, 80.0)
        study[config] = fake(config, AGREE[key], macro, auc=0.5 if config.startswith("anywhere") else 0.7)
    return study


def verdicts(study: dict) -> list[str]:
    return [v for _, _, v in paper_statements.statements(study.get)]


def test_a_study_that_agrees_is_yes_everywhere():
    assert set(verdicts(agreeing())) == {"yes"}


def test_each_disagreement_is_a_no_in_its_own_row():
    study = agreeing()
    # Above 10% there: noise does not lower it, nsub is 15 points from single and fsub at 33%, and
    # 11 from its own 10%.
    study["nsub_p33"]["substructure_bins"][4]["accuracy"] = 0.96
    study["anywhere_p01"]["roc_auc"] = 0.53  # 5.2 standard errors from 0.5
    rows = paper_statements.statements(study.get)
    wrong = {s for s, _, v in rows if v == "**no**"}
    assert wrong == {"nsub: accuracy falls as noise rises, 1 / 10 / 33% (bins above 60%)",
                     "nsub: very similar at the three noise levels, 1 / 10 / 33% (within 10 points in every bin shown)",
                     "33% noise: single, nsub and fsub very similar (within 10 points in every bin shown)",
                     "the null test (anywhere) at chance (AUC within 3 standard errors of 0.5)"}
    similar = next(m for s, m, _ in rows if s.startswith("33% noise"))
    assert similar == "largest spread 15.0 points, in 1e+10 - 5e+10"
    across = next(m for s, m, _ in rows if s.startswith("nsub: very similar"))
    assert across == "largest spread 11.0 points, in 1e+10 - 5e+10"  # 90 / 85 / 96
    chance = next(m for s, m, _ in rows if s.startswith("the null test"))
    assert chance == "AUC 0.530, 5.2 standard errors from 0.5"
    # The top bins at 1 / 10 / 33% no longer overlap: the nsub top-bin statement fails too.
    study["nsub_p33"]["substructure_bins"][5]["accuracy"] = 0.80
    study["nsub_p33"]["substructure_bins"][5]["ci"] = [0.77, 0.83]
    assert "**no**" == dict((s, v) for s, _, v in paper_statements.statements(study.get))[
        "nsub: the top bin the same at all three noise levels, 1 / 10 / 33% (95% intervals overlap)"]


def test_a_config_not_evaluated_leaves_its_statements_pending():
    study = agreeing()
    del study["single_p10_l010"]
    rows = {s: v for s, _, v in paper_statements.statements(study.get)}
    pending = {s for s, v in rows.items() if v.startswith("pending")}
    assert pending == {'single, 10%: correlated noise (L = 0, 0.05", 0.1") lowers every bin shown and macro-only',
                       'single, 10%, L = 0.1": >= 75% first in (1 - 5) x 1e10 M_sun'}
    assert rows['single, 10%, L = 0.1": >= 75% first in (1 - 5) x 1e10 M_sun'] == \
        "pending: single_p10_l010 not evaluated"
    # Of a comparison of three, the two evaluated are shown.
    del study["nsub_p10"]
    measured = {s: m for s, m, _ in paper_statements.statements(study.get)}
    assert measured["nsub: the top bin the same at all three noise levels, 1 / 10 / 33% (95% intervals overlap)"] == \
        "nsub_p01, nsub_p33: 95.0 (92.0 - 98.0) / 93.0 (90.0 - 96.0)"


def test_configs_evaluated_on_different_builders_are_not_compared():
    study = agreeing()
    for config in ("nsub_p01", "nsub_p10", "single_p01"):
        study[config]["data_version"] = "3.0.0"  # the rest were evaluated before the key existed
    rows = {s: (m, v) for s, m, v in paper_statements.statements(study.get)}
    top = "nsub: the top bin the same at all three noise levels, 1 / 10 / 33% (95% intervals overlap)"
    assert rows[top] == ("95.0 (92.0 - 98.0) / 94.0 (91.0 - 97.0) / 93.0 (90.0 - 96.0)",
                         "pending: evaluated on different builders, 3.0.0 (nsub_p01, nsub_p10); "
                         "unrecorded (nsub_p33)")
    assert rows["nsub_p01: >= 75% from (0.5 - 1) x 1e10 M_sun up"][1] == "yes"  # one config: one builder
    assert rows["1% noise: single, nsub and fsub very similar (within 10 points in every bin shown)"][1] == \
        "pending: evaluated on different builders, 3.0.0 (single_p01, nsub_p01); unrecorded (fsub_p01)"
    study["fsub_p01"]["data_version"] = "3.0.0"
    assert dict((s, v) for s, _, v in paper_statements.statements(study.get))[
        "1% noise: single, nsub and fsub very similar (within 10 points in every bin shown)"] == "yes"


def test_results_tables_reads_the_study_and_refuses_a_stand_in(tmp_path, capsys):
    for config, metrics in agreeing().items():
        (tmp_path / config).mkdir()
        (tmp_path / config / "metrics.json").write_text(json.dumps(metrics))
    assert results_tables.main(["--paper", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("| yes |") == len(paper_statements.statements(agreeing().get)) and "**no**" not in out
    assert "Networks at chance where the paper finds signal: none" in out
    assert out.strip().endswith("Evaluated on builder unrecorded (before 3.0.0): " + ", ".join(reproduce.PAPER_CONFIGS))
    # A network at chance on a config with signal is named a failure; the null test is not.
    flat = {**agreeing()["single_p33"], "roc_auc": 0.51}
    (tmp_path / "single_p33" / "metrics.json").write_text(json.dumps(flat))
    assert results_tables.main(["--paper", str(tmp_path)]) == 0
    assert ("Networks at chance where the paper finds signal: **single_p33** (AUC 0.510, 1.7 standard "
            "errors from 0.5): failures") in capsys.readouterr().out
    # An evaluation of another config's network (a stand-in, as for a limit) is not the study's.
    stand_in = {**agreeing()["nsub_p10"], "trained_on": "nsub_p01"}
    (tmp_path / "nsub_p10" / "metrics.json").write_text(json.dumps(stand_in))
    assert results_tables.main(["--paper", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("results_tables: ") and "trained on nsub_p01" in err and err.count("\n") == 1
