"""benchmarks/version_shift.py: a bin moved outside the old interval is found, and only then exit 1."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import version_shift  # noqa: E402

from training.metrics import wilson_interval  # noqa: E402


def metrics(tprs, version, model_dir="net"):
    edges = [(1e8, 1e9), (1e9, 5e9), (5e9, 1e10)]
    return {"data_version": version, "model_dir": model_dir, "substructure_bins": [
        {"m_low": lo, "m_high": hi, "n": 400, "tpr_at_fpr": {"0.1": t}} for (lo, hi), t in zip(edges, tprs)]}


def test_only_a_bin_outside_the_old_interval_counts(tmp_path, capsys):
    low, high = wilson_interval(80, 400)  # old TPR 0.2 on 400 images
    old = metrics([0.9, 0.2, 0.3], "2.0.0")
    inside = metrics([0.1, high - 0.001, 0.3], "3.0.0")  # the 1e8 bin moved, but it is below 1e9
    outside = metrics([0.9, 0.2, 0.38], "3.0.0")
    rows = version_shift.shifts(old, inside)
    assert [r["bin"] for r in rows] == [(1e9, 5e9), (5e9, 1e10)] and not any(r["moved"] for r in rows)
    assert rows[0]["ci"] == (low, high)
    assert [r["moved"] for r in version_shift.shifts(old, outside)] == [False, True]
    for name, m in (("old", old), ("inside", inside), ("outside", outside)):
        (tmp_path / f"{name}.json").write_text(json.dumps(m))
    assert version_shift.main([str(tmp_path / "old.json"), str(tmp_path / "inside.json")]) == 0
    assert version_shift.main([str(tmp_path / "old.json"), str(tmp_path / "outside.json")]) == 1
    out = capsys.readouterr().out
    assert "old: network net on test data 2.0.0; new: network net on test data 3.0.0" in out
    assert "| 5e+09 - 1e+10 | 30.0 (400) |" in out and "moved |" in out
    (tmp_path / "retrained.json").write_text(json.dumps(metrics([0.9, 0.2, 0.3], "3.0.0", "net2")))
    version_shift.main([str(tmp_path / "old.json"), str(tmp_path / "retrained.json")])
    assert "new: network net2 on test data 3.0.0" in capsys.readouterr().out
