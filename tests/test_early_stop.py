"""benchmarks/early_stop.py: a replayed first phase stops where the patience says, at a known cost."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import early_stop  # noqa: E402


def write_run(folder: Path, acc):
    folder.mkdir(parents=True)
    rows = ["epoch,accuracy,learning_rate,loss,val_accuracy,val_loss"]
    rows += [f"{e},0.5,0.001,0.7,{a},0.69" for e, a in enumerate(acc)]
    (folder / "metrics.csv").write_text("\n".join(rows) + "\n")


def test_stop_epoch_and_cost_on_a_known_history():
    acc = [0.50, 0.55, 0.54, 0.54, 0.56, 0.55, 0.55, 0.55, 0.60]
    # best 0.55 at epoch 1, then two epochs without better: stops after epoch 3 (4 epochs run)
    assert early_stop.stop_epoch(acc, 2) == 4
    assert early_stop.cost(acc, 2) == (4, 5, pytest.approx(5.0))  # 0.60 never reached: 5 points lost
    # patience 3 reaches 0.56 at epoch 4, then stops after epoch 7
    assert early_stop.cost(acc, 3) == (8, 1, pytest.approx(4.0))
    assert early_stop.cost(acc, 4) == (9, 0, 0.0)
    assert early_stop.choose({2: [5.0, 0.0], 3: [0.4, 0.1], 4: [0.0, 0.0]}, 0.5) == 3
    assert early_stop.choose({2: [5.0]}, 0.5) is None


def test_the_table_covers_every_run_and_names_the_patience(tmp_path, capsys):
    write_run(tmp_path / "a", [0.5, 0.6, 0.6, 0.6, 0.6, 0.6])
    write_run(tmp_path / "b", [0.5, 0.51, 0.5, 0.5, 0.52, 0.5])
    assert early_stop.main(["--runs", str(tmp_path), "--patience", "2", "3", "--epochs", "6"]) == 0
    out = capsys.readouterr().out
    assert "| a | 6 | 60.00 | 4 / 2 / 0.00 | 5 / 1 / 0.00 |" in out
    assert "| b | 6 | 52.00 | 4 / 2 / 1.00 | 6 / 0 / 0.00 |" in out
    assert "chosen patience: 3" in out
