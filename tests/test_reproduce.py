"""scripts/reproduce.sh: what a study folder says is done, what is left, and skipping done work."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import reproduce  # noqa: E402


def fake_done(work: Path, config: str, train=80_000, epochs=3) -> None:
    """Writes the files that a finished build, fit and evaluation of `config` leave."""
    info = work / "data" / "substructure" / config / reproduce.VERSION / "dataset_info.json"
    info.parent.mkdir(parents=True)
    info.write_text(json.dumps({"splits": [{"name": "train", "shardLengths": [str(train // 2)] * 2},
                                           {"name": "test", "shardLengths": ["10000"]}]}))
    run = work / "runs" / config
    run.mkdir(parents=True)
    args = {"epochs": reproduce.SCHEDULE[0], "fine_tune_epochs": reproduce.SCHEDULE[1]}
    (run / "run.json").write_text(json.dumps({"status": "finished", "args": args, "data_version": reproduce.VERSION}))
    (run / "metrics.csv").write_text("epoch,loss\n" + "".join(f"{e},1.0\n" for e in range(epochs)))
    (run / "model.keras").write_bytes(b"model")
    metrics = work / "eval" / config / "metrics.json"
    metrics.parent.mkdir(parents=True)
    bins = [{"m_low": lo, "m_high": hi, "n": 800, "accuracy": a, "ci": [a - 0.03, a + 0.03]}
            for lo, hi, a in ((1e8, 1e9, 0.3), (1e9, 1e10, 0.6), (1e10, 1e11, 0.9))]
    metrics.write_text(json.dumps({"config": config, "trained_on": config, "data_version": reproduce.VERSION,
                                   "n": 10000, "roc_auc": 0.7,
                                   "macro_only": {"n": 5000, "accuracy": 0.8}, "substructure_bins": bins}))
    later = time.time() + 5
    os.utime(metrics, (later, later))


def reproduce_main(capsys, *argv) -> str:
    """Runs `scripts/reproduce.py ARGV` in this process (a process of its own would spend seconds
    importing the simulator again); asserts it exits 0 and returns what it printed. The script's
    own start, through reproduce.sh, is test_a_finished_study_is_reported_done_and_nothing_runs's."""
    capsys.readouterr()
    assert reproduce.main([str(a) for a in argv]) == 0
    return capsys.readouterr().out


def test_a_finished_study_is_reported_done_and_nothing_runs(tmp_path):
    for c in reproduce.CONFIGS:
        fake_done(tmp_path, c)
    figures = tmp_path / "figures"
    figures.mkdir()
    later = time.time() + 10
    for name in reproduce.FIGURES:
        (figures / f"{name}.png").write_bytes(b"png")
        os.utime(figures / f"{name}.png", (later, later))
    start = time.time()
    result = subprocess.run(["bash", str(ROOT / "scripts" / "reproduce.sh"), str(tmp_path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert time.time() - start < 60
    assert "everything is done" in result.stdout and "$ " not in result.stdout  # ran nothing
    assert result.stdout.count("build done, fit done, evaluate done") == len(reproduce.CONFIGS)
    statements = (figures / "paper_statements.md").read_text()  # judged on every evaluation
    assert statements.startswith("| paper's statement (section III) |") and "pending" not in statements
    assert "| nsub: accuracy falls as noise rises, 1 / 10 / 33% (bins above 60%) | 1e+10 - 1e+11: " \
        "90.0 / 90.0 / 90.0; AUC 0.700 / 0.700 / 0.700 | **no** |" in statements


def test_what_is_left_and_its_expected_time(tmp_path, capsys):
    fine_tune = 6  # nsub_p01 stopped fine-tuning after 6 of its 30 epochs
    fake_done(tmp_path, "nsub_p01", epochs=reproduce.SCHEDULE[0] + fine_tune)
    fake_done(tmp_path, "nsub_p33", train=1_000)  # a --max_examples_per_split build: not done
    run = tmp_path / "runs" / "nsub_p33"
    record = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**record, "status": "running"}))  # 3 of 130 epochs
    (tmp_path / "timings.json").write_text(json.dumps({"build": 600.0, "epoch": 10.0}))
    study = reproduce.Study(tmp_path)
    left = study.left(["nsub_p01", "nsub_p33", "single_p01"])
    assert [(c, s) for c, s, _ in left] == [
        ("nsub_p33", "build"), ("nsub_p33", "fit"),
        ("single_p01", "build"), ("single_p01", "fit"), ("single_p01", "evaluate")]
    seconds = dict(((c, s), t) for c, s, t in left)
    # A fit is expected to fine-tune as long as the finished study fits did.
    assert study.fine_tune_epochs() == (fine_tune, 1)
    assert seconds[("nsub_p33", "fit")] == (reproduce.SCHEDULE[0] + fine_tune - 3) * 10.0
    assert seconds[("single_p01", "fit")] == (reproduce.SCHEDULE[0] + fine_tune) * 10.0
    assert seconds[("single_p01", "evaluate")] == reproduce.DEFAULT_SECONDS["evaluate"]
    # An evaluation older than the model it evaluated is redone.
    os.utime(tmp_path / "eval" / "nsub_p01" / "metrics.json", (0, 0))
    assert ("nsub_p01", "evaluate") in [(c, s) for c, s, _ in study.left(["nsub_p01"])]

    out = reproduce_main(capsys, tmp_path, "--configs", "nsub_p01", "nsub_p33", "single_p01", "--status")
    assert "nsub_p33         build left, fit 3/130 epochs, evaluate done" in out
    total = 600 + 103 * 10 + 600 + 106 * 10 + reproduce.DEFAULT_SECONDS["evaluate"] * 2
    assert f"6 step(s) left, about {reproduce.hours(total)} (fine-tuning taken as 6 epochs, the " \
        "mean of 1 finished fit(s))" in out
    # Before any fit has finished, a fit is expected to take the whole schedule.
    assert reproduce.Study(tmp_path / "empty").fine_tune_epochs() == (reproduce.SCHEDULE[1], 0)
    assert reproduce.Study(tmp_path / "empty").left(["nsub_p10"])[1][2] == \
        sum(reproduce.SCHEDULE) * reproduce.DEFAULT_SECONDS["epoch"]


def test_step_times_travel_with_carry(tmp_path):
    carry = tmp_path / "progress"
    reproduce.Study(tmp_path / "a", carry=carry).record("epoch", 36.0)
    assert json.loads((carry / "timings.json").read_text()) == {"epoch": 36.0}
    # A new WORK with the same --carry starts its estimate from the times carried ...
    fresh = reproduce.Study(tmp_path / "b", carry=carry)
    assert fresh.timings() == {**reproduce.DEFAULT_SECONDS, "epoch": 36.0}
    assert fresh.left(["nsub_p10"])[1][2] == sum(reproduce.SCHEDULE) * 36.0
    # ... and WORK's own measurements come before them.
    fresh.record("build", 570.0)
    (tmp_path / "b" / "timings.json").write_text(json.dumps({"epoch": 40.0, "build": 570.0}))
    assert fresh.timings() == {**reproduce.DEFAULT_SECONDS, "epoch": 40.0, "build": 570.0}
    assert json.loads((carry / "timings.json").read_text()) == {"epoch": 36.0, "build": 570.0}
    # Without --carry nothing is read or written outside WORK.
    assert reproduce.Study(tmp_path / "c").timings() == reproduce.DEFAULT_SECONDS


def test_a_run_of_another_schedule_is_reported_and_left_alone(tmp_path, capsys):
    for c in ("nsub_p01", "anywhere_p01"):
        fake_done(tmp_path, c)
    run = tmp_path / "runs" / "nsub_p01"
    (run / "run.json").write_text(json.dumps({"status": "finished", "data_version": reproduce.VERSION,
                                              "args": {"epochs": 25, "fine_tune_epochs": 5}}))
    study = reproduce.Study(tmp_path)
    assert study.other_run("nsub_p01") == "a run of 25 + 5 epochs, not the study's 100 + 30"
    assert study.other_run("anywhere_p01") is None
    assert not study.fit_done("nsub_p01") and study.left(["nsub_p01", "anywhere_p01"]) == []
    cmd = [tmp_path, "--configs", "nsub_p01", "anywhere_p01"]
    out = reproduce_main(capsys, *cmd)
    assert "nsub_p01         build done, fit blocked, evaluate blocked" in out
    assert "holds a run of 25 + 5 epochs, not the study's 100 + 30" in out
    assert "blocked by runs of another schedule or recipe: nsub_p01" in out
    assert "$ " not in out  # nothing ran: no fit refused by lens-fit, no mixed figure
    assert not (tmp_path / "figures" / "null_test.png").exists()
    # The same run is the study's when the study asks for its schedule.
    assert reproduce.Study(tmp_path, reproduce.study_schedule("--epochs 25 --fine_tune_epochs 5 --xla")
                           ).fit_done("nsub_p01")
    # --fit_args takes a value that starts with "--" as its own next argument, as a shell gives it.
    out = reproduce_main(capsys, *cmd, "--status", "--fit_args", "--epochs 25 --fine_tune_epochs 5 --xla")
    assert "nsub_p01         build done, fit done, evaluate done" in out


def test_a_recipe_network_trains_on_its_config_with_its_recipe(tmp_path, capsys, monkeypatch):
    """nsub_p01_best: nsub_p01's build (made once), its own run with its recipe's lens-fit arguments;
    a run without the whole recipe is another network, and so is a config's run with it."""
    study = reproduce.Study(tmp_path)
    assert [(c, s) for c, s, _ in study.left(["nsub_p01", "nsub_p01_best"])] == [
        ("nsub_p01", "build"), ("nsub_p01", "fit"), ("nsub_p01", "evaluate"),
        ("nsub_p01_best", "fit"), ("nsub_p01_best", "evaluate")]
    fake_done(tmp_path, "nsub_p01")
    ran = []
    monkeypatch.setattr(reproduce, "run_logged", lambda cmd, log, progress=None, every=60.0: ran.append(cmd))
    reproduce_main(capsys, tmp_path, "--configs", "nsub_p01_best", "nsub_p01_cut", "--fit_args", "--xla")
    out = ["--out", str(tmp_path / "runs" / "nsub_p01_best")]
    assert ran[0] == ["lens-fit", "--config", "nsub_p01", "--data_dir", str(tmp_path / "data"), *out,
                      "--min_train_m_high", "1e+09", "--model", "paper_cnn_wide", "--xla"]
    assert ran[1][:3] == ["lens-evaluate", "--model_dir", str(tmp_path / "runs" / "nsub_p01_best")]
    assert ran[2][-4:] == [str(tmp_path / "runs" / "nsub_p01_cut"), "--min_train_m_high", "1e+09", "--xla"]

    args = {"epochs": reproduce.SCHEDULE[0], "fine_tune_epochs": reproduce.SCHEDULE[1], "model": "paper_cnn"}
    best = tmp_path / "runs" / "nsub_p01_best"
    best.mkdir(parents=True)
    (best / "run.json").write_text(json.dumps({"status": "finished", "data_version": reproduce.VERSION,
                                               "args": {**args, "min_train_m_high": 1e9}}))
    assert study.other_run("nsub_p01_best") == ("a run with model=paper_cnn, not the recipe of "
                                                "nsub_p01_best (--min_train_m_high 1e+09 --model paper_cnn_wide)")
    (best / "run.json").write_text(json.dumps({"status": "finished", "data_version": reproduce.VERSION,
                                               "args": {**args, "min_train_m_high": 1e9, "model": "paper_cnn_wide"}}))
    assert study.other_run("nsub_p01_best") is None and study.fit_done("nsub_p01_best")
    (tmp_path / "runs" / "nsub_p01" / "run.json").write_text((best / "run.json").read_text())
    assert study.other_run("nsub_p01") == ("a run with min_train_m_high=1000000000.0, model=paper_cnn_wide, "
                                           "not the recipe of nsub_p01 (the paper)")


def test_with_ship_a_network_is_shipped_once_its_run_is_done(tmp_path, capsys):
    for c in ("nsub_p01", "nsub_p33"):
        fake_done(tmp_path, c)
    shipped = tmp_path / "shipped"
    (shipped / "nsub_p01").mkdir(parents=True)  # nsub_p01's network, shipped from its run
    for name in ("run.json", "model.keras"):
        (shipped / "nsub_p01" / name).write_bytes((tmp_path / "runs" / "nsub_p01" / name).read_bytes())
    (shipped / "nsub_p33").mkdir()  # nsub_p33's, from another run
    (shipped / "nsub_p33" / "model.keras").write_bytes(b"older")
    (shipped / "nsub_p33" / "run.json").write_text(json.dumps({"status": "finished", "args": {}}))
    study = reproduce.Study(tmp_path, shipped=shipped)
    assert study.ship_done("nsub_p01") and not study.ship_done("nsub_p33")
    assert [(c, s) for c, s, _ in study.left(["nsub_p01", "nsub_p33"])] == [("nsub_p33", "ship")]
    assert reproduce.Study(tmp_path).left(["nsub_p01", "nsub_p33"]) == []  # not shipping
    out = reproduce_main(capsys, tmp_path, "--configs", "nsub_p01", "nsub_p33", "--ship", shipped, "--status")
    assert "nsub_p01         build done, fit done, evaluate done, ship done" in out
    assert "nsub_p33         build done, fit done, evaluate done, ship left" in out
    assert f"1 step(s) left, about {reproduce.hours(reproduce.DEFAULT_SECONDS['ship'])}" in out


def test_a_network_of_another_builder_version_is_not_done(tmp_path):
    """A fit on an older build, or a shipped network measured on one, is left to do again."""
    from lens_tfds.substructure.substructure_dataset_builder import Builder
    assert reproduce.VERSION == str(Builder.VERSION)
    fake_done(tmp_path, "nsub_p01")
    study = reproduce.Study(tmp_path)
    assert study.fit_done("nsub_p01")
    run = tmp_path / "runs" / "nsub_p01" / "run.json"
    run.write_text(json.dumps({**json.loads(run.read_text()), "data_version": "2.0.0"}))
    assert not study.fit_done("nsub_p01")
    shipped = tmp_path / "shipped" / "nsub_p01"
    shipped.mkdir(parents=True)
    args = {"epochs": reproduce.SCHEDULE[0], "fine_tune_epochs": reproduce.SCHEDULE[1]}
    (shipped / "run.json").write_text(json.dumps({"status": "finished", "args": args, "data_version": "2.0.0"}))
    for version, done in (("2.0.0", False), (None, False), (reproduce.VERSION, True)):
        (shipped / "metrics.json").write_text(json.dumps({"data_version": version}))
        (tmp_path / "runs" / "nsub_p01" / "run.json").unlink(missing_ok=True)  # WORK holds no other run
        assert reproduce.Study(tmp_path, shipped=shipped.parent).shipped_done("nsub_p01") is done, version


def test_a_fit_is_timed_while_it_runs(tmp_path):
    fake_done(tmp_path, "nsub_p10", epochs=2)
    study = reproduce.Study(tmp_path)
    metrics, finished = tmp_path / "runs" / "nsub_p10" / "metrics.csv", tmp_path / "finished"
    # A stand-in for lens-fit: a slow start, three more epochs, then a while before it ends.
    fit = (f"import time; from pathlib import Path; m = Path({str(metrics)!r}); time.sleep(1.0)\n"
           "for e in range(2, 5):\n    time.sleep(0.2); m.write_text(m.read_text() + f'{e},1.0\\n')\n"
           f"time.sleep(1.5); Path({str(finished)!r}).touch()")
    seen = []

    def progress():
        study.record_epoch_time("nsub_p10", 2, start)
        seen.append((study.timings()["epoch"], finished.exists()))

    start = time.time()
    reproduce.run_logged([sys.executable, "-c", fit], tmp_path / "fit.log", progress=progress, every=0.1)
    recorded = [t for t, ended in seen if not ended and t != reproduce.DEFAULT_SECONDS["epoch"]]
    assert recorded, seen  # an epoch time was recorded before the fit ended
    assert 0.6 <= recorded[0] <= 2.0  # one epoch seen: the mean since the start, start-up and all
    assert 0.15 <= recorded[-1] <= 0.4  # then 0.2 s an epoch, between the epochs' ends
    assert json.loads((tmp_path / "timings.json").read_text())["epoch"] == seen[-1][0]


def test_a_fit_kept_with_carry_goes_on_in_another_work(tiny_data_dir, tmp_path, capsys):
    from test_training import Interrupt, fit_argv, read_rows
    from training import fit
    config, carry = "single_p01", tmp_path / "carry"
    first, second = (reproduce.Study(tmp_path / w, (2, 1), carry=carry) for w in ("a", "b"))
    argv = fit_argv(tiny_data_dir, first.run(config), "--epochs", "2", "--fine_tune_epochs", "1",
                    "--train_examples", "5")
    with pytest.raises(KeyboardInterrupt):  # a session's end after 2 epochs
        fit.train(fit.make_parser().parse_args(argv), extra_callbacks=[Interrupt(2)])
    assert first.keep(config) and not first.keep(config)  # nothing new the second time
    assert sorted(p.name for p in (carry / config).iterdir()) == sorted(reproduce.RESUME_FILES)
    kept = (carry / config / "metrics.csv").read_text()
    # A copy made while lens-fit is between metrics.csv and the backup is not kept.
    with open(first.run(config) / "metrics.csv", "a") as f:
        f.write("2,0.5,0.0001,9.9,0.5,9.9\n")
    assert not first.keep(config) and (carry / config / "metrics.csv").read_text() == kept
    assert [p.name for p in carry.iterdir()] == [config]  # no staging folder left

    cmd = [sys.executable, str(ROOT / "scripts" / "reproduce.py"), str(second.work), "--configs", config,
           "--carry", str(carry), "--fit_args", "--epochs 2 --fine_tune_epochs 1", "--status"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert f"a fit of 2 epochs is kept in {carry / config}; the study goes on from it" in result.stdout
    assert not second.run(config).exists()  # --status changes nothing
    assert second.restore(config) and not second.restore(config)  # only into a WORK without the run
    assert second.epochs_done(config) == 2
    argv[argv.index("--out") + 1] = str(second.run(config))
    assert fit.main(argv) == 0
    assert "resuming at epoch 2 of 3" in capsys.readouterr().out
    rows = read_rows(second.run(config) / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2] and rows[:2] == read_rows(carry / config / "metrics.csv")
    assert second.fit_done(config) and second.keep(config)  # the finished run replaces the copy
    assert reproduce.run_record(carry / config)["status"] == "finished"
    second.forget(config)
    assert not (carry / config).exists()


def test_a_shipped_network_is_done_on_a_machine_without_its_run(tmp_path, capsys):
    fake_done(tmp_path / "old", "nsub_p10", epochs=reproduce.SCHEDULE[0] + 6)
    shipped = tmp_path / "shipped" / "nsub_p10"
    shipped.mkdir(parents=True)
    for name in ("run.json", "metrics.csv", "model.keras"):
        (shipped / name).write_bytes((tmp_path / "old" / "runs" / "nsub_p10" / name).read_bytes())
    (shipped / "metrics.json").write_bytes((tmp_path / "old" / "eval" / "nsub_p10" / "metrics.json").read_bytes())
    study = reproduce.Study(tmp_path / "new", shipped=shipped.parent)
    assert study.shipped_done("nsub_p10") and study.left(["nsub_p10"]) == []  # not even its build
    assert study.metrics("nsub_p10") == shipped / "metrics.json"
    assert study.fine_tune_epochs() == (6, 1)  # from the shipped training history
    assert not reproduce.Study(tmp_path / "new").shipped_done("nsub_p10")  # without --ship
    out = reproduce_main(capsys, tmp_path / "new", "--configs", "nsub_p10", "--ship", shipped.parent, "--status")
    assert f"nsub_p10         done: shipped in {shipped}" in out
    assert "everything is done" in out
    # Another run of the config in WORK is trained, evaluated and shipped in its place.
    fake_done(tmp_path / "new", "nsub_p10")
    run = study.run("nsub_p10")
    (run / "run.json").write_text(json.dumps({**reproduce.run_record(run), "status": "running"}))
    (tmp_path / "new" / "eval" / "nsub_p10" / "metrics.json").unlink()
    assert not study.shipped_done("nsub_p10")
    assert [s for _, s, _ in study.left(["nsub_p10"])] == ["fit", "evaluate", "ship"]


def test_a_fit_kept_from_another_builder_version_is_not_restored(tmp_path):
    """A carried fit on older data would go on training on new data: it starts again instead."""
    carry = tmp_path / "carry"
    kept = carry / "nsub_p01_dim"
    kept.mkdir(parents=True)
    study = reproduce.Study(tmp_path / "work", carry=carry)
    for version, stale in ((None, "data of an unrecorded builder version"), ("2.0.0", "builder 2.0.0 data"),
                           (reproduce.VERSION, None)):
        record = {"status": "running", "args": {"epochs": 100}}
        (kept / "run.json").write_text(json.dumps({**record, "data_version": version} if version else record))
        assert study.stale_carry("nsub_p01_dim") == stale
        assert study.restorable("nsub_p01_dim") is (stale is None)
    (kept / "run.json").write_text(json.dumps({"status": "running", "data_version": "2.0.0"}))
    assert not study.restore("nsub_p01_dim") and not study.run("nsub_p01_dim").exists()
    cmd = [sys.executable, str(ROOT / "scripts" / "reproduce.py"), str(study.work), "--configs", "nsub_p01_dim",
           "--carry", str(carry), "--status"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert (f"nsub_p01_dim: the fit kept in {kept} was trained on builder 2.0.0 data, not builder "
            f"{reproduce.VERSION}'s: it is not restored, and the fit starts again") in result.stdout
