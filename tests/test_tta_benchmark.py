"""benchmarks/test_time_symmetry.py: each network's row and the ensemble's, from cached outputs."""
import sys
from pathlib import Path

import numpy as np
import pytest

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


def test_only_the_networks_the_cache_lacks_are_predicted_and_then_kept(tmp_path, monkeypatch, capsys):
    label, m_high = np.array([0, 0, 1, 1]), np.array([0, 0, 2e9, 3e10])
    cache = tmp_path / "probs.npz"
    np.savez(cache, **{"a|none": np.r_[0.1, 0.2, 0.3, 0.4], "a|d4": np.r_[0.1, 0.2, 0.3, 0.5]},
             label=label, m_high=m_high)
    opened, predicted = [], []
    monkeypatch.setattr(tts.runs, "load_model", lambda run, compile: opened.append(run.name) or run.name)

    def predict(model, config, data_dir, split, tta):
        predicted.append((model, tta))
        p = np.r_[0.0, 0.1, 0.9, 0.8] if tta == "none" else np.r_[0.0, 0.1, 0.95, 0.85]
        return {"probs": np.c_[1 - p, p], "label": label, "m_high": m_high}

    monkeypatch.setattr(tts, "predict_split", predict)
    assert tts.main(["x/a", "x/b", "--data_dir", "-", "--cache", str(cache)]) == 0
    assert opened == ["b"] and predicted == [("b", "none"), ("b", "d4")]
    held = np.load(cache)
    assert sorted(held.files) == ["a|d4", "a|none", "b|d4", "b|none", "label", "m_high"]  # x/ holds no models
    np.testing.assert_allclose(held["a|d4"], [0.1, 0.2, 0.3, 0.5])
    np.testing.assert_allclose(held["b|d4"], [0.0, 0.1, 0.95, 0.85])
    capsys.readouterr()
    assert tts.main(["x/a", "x/b", "--data_dir", "-", "--cache", str(cache)]) == 0
    assert opened == ["b"]  # a second run only prints

    # Another split's images in the cache: refused, and the cache is left as it was.
    other = tmp_path / "other.npz"
    np.savez(other, **{"a|none": np.zeros(4), "a|d4": np.zeros(4)}, label=1 - label, m_high=m_high)
    with pytest.raises(SystemExit, match="another split"):
        tts.main(["x/a", "x/b", "--data_dir", "-", "--cache", str(other)])
    assert sorted(np.load(other).files) == ["a|d4", "a|none", "label", "m_high"]


def test_a_cached_label_of_another_network_is_refused(tmp_path, capsys):
    label, m_high = np.array([0, 1]), np.array([0, 2e9])
    run = tmp_path / "a"
    run.mkdir()
    (run / "model.keras").write_bytes(b"one network")
    cache = tmp_path / "probs.npz"
    np.savez(cache, **{"a|none": np.r_[0.1, 0.9], "a|d4": np.r_[0.1, 0.8]}, label=label, m_high=m_high)
    # A cache from before digests were kept is trusted, and then keeps the network's digest.
    assert tts.main([str(run), "--data_dir", "-", "--cache", str(cache)]) == 0
    assert str(np.load(cache)["a|sha256"]) == tts.runs.model_digest(run)
    (run / "model.keras").write_bytes(b"another network")
    with pytest.raises(SystemExit, match="outputs of another network as 'a'"):
        tts.main([str(run), "--data_dir", "-", "--cache", str(cache)])
    capsys.readouterr()


def test_versus_is_each_network_and_the_mean_minus_the_reference(tmp_path, capsys):
    rng = np.random.default_rng(1)
    label = np.r_[np.zeros(200), np.ones(200)].astype(int)
    m_high = np.r_[np.zeros(200), np.full(200, 2e9)]
    ref = rng.uniform(size=400)
    cache = tmp_path / "probs.npz"
    np.savez(cache, **{"ref|none": ref, "ref|d4": ref, "same|none": ref, "same|d4": ref,
                       "up|none": ref + 0.5 * label, "up|d4": ref + 0.5 * label},
             label=label, m_high=m_high)
    argv = ["x/ref", "x/same", "x/up", "--data_dir", "-", "--cache", str(cache), "--bootstrap", "40"]
    assert tts.main([*argv, "--versus", "ref"]) == 0
    out = capsys.readouterr().out.split("minus ref at the same tta")[1].splitlines()
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in out if line.startswith("| ")}
    assert list(rows)[1:] == ["same, none", "up, none", "mean of 3, none", "same, d4", "up, d4", "mean of 3, d4"]
    assert rows["same, d4"][:2] == ["+0.000 [+0.000, +0.000]", "+0.0 [+0.0, +0.0]"]
    for name in ("up, none", "mean of 3, d4"):
        auc_gain, low, high = (float(x.strip("[],")) for x in rows[name][0].split())
        assert 0 < low < auc_gain < high
    with pytest.raises(SystemExit):  # a reference that is not one of the networks
        tts.main([*argv, "--versus", "nobody"])
