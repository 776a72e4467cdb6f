"""benchmarks/limit_at_fpr.py: the reference observers' TPR from the limit's noncentralities."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import limit_at_fpr  # noqa: E402


def test_no_signal_is_found_at_the_false_positive_rate_and_a_strong_one_always():
    for f in (0.1, 0.2):
        assert limit_at_fpr.known_signal_tpr([0.0], f)[0] == pytest.approx(f)
        assert limit_at_fpr.goodness_of_fit_tpr([0.0], f)[0] == pytest.approx(f)
        assert limit_at_fpr.known_signal_tpr([1e4], f)[0] == pytest.approx(1.0)
        assert limit_at_fpr.goodness_of_fit_tpr([1e4], f)[0] == pytest.approx(1.0)
    # One standard deviation above the 10% threshold: Phi(1).
    lam = (stats.norm.isf(0.1) + 1.0) ** 2
    assert limit_at_fpr.known_signal_tpr([lam], 0.1)[0] == pytest.approx(stats.norm.cdf(1.0))


def test_goodness_of_fit_matches_noise_drawn_around_a_signal():
    rng = np.random.default_rng(0)
    dof, lam = 1000, 40.0
    mu = np.zeros(dof)
    mu[:5] = np.sqrt(lam / 5)  # any signal of this norm gives the same chi^2 law
    chi2 = ((rng.normal(size=(10000, dof)) + mu) ** 2).sum(axis=1)
    drawn = np.mean(chi2 > stats.chi2.isf(0.1, dof))
    assert limit_at_fpr.goodness_of_fit_tpr([lam], 0.1, dof)[0] == pytest.approx(drawn, abs=0.015)
    # Far weaker than the known signal at the same lambda: the test spreads its power over dof.
    assert drawn < 0.5 < limit_at_fpr.known_signal_tpr([lam], 0.1)[0]


def test_the_table_puts_both_observers_beside_the_network(tmp_path, capsys):
    metrics = {"substructure_bins": [{"m_low": 1e9, "m_high": 5e9, "tpr_at_fpr": {"0.1": 0.25}},
                                     {"m_low": 5e9, "m_high": 1e10, "tpr_at_fpr": {"0.1": 0.5}}],
               "limit": {"n": 2, "bins": [{"m_low": 1e9, "m_high": 5e9}, {"m_low": 5e9, "m_high": 1e10}],
                         "examples": [{"m_high": 2e9, "delta_chi2_marginal": 0.0},
                                      {"m_high": 4e9, "delta_chi2_marginal": 1e4}]}}
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(metrics))
    assert limit_at_fpr.main([str(path), "--fpr", "0.1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2] == "| 1e+09 - 5e+09 | 2 | 5000 | 55.0 | 55.0 | 25.0 |"  # the mean of 0.1 and 1
    assert lines[-1] == "| 5e+09 - 1e+10 | 0 | - | - | - | 50.0 |"
    # Another network's evaluation of the same split: its columns beside the same limit.
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"substructure_bins": [{"tpr_at_fpr": {"0.1": 0.75}}, {"tpr_at_fpr": {"0.1": 0.9}}]}))
    assert limit_at_fpr.main([str(path), "--fpr", "0.1", "--network", str(other)]) == 0
    assert capsys.readouterr().out.splitlines()[-2:] == ["| 1e+09 - 5e+09 | 2 | 5000 | 55.0 | 55.0 | 75.0 |",
                                                         "| 5e+09 - 1e+10 | 0 | - | - | - | 90.0 |"]
    other.write_text(json.dumps({"split": "validation", "substructure_bins": []}))
    assert limit_at_fpr.main([str(path), "--network", str(other)]) == 1
    assert "another split than the limit's (config None / None, split None / validation" in capsys.readouterr().err
    path.write_text(json.dumps({"substructure_bins": []}))
    assert limit_at_fpr.main([str(path)]) == 1
    assert "lens-evaluate --limit N" in capsys.readouterr().err
