"""scripts/results_tables.py: tables printed from what lens-evaluate and lens-fit wrote."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import results_tables  # noqa: E402

HEADER = "epoch,accuracy,learning_rate,loss,val_accuracy,val_loss\n"


def test_runs_are_tabled_side_by_side_over_their_common_epochs(tmp_path, capsys):
    for name, rows in (("a", ["0,0.5,0.001,1.4,0.5123,0.6931", "1,0.6,0.001,1.3,0.6,0.65"]),
                       ("b", ["0,0.5,0.001,1.4,0.25,0.7"])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.csv").write_text(HEADER + "\n".join(rows) + "\n")
    assert results_tables.main(["--runs", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "| epoch | a val acc % | a val loss | b val acc % | b val loss |"
    assert lines[2:] == ["| 0 | 51.23 | 0.6931 | 25.00 | 0.7000 |"]  # b has one epoch only


def test_a_missing_run_is_one_line_and_exit_1(tmp_path, capsys):
    assert results_tables.main(["--runs", str(tmp_path / "nowhere")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("results_tables: ") and "metrics.csv" in err and err.count("\n") == 1
