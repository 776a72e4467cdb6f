"""benchmarks/test_time_symmetry.py: each network's row and the ensemble's, from cached outputs."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import test_time_symmetry as tts  # noqa: E402


def test_rows_of_each_network_and_of_their_mean_from_the_cache(tmp_path, capsys):
    # 20 macro-only images at 0.00 .. 0.95: thresholds 0.85 at FPR 10%, 0.75 at 20%.
    neg = np.arange(20) / 20
    a = np.r_[neg, 0.9, 0.96, 0.5, 0.2]
    b = np.r_[neg, 0.2, 0.96, 0.96, 0.8]
    label = np.r_[np.zeros(20), np.ones(4)].astype(int)
    m_high = np.r_[np.zeros(20), np.full(4, 2e9)]
    cache = tmp_path / "probs.npz"
    np.savez(cache, **{"a|none": a, "a|d4": b, "b|none": b, "b|d4": b}, label=label, m_high=m_high)
    # Everything comes from the cache: the RUN folders are never opened.
    assert tts.main(["nowhere/a", "nowhere/b", "--data_dir", "unused", "--cache", str(cache)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "TPR % at FPR 10% / 20% per m_high bin (M_sun); 24 images"
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in lines[4:]}
    assert list(rows) == ["a, none", "a, d4", "b, none", "b, d4", "mean of 2, none", "mean of 2, d4"]
    assert rows["a, none"][3] == "50.0 / 50.0" and rows["b, none"][3] == "50.0 / 75.0"
    # The mean: 0.55, 0.96, 0.73, 0.5 against the same macro-only scores.
    assert rows["mean of 2, none"][3] == "25.0 / 25.0" and rows["mean of 2, d4"][3] == "50.0 / 75.0"
    assert rows["a, none"][1] == "- / -"  # an empty bin


def test_the_gain_of_d4_is_a_paired_difference_with_its_bootstrap_interval(tmp_path, capsys):
    rng = np.random.default_rng(0)
    label = np.r_[np.zeros(200), np.ones(200)].astype(int)
    m_high = np.r_[np.zeros(200), np.full(200, 2e9)]
    plain = rng.uniform(size=400)
    better = plain + 0.5 * label  # every positive moved up: a clear gain
    cache = tmp_path / "probs.npz"
    np.savez(cache, **{"a|none": plain, "a|d4": better, "b|none": plain, "b|d4": plain},
             label=label, m_high=m_high)
    assert tts.main(["x/a", "x/b", "--data_dir", "-", "--cache", str(cache), "--bootstrap", "50"]) == 0
    out = capsys.readouterr().out.split("d4 minus plain")[1].splitlines()
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in out if line[:4] in ("| a ", "| b ")}
    assert rows["b"][:2] == ["+0.000 [+0.000, +0.000]", "+0.0 [+0.0, +0.0]"]  # d4 = plain: no gain at all
    auc_gain, low, high = (float(x.strip("[],")) for x in rows["a"][0].split())
    assert 0.2 < low < auc_gain < high
