"""Temperature scaling and reliability numbers on hand-made and synthetic predictions."""
import json
import math

import numpy as np
import pytest

from training import calibration


def _overconfident(n=4000, sharpen=3.0, seed=0):
    """Labels drawn from p = sigmoid(z), and the softmax of a model that outputs sigmoid(sharpen z).

    The true temperature that undoes the over-confidence is `sharpen`.
    """
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 1.5, n)
    labels = (rng.random(n) < 1 / (1 + np.exp(-z))).astype(np.int64)
    logit = sharpen * z
    p1 = 1 / (1 + np.exp(-logit))
    return np.stack([1 - p1, p1], axis=1).astype(np.float32), labels


def test_temperature_lowers_validation_nll_of_overconfident_model():
    val_probs, val_labels = _overconfident(seed=1)
    logits = calibration.logits_from_probs(val_probs)
    t = calibration.fit_temperature(logits, val_labels)
    assert t == pytest.approx(3.0, rel=0.15)
    nll_raw = calibration.negative_log_likelihood(logits, val_labels, 1.0)
    nll_cal = calibration.negative_log_likelihood(logits, val_labels, t)
    assert nll_cal < nll_raw - 0.05
    # The fitted T is the minimum: nearby temperatures are no better.
    for other in (t * 0.8, t * 1.25):
        assert calibration.negative_log_likelihood(logits, val_labels, other) > nll_cal
    # And it carries over to unseen data from the same model: a held-out "test" set.
    test_probs, test_labels = _overconfident(seed=2)
    report = calibration.calibration_report(test_probs, test_labels, t)
    assert report["nll_calibrated"] < report["nll_raw"]
    assert report["ece_calibrated"] < report["ece_raw"]
    assert report["ece_calibrated"] < 0.03 < report["ece_raw"]


def test_calibrated_model_keeps_temperature_near_one():
    probs, labels = _overconfident(sharpen=1.0, seed=3)
    t = calibration.fit_temperature(calibration.logits_from_probs(probs), labels)
    assert t == pytest.approx(1.0, abs=0.1)


def test_temperature_scaling_never_flips_a_two_class_decision():
    probs, _ = _overconfident(n=500, seed=4)
    scaled = calibration.apply_temperature(calibration.logits_from_probs(probs), 2.7)
    np.testing.assert_array_equal(scaled[:, 1] > 0.5, probs[:, 1] > 0.5)
    same = calibration.apply_temperature(calibration.logits_from_probs(probs), 1.0)
    np.testing.assert_allclose(same, probs, atol=1e-6)


def test_nll_by_hand_and_saturated_probabilities_stay_finite():
    probs = np.array([[0.8, 0.2], [0.25, 0.75], [1.0, 0.0]])
    labels = np.array([0, 1, 1])  # the last one is a fully confident mistake
    logits = calibration.logits_from_probs(probs)
    expected = -(math.log(0.8) + math.log(0.75) + math.log(1e-12)) / 3
    assert calibration.negative_log_likelihood(logits, labels) == pytest.approx(expected, rel=1e-9)
    assert math.isfinite(calibration.fit_temperature(logits, labels))


def test_reliability_bins_and_ece_by_hand():
    p = np.array([0.05, 0.15, 0.15, 0.95, 1.0, 0.5])
    y = np.array([0, 1, 0, 1, 1, 0])
    bins = calibration.reliability_bins(p, y, n_bins=10)
    assert [b["n"] for b in bins] == [1, 2, 0, 0, 0, 1, 0, 0, 0, 2]
    assert bins[1]["mean_p"] == pytest.approx(0.15)
    assert bins[1]["fraction_positive"] == pytest.approx(0.5)
    assert bins[2]["mean_p"] is None and bins[2]["fraction_positive"] is None
    assert bins[5]["p_low"] == pytest.approx(0.5)  # 0.5 starts a bin: bins are [low, high)
    assert bins[9]["mean_p"] == pytest.approx(0.975)  # p == 1 is in the last bin
    # ECE = (1*|0.05-0| + 2*|0.15-0.5| + 1*|0.5-0| + 2*|0.975-1|) / 6
    expected = (0.05 + 0.7 + 0.5 + 0.05) / 6
    assert calibration.expected_calibration_error(p, y, 10) == pytest.approx(expected)
    assert math.isnan(calibration.expected_calibration_error([], [], 10))


def test_calibration_file_round_trip_and_bad_files(tmp_path):
    assert calibration.read_calibration(tmp_path) is None
    path = calibration.write_calibration(tmp_path, 2.5, {"config": "nsub_p01", "split": "validation",
                                                         "n": 100}, 0.7, 0.6)
    info = calibration.read_calibration(tmp_path)
    assert info["temperature"] == 2.5
    assert info["fitted_on"]["split"] == "validation"
    assert json.loads(path.read_text())["nll_after"] == 0.6
    path.write_text('{"temperature": -1}')
    with pytest.raises(ValueError, match="positive"):
        calibration.read_calibration(tmp_path)
    path.write_text("not json")
    with pytest.raises(ValueError, match="calibration.json"):
        calibration.read_calibration(tmp_path)
