"""benchmarks/recipe_search.py on a tiny build: two candidates under one protocol, resumable."""
import json
import sys
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import recipe_search  # noqa: E402

from conftest import TINY_CONFIG  # noqa: E402


def test_two_candidates_train_on_the_same_images_and_rank_on_validation(tiny_data_dir, tmp_path, capsys):
    out = tmp_path / "search"
    argv = ["--config", TINY_CONFIG, "--data_dir", tiny_data_dir, "--out", str(out), "--train_examples", "12",
            "--epochs", "1", "--candidates", "paper", "cut_1e9"]
    recipe_search.main(argv)
    printed = capsys.readouterr().out
    for name in ("paper", "cut_1e9"):
        run = json.loads((out / name / "run" / "run.json").read_text())
        assert run["args"]["train_examples"] == 12 and run["args"]["seed"] == 0
        metrics = json.loads((out / name / "eval" / "metrics.json").read_text())
        assert metrics["split"] == "validation" and metrics["n"] == 16  # the whole validation split
        assert json.loads((out / name / "speed.json").read_text())["images_per_s"] > 0
    assert json.loads((out / "cut_1e9" / "run" / "run.json").read_text())["args"]["min_train_m_high"] == 1e9
    # what an epoch trains on: the first 12 images, less the positives below the cut
    rows = list(tfds.as_numpy(tfds.load(f"substructure/{TINY_CONFIG}", split="train[:12]",
                                        data_dir=tiny_data_dir)))
    labels = np.array([r["label"] for r in rows])
    m_high = np.array([r["m_high"] for r in rows])
    args = recipe_search.main.__globals__["argparse"].Namespace(
        config=TINY_CONFIG, data_dir=tiny_data_dir, train_examples=12, out=out)
    assert recipe_search.train_images("paper", args) == 12
    assert recipe_search.train_images("cut_1e9", args) == int(np.sum((labels == 0) | (m_high >= 1e9))) < 12
    table = printed.strip().splitlines()[-4:]
    assert table[0].startswith("| candidate |") and {table[2].split(" | ")[0], table[3].split(" | ")[0]} == {
        "| paper", "| cut_1e9"}
    # done candidates are not trained again
    recipe_search.main(argv)
    again = capsys.readouterr().out
    assert "paper: done" in again and "cut_1e9: done" in again and "lens-fit" not in again


def test_a_curriculum_is_a_chain_of_runs_each_from_the_best_network_before(tiny_data_dir, tmp_path, capsys):
    out = tmp_path / "search"
    recipe_search.main(["--config", TINY_CONFIG, "--data_dir", tiny_data_dir, "--out", str(out),
                        "--train_examples", "12", "--epochs", "5", "--candidates", "curriculum"])
    runs = [json.loads((out / "curriculum" / f / "run.json").read_text()) for f in ("stage0", "stage1", "run")]
    # the cut falls 1e10, 3e9, 1e9 over 1 + 1 + 3 of the 5 epochs; each stage starts from the one before
    assert [(r["args"]["min_train_m_high"], r["args"]["epochs"]) for r in runs] == [(1e10, 1), (3e9, 1), (1e9, 3)]
    assert [r["args"]["init_model"] for r in runs] == [
        None, str(out / "curriculum" / "stage0" / "model.keras"), str(out / "curriculum" / "stage1" / "model.keras")]
    assert all(r["status"] == "finished" for r in runs)
    assert json.loads((out / "curriculum" / "speed.json").read_text())["epochs_timed"] == 5
    assert json.loads((out / "curriculum" / "eval" / "metrics.json").read_text())["split"] == "validation"
