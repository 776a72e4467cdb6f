"""The network shipped in the package: present, complete, and used by the tools out of the box."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import tensorflow_datasets as tfds

import lens_tfds
from training import evaluate, metrics, predict, runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from reproduce import config_of  # noqa: E402  (a network beyond the paper's recipe trains on a config)
from ship import MAX_BYTES  # noqa: E402


@pytest.fixture(scope="module")
def shipped():
    run = runs.shipped_dir()
    if not (run / runs.MODEL_FILE).is_file():
        pytest.fail(f"no network shipped at {run}: the package must carry the nsub_p01 network")
    return run


def test_shipped_run_is_the_papers_network_with_its_temperature(shipped):
    # config, calibration digest and test metrics: test_every_shipped_network_... below
    assert runs.run_config(shipped) == "nsub_p01"
    model = runs.load_model(shipped)
    assert sum(int(np.prod(w.shape)) for w in model.trainable_weights) == 195_103
    assert 0.1 < json.loads((shipped / "calibration.json").read_text())["temperature"] < 10
    written = json.loads((shipped / "metrics.json").read_text())
    assert [b["m_low"] for b in written["substructure_bins"]] == [1e8, 5e8, 1e9, 5e9, 1e10, 5e10]


@pytest.mark.parametrize("name", runs.shipped_networks())
def test_every_shipped_network_is_its_configs_complete_and_small(name):
    run = runs.shipped_dir(name)
    assert runs.run_config(run) == config_of(name)
    assert (run / runs.MODEL_FILE).stat().st_size < MAX_BYTES
    calibration = json.loads((run / "calibration.json").read_text())
    assert calibration["model_sha256"] == runs.model_digest(run)
    written = json.loads((run / "metrics.json").read_text())
    assert written["config"] == config_of(name) and written["split"] == "test" and written["n"] == 10_000


def test_lens_predict_without_model_dir_uses_the_shipped_network(shipped, tmp_path, capsys):
    images = np.stack([lens_tfds.generate_example("nsub_p01", "test", i)["image"][..., 0] for i in range(4)])
    np.save(tmp_path / "four.npy", images)
    assert predict.main([str(tmp_path / "four.npy")]) == 0
    captured = capsys.readouterr()
    assert "using the shipped nsub_p01 network" in captured.err
    p = [float(line.split("\t")[2]) for line in captured.out.splitlines()]
    assert len(p) == 4 and all(0.0 <= v <= 1.0 for v in p)
    # one known prediction of the shipped model.keras (sha256 5442727f..., trained on 3.0.0) on
    # builder 3.0.0's test image 1 (m_high 4.7e8 M_sun) at T = 1.3412; a newly shipped network or
    # builder must update it
    assert p[1] == pytest.approx(0.669364, abs=1e-4)
    # the same numbers as the network itself, through the stored temperature
    t = json.loads((shipped / "calibration.json").read_text())["temperature"]
    expected, _ = predict.predict_probabilities(runs.load_model(shipped), images[..., None], t)
    np.testing.assert_allclose(p, expected, atol=1e-4)


def test_lens_predict_names_the_images_a_shipped_network_is_blind_to(tmp_path, capsys):
    # nsub_p33's network (trained on builder 3.0.0) turns a whole dense layer off for 2.9% of its
    # test images; of test images 49 - 68, those at 49 and 67 are two, each with another layer off,
    # so each gets that layer's constant. A newly shipped nsub_p33 must update them.
    images = np.stack([lens_tfds.generate_example("nsub_p33", "test", i)["image"] for i in range(49, 69)])
    np.save(tmp_path / "stack.npy", images)
    assert predict.main(["--network", "nsub_p33", "--no_calibration", str(tmp_path / "stack.npy")]) == 0
    out, err = capsys.readouterr()
    p = np.array([float(line.split("\t")[2]) for line in out.splitlines()])
    blind = [line for line in err.splitlines() if "blind" in line]
    blind_at, constants = [0, 18], [0.421822, 0.455931]
    assert len(blind) == 1 and "image 0, 18 of 20" in blind[0] and "(0.421822, 0.455931)" in blind[0]
    np.testing.assert_allclose(p[blind_at], constants, atol=1e-6)
    for c in constants:  # a live unit moves p, if only a little
        assert np.all(np.abs(np.delete(p, blind_at) - c) > 1e-4)


def test_lens_evaluate_without_model_dir_uses_the_shipped_network(shipped, tiny_data_dir, tmp_path, capsys):
    calibration_file = shipped / "calibration.json"
    stored = calibration_file.read_bytes()
    out = tmp_path / "eval"
    assert evaluate.main(["--config", "single_p01", "--data_dir", tiny_data_dir, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"using the shipped nsub_p01 network at {shipped}" in err
    # its own temperature, which matches its model.keras: nothing refitted or written into the package
    assert "fitted" not in err and calibration_file.read_bytes() == stored
    written = json.loads((out / "metrics.json").read_text())
    assert written["model_dir"] == str(shipped) and written["trained_on"] == "nsub_p01"
    assert written["calibration"]["temperature"] == json.loads(stored)["temperature"]
    # the numbers are the shipped network's on the tiny test split
    test = tfds.as_numpy(tfds.load("substructure/single_p01", data_dir=tiny_data_dir, split="test",
                                   batch_size=-1))
    p = runs.load_model(shipped).predict(test["image"], verbose=0)[:, 1]
    assert written["n"] == len(p) == len(test["label"]) > 0
    assert written["accuracy"] == pytest.approx(np.mean((p > 0.5) == test["label"]))
    assert written["roc_auc"] == pytest.approx(metrics.roc_auc(p, test["label"]), abs=1e-6)
