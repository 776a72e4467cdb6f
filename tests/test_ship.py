"""scripts/ship.py: a finished run becomes a shipped folder the tools use; anything else is refused."""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import ship  # noqa: E402

from conftest import TINY_CONFIG  # noqa: E402


@pytest.fixture(scope="module")
def network(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    """paper_cnn after one Adam step, saved with its optimizer state as lens-fit saves it: (its
    model.keras, its probabilities on a fixed batch, that batch). Trained once for every run here."""
    from training import fit
    model = fit.compile_model("paper_cnn", 1e-3)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(8, 79, 79, 1)).astype("float32")
    model.fit(x, np.arange(8) % 2, epochs=1, verbose=0)
    path = tmp_path_factory.mktemp("network") / "model.keras"
    model.save(path)
    return path, model.predict(x, verbose=0), x


def _run(folder: Path, status: str, network) -> tuple[np.ndarray, np.ndarray]:
    """A lens-fit-like RUN folder holding `network`'s model.keras. Returns (its probabilities on a
    fixed batch, that batch)."""
    path, probs, x = network
    folder.mkdir(parents=True)
    shutil.copyfile(path, folder / "model.keras")
    (folder / "run.json").write_text(json.dumps(
        {"status": status, "args": {"config": TINY_CONFIG, "model": "paper_cnn"}}))
    (folder / "metrics.csv").write_text("epoch,loss,val_accuracy\n0,1.39,0.5\n")
    return probs, x


def test_a_finished_run_ships_with_its_calibration_and_test_metrics(tiny_data_dir, tmp_path, network):
    from training import runs
    probs, x = _run(tmp_path / "run", "finished", network)
    dest = ship.ship(tmp_path / "run", tiny_data_dir, tmp_path / "shipped" / TINY_CONFIG)
    assert sorted(p.name for p in dest.iterdir()) == sorted(ship.SHIPPED_FILES)
    assert [p.name for p in dest.parent.iterdir()] == [TINY_CONFIG]  # no staging folder left
    # the optimizer state is gone, the network is the same
    assert (dest / "model.keras").stat().st_size < 0.6 * (tmp_path / "run" / "model.keras").stat().st_size
    np.testing.assert_allclose(runs.load_model(dest).predict(x, verbose=0), probs, atol=1e-6)
    calibration = json.loads((dest / "calibration.json").read_text())
    assert calibration["model_sha256"] == runs.model_digest(dest)
    assert calibration["fitted_on"] == {"config": TINY_CONFIG, "split": "validation", "n": 16}
    assert (dest / "metrics.csv").read_text() == (tmp_path / "run" / "metrics.csv").read_text()
    metrics = json.loads((dest / "metrics.json").read_text())
    assert (metrics["split"], metrics["n"], metrics["model_dir"]) == ("test", 16, str(dest))


def test_an_unfinished_run_is_refused_and_the_shipped_folder_kept(tmp_path, capsys, network):
    _run(tmp_path / "run", "running", network)
    dest = tmp_path / "shipped" / TINY_CONFIG
    dest.mkdir(parents=True)
    (dest / "model.keras").write_text("the network shipped before")
    assert ship.main([str(tmp_path / "run"), "--data_dir", str(tmp_path), "--dest", str(dest)]) == 1
    assert "'running', not finished" in capsys.readouterr().err
    assert [p.name for p in dest.parent.iterdir()] == [TINY_CONFIG]
    assert (dest / "model.keras").read_text() == "the network shipped before"


def test_a_folder_without_a_network_or_its_history_is_refused(tmp_path, capsys, network):
    assert ship.main([str(tmp_path), "--data_dir", str(tmp_path)]) == 1
    assert "no model.keras" in capsys.readouterr().err
    _run(tmp_path / "run", "finished", network)
    (tmp_path / "run" / "metrics.csv").unlink()
    assert ship.main([str(tmp_path / "run"), "--data_dir", str(tmp_path)]) == 1
    assert "has no metrics.csv, the training history" in capsys.readouterr().err
