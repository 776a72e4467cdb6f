"""Choosing a network: lens-predict --list / --network, lens-evaluate --network, --out folders."""
import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from training import predict, runs


pytestmark = pytest.mark.slow  # builds datasets or starts processes


def lens_predict(*argv):
    return subprocess.run([sys.executable, "-m", "training.predict", *argv],
                          capture_output=True, text=True, timeout=300)


def test_list_shows_every_shipped_network_with_its_test_metrics():
    result = lens_predict("--list")
    assert result.returncode == 0, result.stderr
    names = runs.shipped_networks()
    assert runs.DEFAULT_SHIPPED in names
    lines = result.stdout.splitlines()[1:]
    assert [line.split()[0] for line in lines] == names
    split = result.stdout.splitlines()[0].index("split")  # the columns line up under their heads
    assert all(line[split:split + 5] == "test " for line in lines)
    metrics = json.loads((runs.shipped_dir(runs.DEFAULT_SHIPPED) / "metrics.json").read_text())
    default = next(line for line in lines if line.startswith(runs.DEFAULT_SHIPPED + " "))
    fields = default.split()
    assert fields[3] == metrics["split"] and int(fields[4]) == metrics["n"]
    assert float(fields[5]) == pytest.approx(metrics["accuracy"], abs=5e-4)
    assert float(fields[6]) == pytest.approx(metrics["roc_auc"], abs=5e-4)
    assert default.endswith("(default)")
    # The last two columns: the builder versions of the data trained on and evaluated on, as the
    # network's run.json and metrics.json say them ("-" where they do not).
    assert result.stdout.splitlines()[0].split()[-4:] == ["trained", "on", "evaluated", "on"]
    for name, line in zip(names, lines):
        said = [json.loads((runs.shipped_dir(name) / f).read_text()).get("data_version") or "-"
                for f in ("run.json", "metrics.json")]
        assert line.split()[8:10] == said, line


def test_network_by_name_and_out_folder_or_csv(tmp_path):
    images = np.random.default_rng(0).normal(1.0, 0.1, size=(3, 79, 79)).astype("float32")
    np.save(tmp_path / "stack.npy", images)
    by_name = lens_predict("--network", runs.DEFAULT_SHIPPED, str(tmp_path / "stack.npy"),
                           "--out", str(tmp_path / "folder"))
    assert by_name.returncode == 0, by_name.stderr
    assert f"using the shipped {runs.DEFAULT_SHIPPED} network" in by_name.stderr
    with open(tmp_path / "folder" / predict.PREDICTIONS_FILE, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["index"]) for r in rows] == [0, 1, 2]
    printed = [float(line.split("\t")[2]) for line in by_name.stdout.splitlines()]
    np.testing.assert_allclose([float(r["p_substructure"]) for r in rows], printed)
    assert all(0.0 <= p <= 1.0 for p in printed)

    default = lens_predict(str(tmp_path / "stack.npy"), "--out", str(tmp_path / "p.csv"))
    assert default.returncode == 0, default.stderr
    with open(tmp_path / "p.csv", newline="") as f:  # the default is the same network
        assert [float(r["p_substructure"]) for r in csv.DictReader(f)] == pytest.approx(printed)


@pytest.mark.parametrize("argv, message", [
    (["--network", "no_such_net", "x.npy"], "no network 'no_such_net' is shipped"),
    (["--network", runs.DEFAULT_SHIPPED, "--model_dir", ".", "x.npy"], "not both"),
    ([], "give FILE(s) to classify, or --list"),
])
def test_bad_network_choices_are_refused(argv, message):
    result = lens_predict(*argv)
    assert result.returncode == 2 and message in result.stderr, result.stderr


def test_evaluate_refuses_an_unknown_network(tmp_path):
    result = subprocess.run([sys.executable, "-m", "training.evaluate", "--network", "no_such_net",
                             "--data_dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and "no network 'no_such_net' is shipped" in result.stderr


def test_the_tools_image_shape_is_the_networks():
    import models
    assert predict.IMAGE_SHAPE == tuple(models.INPUT_SHAPE[:2])
