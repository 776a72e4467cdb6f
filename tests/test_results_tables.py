"""scripts/results_tables.py: tables printed from what lens-evaluate and lens-fit wrote."""
import json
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


def test_a_schedule_is_its_epochs_at_each_rate_and_its_best_epochs(tmp_path, capsys):
    # Three epochs at 1e-3 (the best there is 1), then two at 1e-4 as float32 writes them.
    rows = ["0,0.5,0.0010000000474974513,1.4,0.55,0.69", "1,0.6,0.0010000000474974513,1.3,0.60,0.68",
            "2,0.6,0.0010000000474974513,1.3,0.58,0.68", "3,0.6,9.999999747378752e-05,1.2,0.625,0.67",
            "4,0.6,9.999999747378752e-05,1.2,0.625,0.67"]
    (tmp_path / "nsub_p33").mkdir()
    (tmp_path / "nsub_p33" / "metrics.csv").write_text(HEADER + "\n".join(rows) + "\n")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "metrics.csv").write_text(HEADER)
    assert results_tables.main(["--schedule", str(tmp_path / "nsub_p33")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "| run | epochs | at each rate | best epoch | its val acc % | best at the first rate |"
    assert lines[2:] == ["| nsub_p33 | 5 | 3 at 1e-3, 2 at 1e-4 | 3 | 62.50 | 1 |"]  # the first of equals
    assert results_tables.main(["--schedule", str(tmp_path / "empty")]) == 1
    assert "empty/metrics.csv has no epochs" in capsys.readouterr().err


def test_a_missing_run_is_one_line_and_exit_1(tmp_path, capsys):
    assert results_tables.main(["--runs", str(tmp_path / "nowhere")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("results_tables: ") and "metrics.csv" in err and err.count("\n") == 1


def test_the_limit_is_tabled_beside_the_network_per_mass_and_per_evidence_bin():
    rates = {"0.01": 0.0, "0.05": 0.5, "0.1": 0.75}
    metrics = {
        "n": 8, "accuracy": 0.625, "roc_auc": 0.7, "macro_only": {"n": 4, "accuracy": 0.75, "ci": [0.3, 0.95]},
        "substructure_bins": [{"m_low": 1e9, "m_high": 5e9, "n": 4, "accuracy": 0.5, "ci": [0.15, 0.85],
                               "tpr_at_fpr": rates}],
        "limit": {"n": 4, "bins": [{"m_low": 1e9, "m_high": 5e9, "n": 4, "frac_ge_25": 0.75, "frac_ge_100": 0.25}],
                  "examples": [{"m_high": 2e9, "delta_chi2": d} for d in (10, 30, 300, 3000)],
                  "network_by_delta_chi2_marginal": [
                      {"low": 0.0, "high": 25.0, "n": 1, "tpr_at_fpr": {"0.01": 0.0, "0.05": 0.0, "0.1": 0.0}},
                      {"low": 25.0, "high": "inf", "n": 3, "tpr_at_fpr": {"0.01": None, "0.05": 1 / 3, "0.1": 1.0}}]},
        "delta_chi2_bins": [{"low": 0.0, "high": "inf", "n": 4, "accuracy": 0.5, "ci": [0.15, 0.85],
                             "tpr_at_fpr": {"0.01": 0.25, "0.05": 0.5, "0.1": None}}],
    }
    lines = results_tables.tables(metrics).splitlines()
    assert "| 1e+09 - 5e+09 | 4 | 75.0 | 25.0 | 75.0 | 75.0 |" in lines  # limit, stored chi2 >= 25, network
    assert "| 0 - 25 | 1 | 0.0 / 0.0 / 0.0 |" in lines
    assert "| 25 - inf | 3 | - / 33.3 / 100.0 |" in lines
    assert "| 0 - inf | 4 | 50.0 | 15.0 - 85.0 | 25.0 / 50.0 / - |" in lines
    assert not any(line.startswith("Blind to") for line in lines)  # an evaluation before the count
    assert any("TPR % at FPR 1 / 5 / 10% |" in line for line in lines)  # before the 20% entry
    rates["0.2"] = 1.0  # an evaluation with it shows it in every rate column
    lines = results_tables.tables(metrics).splitlines()
    assert "| 0 - 25 | 1 | 0.0 / 0.0 / 0.0 / - |" in lines
    assert lines[2].startswith("| m_high bin (M_sun) | n | accuracy % | 95% interval | TPR % at FPR 1 / 5 / 10 / 20% |")
    assert "| 1e+09 - 5e+09 | 4 | 50.0 | 15.0 - 85.0 | 0.0 / 50.0 / 75.0 / 100.0 | - |" in lines
    metrics["blind"] = {"n": 3, "macro_only": 1, "substructure": 2}
    assert ("Blind to 3 test images (1 macro-only, 2 with substructure): a whole dense layer off, "
            "so p is fixed by the layers after it.") in results_tables.tables(metrics).splitlines()
    assert results_tables.tables(metrics).startswith("Test split: 8 images. Overall accuracy 62.5%")
    metrics["split"] = "validation"  # each line names the split evaluated
    assert results_tables.tables(metrics).startswith("Validation split: 8 images.")
    assert "Blind to 3 validation images" in results_tables.tables(metrics)


def test_evaluations_side_by_side_are_named_by_their_folders(tmp_path, capsys):
    def metrics(acc, tpr, n):
        return {"n": 2 * n, "roc_auc": acc, "macro_only": {"n": n, "accuracy": 1 - acc},
                "substructure_bins": [{"m_low": 1e10, "m_high": 5e10, "n": n, "accuracy": acc,
                                       "tpr_at_fpr": {"0.1": tpr}}]}

    with_limit = {**metrics(0.75, 0.5, 4), "limit": {"n": 3, "bins": [
        {"m_low": 1e10, "m_high": 5e10, "n": 3, "frac_ge_25": 2 / 3, "frac_ge_100": None}]}}
    for name, m in (("p01", with_limit), ("p33", metrics(0.5, None, 8))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(json.dumps(m))
    files = [str(tmp_path / n / "metrics.json") for n in ("p01", "p33")]
    assert results_tables.main(["--side_by_side", *files]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == ("| m_high bin (M_sun) | n | p01 acc % | p01 TPR % at FPR 10% | p33 acc % | "
                        "p33 TPR % at FPR 10% |")
    assert lines[2:5] == ["| macro-only | 4 / 8 | 25.0 | - | 50.0 | - |",
                          "| 1e+10 - 5e+10 | 4 / 8 | 75.0 | 50.0 | 50.0 | - |",
                          "| ROC AUC | 8 / 16 | 0.750 | - | 0.500 | - |"]
    # the limit of the one that ran it
    assert lines[6] == "| m_high bin (M_sun) | limit n | p01 delta_chi2_marginal >= 25 % | >= 100 % |"
    assert lines[8:] == ["| 1e+10 - 5e+10 | 3 | 66.7 | - |"]
    assert results_tables.main(["--side_by_side", files[0], files[0]]) == 1  # two columns, one name
    assert "distinct names" in capsys.readouterr().err


def test_the_overview_has_one_row_per_network_with_its_builder_versions(tmp_path, capsys):
    def metrics(auc, version=None):
        m = {"roc_auc": auc, "macro_only": {"n": 4, "accuracy": 0.75},
             "substructure_bins": [{"m_low": 1e9, "m_high": 5e9, "n": 4, "accuracy": 0.5,
                                    "tpr_at_fpr": {"0.1": 0.25}}]}
        return {**m, "data_version": version} if version else m

    for name, m, run in (("nsub_p33", metrics(0.6), {}), ("single_p01", metrics(0.7, "3.0.0"), None),
                         ("nsub_p01", metrics(0.8, "3.0.0"), {"data_version": "3.0.0"}),
                         ("not_a_config", metrics(0.9), {})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(json.dumps(m))
        if run is not None:
            (tmp_path / name / "run.json").write_text(json.dumps(run))
    assert results_tables.main(["--overview", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "| config | trained on | evaluated on | test AUC | macro-only % | 1e+09 - 5e+09 |"
    assert lines[2:] == [  # in the study's order; a network kept from 2.0.0 and re-evaluated shows it
        "| single_p01 | unrecorded | 3.0.0 | 0.700 | 75.0 | 50.0 / 25.0 |",
        "| nsub_p01 | 3.0.0 | 3.0.0 | 0.800 | 75.0 | 50.0 / 25.0 |",
        "| nsub_p33 | unrecorded | unrecorded | 0.600 | 75.0 | 50.0 / 25.0 |"]
    assert results_tables.main(["--overview", str(tmp_path / "nsub_p01")]) == 1  # no config inside
    assert "no <config>/metrics.json" in capsys.readouterr().err
