"""lens-evaluate: per-bin accuracy and intervals by hand, and the metrics.json of a real run."""
import json
import math

import numpy as np
import pytest

from training import evaluate, metrics, runs

CONFIG = "single_p01"


# ---------------------------------------------------------------- pure numbers

def test_wilson_interval_known_values():
    # Hand-computed with z = 1.96: centre (k/n + z^2/2n) / (1 + z^2/n), half-width likewise.
    assert metrics.wilson_interval(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-5)
    assert metrics.wilson_interval(0, 10) == pytest.approx((0.0, 0.277539), abs=1e-5)
    assert metrics.wilson_interval(10, 10) == pytest.approx((0.722461, 1.0), abs=1e-5)
    assert metrics.wilson_interval(81, 100) == pytest.approx((0.722212, 0.874852), abs=1e-5)
    assert all(math.isnan(x) for x in metrics.wilson_interval(0, 0))


def test_binned_accuracy_on_hand_made_predictions():
    edges = metrics.MASS_EDGES
    # m_high, p_substructure; all are substructure images (label 1).
    rows = [
        (2e8, 0.2), (3e8, 0.6), (4.9e8, 0.4), (1e8, 0.1),  # bin 0: 1 of 4 right
        (5e8, 0.9),                                         # bin 1 (left edge belongs to it)
        (2e9, 0.7), (3e9, 0.8), (4e9, 0.3),                 # bin 2: 2 of 3
        (1e11, 0.99),                                       # last bin includes its right edge
        (5e7, 0.9), (2e11, 0.9),                            # outside every bin: ignored
        (7e10, 0.5),                                        # p == 0.5 is not substructure
    ]
    m, p = np.array(rows).T
    bins = metrics.binned_accuracy(p, np.ones(len(p), int), m, edges, 0.5, ("m_low", "m_high"))
    assert [(b["m_low"], b["m_high"]) for b in bins] == list(zip(edges[:-1], edges[1:]))
    assert [b["n"] for b in bins] == [4, 1, 3, 0, 0, 2]
    assert [b["k"] for b in bins] == [1, 1, 2, 0, 0, 1]
    assert bins[0]["accuracy"] == 0.25
    assert bins[2]["accuracy"] == pytest.approx(2 / 3)
    assert bins[3]["accuracy"] is None and bins[3]["ci"] is None
    assert bins[0]["ci"] == pytest.approx(list(metrics.wilson_interval(1, 4)))
    # A lower threshold turns the p = 0.4 and 0.3 images into hits, and 0.5 too.
    low = metrics.binned_accuracy(p, np.ones(len(p), int), m, edges, 0.25)
    assert [b["k"] for b in low] == [2, 1, 3, 0, 0, 2]


def test_roc_auc_rank_statistic():
    assert metrics.roc_auc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert metrics.roc_auc([0.5, 0.5, 0.5], [0, 1, 1]) == pytest.approx(0.5)  # ties count half
    assert metrics.roc_auc([0.9, 0.1], [0, 1]) == 0.0
    assert math.isnan(metrics.roc_auc([0.2, 0.3], [1, 1]))


def test_summarize_keeps_macro_only_apart_and_bins_delta_chi2():
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1])
    p = np.array([0.1, 0.2, 0.7, 0.3, 0.2, 0.9, 0.8, 0.6, 0.95])
    m_high = np.array([0, 0, 0, 0, 2e8, 6e8, 2e9, 2e10, 8e10])
    chi2 = np.array([0, 0, 0, 0, 0.5, 3.0, 10.0, 50.0, 1e4])
    s = metrics.summarize(p, labels, m_high, chi2)
    assert s["threshold"] == 0.5 and s["n"] == 9
    assert s["macro_only"]["n"] == 4 and s["macro_only"]["accuracy"] == 0.75
    assert s["macro_only"]["ci"] == pytest.approx(list(metrics.wilson_interval(3, 4)))
    assert [b["n"] for b in s["substructure_bins"]] == [1, 1, 1, 0, 1, 1]
    assert [b["accuracy"] for b in s["substructure_bins"]] == [0.0, 1.0, 1.0, None, 1.0, 1.0]
    assert s["substructure_outside_bins"] == 0
    # Macro-only images (delta_chi2 = 0) must not land in the [0, 1) bin.
    assert [b["n"] for b in s["delta_chi2_bins"]] == [1, 1, 0, 1, 1, 0, 1]
    assert s["delta_chi2_bins"][-1]["high"] == math.inf
    assert s["accuracy"] == pytest.approx(7 / 9)
    # 5 positives x 4 negatives; the positive 0.2 ties one negative and beats one.
    assert s["roc_auc"] == pytest.approx((4 + 4 + 4 + 3 + 1.5) / 20)


def test_tpr_at_fpr_and_auc_per_bin_on_hand_made_scores():
    # 20 macro-only scores 0.00 .. 0.95: at FPR 10% exactly two (0.90, 0.95) may lie above.
    neg = np.arange(20) / 20
    assert metrics.threshold_at_fpr(neg, 0.1) == 0.85
    assert np.mean(neg > metrics.threshold_at_fpr(neg, 0.05)) == 0.05
    assert metrics.threshold_at_fpr(neg, 0.01) == 0.95  # 0.2 allowed: none above
    pos_low = np.array([0.1, 0.5, 0.86, 0.99])  # in (1-5)e8
    pos_high = np.array([0.9, 0.97, 0.98, 0.99, 0.999])  # in (5-10)e10
    p = np.concatenate([neg, pos_low, pos_high])
    labels = np.r_[np.zeros(20), np.ones(9)].astype(int)
    m_high = np.r_[np.zeros(20), np.full(4, 2e8), np.full(5, 7e10)]
    s = metrics.summarize(p, labels, m_high, m_high)
    assert s["fpr_thresholds"] == {"0.01": 0.95, "0.05": 0.9, "0.1": 0.85, "0.2": 0.75}
    low, high = s["substructure_bins"][0], s["substructure_bins"][-1]
    assert low["tpr_at_fpr"] == {"0.01": 0.25, "0.05": 0.25, "0.1": 0.5, "0.2": 0.5}
    assert high["tpr_at_fpr"] == {"0.01": 0.8, "0.05": 0.8, "0.1": 1.0, "0.2": 1.0}
    assert s["substructure_bins"][2]["tpr_at_fpr"] == {"0.01": None, "0.05": None, "0.1": None, "0.2": None}
    aucs = s["roc_auc_by_bin"]
    # (1-5)e8: 0.1 beats 2 negatives (and ties 1), 0.5 beats 10 (ties 1), 0.86 beats 18, 0.99 all 20.
    assert aucs[0]["n"] == 4 and aucs[0]["roc_auc"] == pytest.approx((2.5 + 10.5 + 18 + 20) / 80)
    assert aucs[-1]["roc_auc"] == pytest.approx((18.5 + 20 * 4) / 100)
    assert math.isnan(aucs[2]["roc_auc"]) and aucs[2]["n"] == 0


# ---------------------------------------------------------------- a real run

@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    import tensorflow_datasets as tfds
    import lens_tfds  # noqa: F401
    path = tmp_path_factory.mktemp("tfds")
    builder = tfds.builder(f"substructure/{CONFIG}", data_dir=str(path))
    builder.download_and_prepare(
        download_config=tfds.download.DownloadConfig(max_examples_per_split=6))
    return str(path)


def _save_run(folder, kernel_scale, seed=0):
    """A RUN folder with a Flatten-Dense-softmax network; large `kernel_scale` = over-confident."""
    import keras
    inp = keras.Input((79, 79, 1))
    dense = keras.layers.Dense(2, activation="softmax")
    model = keras.Model(inp, dense(keras.layers.Flatten()(inp)))
    rng = np.random.default_rng(seed)
    dense.set_weights([rng.normal(0, kernel_scale, (79 * 79, 2)).astype("float32"),
                       np.zeros(2, "float32")])
    folder.mkdir(parents=True, exist_ok=True)
    model.save(folder / "model.keras")
    (folder / "run.json").write_text(json.dumps({"config": CONFIG}))
    return model


def _load(data_dir, split):
    import tensorflow_datasets as tfds
    exs = list(tfds.as_numpy(tfds.load(f"substructure/{CONFIG}", data_dir=data_dir, split=split)))
    return {k: np.stack([e[k] for e in exs]) for k in ("image", "label", "m_high", "delta_chi2")}


def test_lens_evaluate_writes_metrics_schema_plots_and_calibration(data_dir, tmp_path, capsys):
    run = tmp_path / "run"
    model = _save_run(run, kernel_scale=50.0)  # logits of order 100: deliberately over-confident
    out = tmp_path / "eval"
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--out", str(out)]) == 0

    written = json.loads((out / "metrics.json").read_text())
    assert written["config"] == CONFIG and written["split"] == "test"
    from lens_tfds.substructure.substructure_dataset_builder import Builder
    assert written["data_version"] == str(Builder.VERSION)  # the evaluated data's builder
    assert written["threshold"] == 0.5
    for key in ("accuracy", "n", "ci"):
        assert key in written["macro_only"]
    assert [(b["m_low"], b["m_high"]) for b in written["substructure_bins"]] == \
        list(zip(metrics.MASS_EDGES[:-1], metrics.MASS_EDGES[1:]))
    for b in written["substructure_bins"] + written["delta_chi2_bins"]:
        assert set(b) >= {"accuracy", "n", "ci"}
        assert (b["ci"] is None) == (b["n"] == 0)
        if b["n"]:
            assert b["ci"][0] <= b["accuracy"] <= b["ci"][1]
    assert [b["low"] for b in written["delta_chi2_bins"]] == list(metrics.DELTA_CHI2_EDGES[:-1])
    assert written["delta_chi2_bins"][-1]["high"] == "inf"
    cal = written["calibration"]
    for key in ("temperature", "ece_raw", "ece_calibrated", "nll_raw", "nll_calibrated",
                "reliability_raw", "reliability_calibrated", "fitted_on"):
        assert key in cal
    assert cal["fitted_on"]["split"] == "validation"
    for name in written["plots"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # The numbers are those of the network on the test split, recomputed here independently.
    test = _load(data_dir, "test")
    p = model.predict(test["image"], verbose=0)[:, 1]
    expected = metrics.summarize(p, test["label"], test["m_high"], test["delta_chi2"])
    assert written["n"] == len(test["label"]) == 6
    assert written["accuracy"] == pytest.approx(expected["accuracy"])
    assert written["macro_only"]["n"] == int((test["label"] == 0).sum())
    assert [b["k"] for b in written["substructure_bins"]] == \
        [b["k"] for b in expected["substructure_bins"]]
    assert sum(b["n"] for b in written["delta_chi2_bins"]) == int(test["label"].sum())
    assert written["blind"] == {"n": 0, "macro_only": 0, "substructure": 0}  # no dense ReLU units

    # Temperature fitted on validation, stored with the model, and lowering the validation NLL.
    stored = json.loads((run / "calibration.json").read_text())
    assert stored["temperature"] == pytest.approx(cal["temperature"])
    assert stored["fitted_on"] == {"config": CONFIG, "split": "validation", "n": 6}
    assert stored["temperature"] > 1.0
    assert stored["nll_after"] < stored["nll_before"]

    # A second evaluation reuses the stored temperature instead of refitting it.
    (run / "calibration.json").write_text(json.dumps({"temperature": 7.0, "fitted_on": "by hand"}))
    out2 = tmp_path / "eval2"
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--out", str(out2),
                          "--config", CONFIG]) == 0
    assert json.loads((out2 / "metrics.json").read_text())["calibration"]["temperature"] == 7.0

    # A calibration fitted for another model.keras (a retrained run) is fitted again.
    (run / "calibration.json").write_text(json.dumps({"temperature": 7.0, "model_sha256": "0" * 64}))
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir,
                          "--out", str(tmp_path / "eval3")]) == 0
    refitted = json.loads((run / "calibration.json").read_text())
    assert refitted["temperature"] == pytest.approx(stored["temperature"])
    assert refitted["model_sha256"] == runs.model_digest(run)

    # `compare` overlays both on one figure, in the --out folder or at a .png path; the old
    # --compare spelling still works and says it is deprecated.
    both = [str(out / "metrics.json"), str(out2 / "metrics.json"), "--labels", "first", "second"]
    capsys.readouterr()
    assert evaluate.main(["compare", *both, "--out", str(tmp_path / "figs")]) == 0
    assert (tmp_path / "figs" / evaluate.COMPARE_FILE).read_bytes()[:4] == b"\x89PNG"
    fig = tmp_path / "cmp" / "fig.png"
    assert evaluate.main(["--compare", *both, "--out", str(fig)]) == 0
    assert fig.read_bytes()[:4] == b"\x89PNG"
    assert "--compare is deprecated; use: lens-evaluate compare" in capsys.readouterr().err


def test_lens_evaluate_with_tta_scores_the_mean_over_the_eight_views_with_its_own_temperature(
        data_dir, tmp_path):
    from training.symmetry import d4_orbit
    run = tmp_path / "run"
    model = _save_run(run, kernel_scale=0.05, seed=3)  # not invariant: each view gives its own p
    out = tmp_path / "eval"
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--out", str(out),
                          "--tta", "d4"]) == 0
    written = json.loads((out / "metrics.json").read_text())
    assert written["tta"] == "d4"
    test = _load(data_dir, "test")
    views = [model.predict(v, verbose=0)[:, 1] for v in d4_orbit(test["image"])]
    assert np.ptp(views, axis=0).max() > 1e-3
    expected = metrics.summarize(np.mean(views, axis=0), test["label"], test["m_high"], test["delta_chi2"])
    assert written["roc_auc"] == pytest.approx(expected["roc_auc"])
    assert written["fpr_thresholds"] == pytest.approx(expected["fpr_thresholds"])
    # Its temperature is fitted on the averaged validation outputs and kept apart from the plain one.
    assert (run / "calibration_d4.json").is_file() and not (run / "calibration.json").exists()
    val = _load(data_dir, "validation")
    from training import calibration
    mean_probs = np.mean([model.predict(v, verbose=0) for v in d4_orbit(val["image"])], axis=0)
    logits = calibration.logits_from_probs(mean_probs)
    assert json.loads((run / "calibration_d4.json").read_text())["temperature"] == pytest.approx(
        calibration.fit_temperature(logits, val["label"]), rel=1e-4)
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--out", str(tmp_path / "plain")]) == 0
    assert json.loads((tmp_path / "plain" / "metrics.json").read_text())["tta"] == "none"
    assert (run / "calibration.json").is_file()


def test_lens_evaluate_counts_the_images_a_network_is_blind_to(data_dir, tmp_path):
    import keras
    import models
    keras.utils.set_random_seed(0)
    model = models.build_model("paper_cnn")
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"config": CONFIG}))
    model.save(run / "model.keras")
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--out", str(tmp_path / "a")]) == 0
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["blind"]["n"] == 0
    # dense2 off in every unit for every image: all six test images get one constant p.
    kernel, bias = model.get_layer("dense2").get_weights()
    model.get_layer("dense2").set_weights([kernel, np.full_like(bias, -1e6)])
    model.save(run / "model.keras")
    (run / "calibration.json").unlink()
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--out", str(tmp_path / "b")]) == 0
    labels = _load(data_dir, "test")["label"]
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["blind"] == {
        "n": 6, "macro_only": int((labels == 0).sum()), "substructure": int((labels == 1).sum())}


def test_lens_evaluate_errors_are_one_clear_line(data_dir, tmp_path, capsys, monkeypatch):
    assert evaluate.main(["--model_dir", str(tmp_path / "nowhere"), "--data_dir", data_dir]) == 2
    assert "no such folder" in capsys.readouterr().err

    run = tmp_path / "run"
    _save_run(run, kernel_scale=1e-3)
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--config", "nsub_p33",
                          "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "config 'nsub_p33' is not built" in err and "tfds build" in err
    assert "Traceback" not in err

    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert evaluate.main(["compare", str(bad), "--out", str(tmp_path / "f.png")]) == 2
    assert "not a lens-evaluate metrics.json" in capsys.readouterr().err

    # Without --model_dir and nothing shipped: say so, and do not evaluate anything.
    monkeypatch.setattr(runs, "shipped_dir", lambda config=runs.DEFAULT_SHIPPED: tmp_path / "none")
    assert evaluate.main(["--data_dir", data_dir]) == 2
    assert "no network 'nsub_p01' is shipped" in capsys.readouterr().err


def test_run_config_reads_both_run_json_layouts(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"config": "nsub_p10"}))
    assert runs.run_config(tmp_path) == "nsub_p10"
    # lens-fit records its arguments under "args".
    (tmp_path / "run.json").write_text(json.dumps({"status": "finished",
                                                   "args": {"config": "fsub_p33"}}))
    assert runs.run_config(tmp_path) == "fsub_p33"
    (tmp_path / "run.json").write_text("[]")
    assert runs.run_config(tmp_path) is None


def test_limit_curve_counts_the_fraction_above_each_level_per_bin():
    m_high = [2e8, 3e8, 4e8, 2e9, 6e10, 1e11]
    chi2 = [10.0, 30.0, 200.0, 25.0, 99.9, 100.0]
    curve = metrics.limit_curve(m_high, chi2)
    assert curve["n"] == 6 and [b["n"] for b in curve["bins"]] == [3, 0, 1, 0, 0, 2]
    first, empty, third, *_, last = curve["bins"]
    assert (first["m_low"], first["m_high"]) == (1e8, 5e8)
    assert first["frac_ge_25"] == pytest.approx(2 / 3) and first["frac_ge_100"] == pytest.approx(1 / 3)
    assert empty["frac_ge_25"] is None and empty["frac_ge_100"] is None
    assert third["frac_ge_25"] == 1.0 and third["frac_ge_100"] == 0.0  # >= 25 counts
    assert last["frac_ge_25"] == 1.0 and last["frac_ge_100"] == 0.5  # 1e11 is in the closed last bin


def test_limit_fits_the_first_substructure_images_of_the_split(data_dir, tmp_path, capsys):
    run = tmp_path / "run"
    _save_run(run, kernel_scale=1e-3)
    assert evaluate.main(["--model_dir", str(run), "--data_dir", data_dir, "--split", "test",
                          "--limit", "2", "--out", str(tmp_path / "eval")]) == 0
    assert "limit 2/2" in capsys.readouterr().err  # progress
    written = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    limit = written["limit"]
    import tensorflow_datasets as tfds
    from lens_tfds.example import example_seed
    stored = {int(e["seed"]): e for e in tfds.as_numpy(tfds.load(
        f"substructure/{CONFIG}", data_dir=data_dir, split="test"))}  # stored in hashed order
    assert limit["n"] == 2 and sum(b["n"] for b in limit["bins"]) == 2
    for row, index in zip(limit["examples"], (1, 3)):  # odd indices are the substructure images
        ex = stored[example_seed("test", index)]
        assert row["index"] == index and ex["label"] == 1
        assert row["m_high"] == pytest.approx(ex["m_high"])
        assert row["delta_chi2"] == pytest.approx(ex["delta_chi2"], rel=1e-5)
        assert 0 <= row["delta_chi2_marginal"] <= row["delta_chi2"] * (1 + 1e-5)
        # the network on the stored image, beside the evidence no smooth model explains
        assert row["p_substructure"] == pytest.approx(
            float(runs.load_model(run).predict(ex["image"][None], verbose=0)[0, 1]), abs=1e-6)
    chi2 = [r["delta_chi2_marginal"] for r in limit["examples"]]
    assert limit == {**metrics.limit_curve([r["m_high"] for r in limit["examples"]], chi2),
                     "examples": limit["examples"],
                     "network_by_delta_chi2_marginal": metrics.jsonable(metrics.rates_above(
                         [r["p_substructure"] for r in limit["examples"]], chi2,
                         metrics.DELTA_CHI2_EDGES, written["fpr_thresholds"]))}

    # Another network takes the same limit from that metrics.json without fitting again.
    other = tmp_path / "other"
    _save_run(other, kernel_scale=1.0, seed=1)
    assert evaluate.main(["--model_dir", str(other), "--data_dir", data_dir, "--split", "test",
                          "--limit_from", str(tmp_path / "eval" / "metrics.json"),
                          "--out", str(tmp_path / "eval_other")]) == 0
    assert "marginal ideal observer" not in capsys.readouterr().err  # nothing fitted
    again = json.loads((tmp_path / "eval_other" / "metrics.json").read_text())["limit"]
    assert [{k: e[k] for k in ("index", "delta_chi2_marginal")} for e in again["examples"]] == \
        [{k: e[k] for k in ("index", "delta_chi2_marginal")} for e in limit["examples"]]
    assert again["bins"] == limit["bins"]
    assert [e["p_substructure"] for e in again["examples"]] != [e["p_substructure"] for e in limit["examples"]]
    # a limit of another split is refused
    assert evaluate.main(["--model_dir", str(other), "--data_dir", data_dir, "--split", "validation",
                          "--limit_from", str(tmp_path / "eval" / "metrics.json"),
                          "--out", str(tmp_path / "eval_bad")]) == 2
    assert f"its limit is for {CONFIG} test, not {CONFIG} validation" in capsys.readouterr().err


def test_comparison_table_puts_networks_side_by_side():
    results = {"independent": {"val_auc": [0.5054, 0.51604], "tpr_at_fpr_0.1": [0.11, None, 0.5, 0, 1, 0.399]},
               "paired": {"val_auc": [0.5093], "tpr_at_fpr_0.1": [0.113] * 6}}
    lines = metrics.comparison_table(results, "arm").splitlines()
    assert lines[:2] == ["epoch  independent       paired", "    0       0.5054       0.5093"]
    assert lines[2:4] == ["", "TPR % at FPR 10% per m_high bin (validation)"]  # common epochs only
    assert lines[4].split() == ["arm", "1e+08-5e+08", "5e+08-1e+09", "1e+09-5e+09", "5e+09-1e+10",
                                "1e+10-5e+10", "5e+10-1e+11"]
    assert lines[5].split() == ["independent", "11.0", "-", "50.0", "0.0", "100.0", "39.9"]
    assert lines[6].split()[0] == "paired" and len(lines) == 7
