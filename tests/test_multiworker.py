"""training/multiworker.py: lens-fit on a cluster of worker processes through TF_CONFIG."""
import csv
import json
import os
import signal
import subprocess
import sys
import time

import keras
import numpy as np
import pytest

from conftest import TINY_CONFIG
from training import fit, multiworker
from training.fit import UsageError


def fit_cmd(data_dir, out, *extra):
    return [sys.executable, "-m", "training.fit", "--config", TINY_CONFIG, "--data_dir", data_dir,
            "--out", str(out), "--batch_size", "4", "--num_log_images", "2", *extra]


def start(cmd, tf_config=None):
    env = dict(os.environ)
    env.pop("TF_CONFIG", None)
    if tf_config:
        env["TF_CONFIG"] = tf_config
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(procs, timeout=600):  # a hang guard: a loaded 2-core runner took over 150 s
    outputs = [p.communicate(timeout=timeout)[0] for p in procs]
    for p, text in zip(procs, outputs):
        assert p.returncode == 0, text[-3000:]
    return outputs


def epochs_logged(out):
    path = out / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [int(r["epoch"]) for r in csv.DictReader(f)]


def weights(out):
    import models  # noqa: F401  registers the custom layers
    return keras.models.load_model(out / "model.keras").get_weights()


def test_tf_config_is_parsed_and_bad_ones_are_refused(monkeypatch):
    monkeypatch.delenv("TF_CONFIG", raising=False)
    assert multiworker.cluster_from_env() is None
    configs = [json.loads(c) for c in multiworker.local_cluster(3)]
    assert [multiworker.is_chief(c) for c in configs] == [True, False, False]
    assert len({h for c in configs for h in c["cluster"]["worker"]}) == 3  # distinct ports
    chief = {"cluster": {"chief": ["a:1"], "worker": ["b:1"]}, "task": {"type": "worker", "index": 0}}
    assert not multiworker.is_chief(chief)
    for bad in ("{not json", '{"cluster": {"worker": ["a:1"]}}',
                '{"cluster": {"worker": ["a:1"]}, "task": {"type": "worker", "index": 1}}'):
        monkeypatch.setenv("TF_CONFIG", bad)
        with pytest.raises(UsageError, match="TF_CONFIG"):
            multiworker.cluster_from_env()


@pytest.mark.slow
def test_one_worker_gives_fits_model(tiny_data_dir, tmp_path):
    """The custom loop on a one-worker cluster and Keras fit train the same model."""
    extra = ("--epochs", "2", "--fine_tune_epochs", "1")
    finish([start(fit_cmd(tiny_data_dir, tmp_path / "fit", *extra))])
    [text] = finish([start(fit_cmd(tiny_data_dir, tmp_path / "loop", *extra),
                           multiworker.local_cluster(1)[0])])
    assert "workers: 1, replicas: 1" in text
    for a, b in zip(weights(tmp_path / "fit"), weights(tmp_path / "loop")):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    with open(tmp_path / "fit" / "metrics.csv") as f1, open(tmp_path / "loop" / "metrics.csv") as f2:
        fit_rows, loop_rows = list(csv.DictReader(f1)), list(csv.DictReader(f2))
    assert fit_rows[0].keys() == loop_rows[0].keys() and len(fit_rows) == len(loop_rows) == 3
    for r1, r2 in zip(fit_rows, loop_rows):
        for key in r1:
            assert float(r1[key]) == pytest.approx(float(r2[key]), rel=1e-5), key


@pytest.mark.slow
def test_one_worker_with_a_cut_trains_fits_model_on_the_kept_images(tiny_data_dir, tmp_path):
    """--min_train_m_high: the custom loop reads the same kept images, weighted alike, as fit."""
    import tensorflow_datasets as tfds

    extra = ("--epochs", "2", "--fine_tune_epochs", "0", "--min_train_m_high", "1e9")
    finish([start(fit_cmd(tiny_data_dir, tmp_path / "fit", *extra))])
    finish([start(fit_cmd(tiny_data_dir, tmp_path / "loop", *extra), multiworker.local_cluster(1)[0])])
    train = list(tfds.as_numpy(tfds.load(f"substructure/{TINY_CONFIG}", data_dir=tiny_data_dir, split="train")))
    kept = [e["label"] for e in train if e["label"] == 0 or e["m_high"] >= 1e9]
    n_c = np.bincount(kept, minlength=2)
    fit_run, loop_run = (json.loads((tmp_path / k / "run.json").read_text()) for k in ("fit", "loop"))
    assert loop_run["class_weights"] == fit_run["class_weights"] == {
        str(c): len(kept) / n_c[c] for c in (0, 1)}
    assert loop_run["steps_per_epoch"] == -(-len(kept) // 4)  # a partial last batch, as fit has
    assert loop_run["args"]["min_train_m_high"] == 1e9
    for a, b in zip(weights(tmp_path / "fit"), weights(tmp_path / "loop")):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_two_workers_train_one_model_and_resume_after_kill_9(tiny_data_dir, tmp_path):
    out = tmp_path / "run"
    cmd = fit_cmd(tiny_data_dir, out, "--epochs", "30", "--fine_tune_epochs", "0")
    configs = multiworker.local_cluster(2)
    procs = [start(cmd, c) for c in configs]
    try:  # kill -9 the second worker once the chief has finished and backed up an epoch
        deadline = time.time() + 150
        while not (out / "backup" / "checkpoint").exists() and time.time() < deadline:
            assert all(p.poll() is None for p in procs), procs[0].communicate()[0][-3000:]
            time.sleep(0.05)
        os.kill(procs[1].pid, signal.SIGKILL)
        procs[1].wait(10)
        time.sleep(1)
    finally:
        for p in procs:  # the chief waits on its peer: a cluster restarts as a whole
            p.kill()
            p.communicate()
    done = len(epochs_logged(out))
    assert 1 <= done < 30, "the first attempt should stop part-way"

    outputs = finish([start(cmd, c) for c in multiworker.local_cluster(2)])
    for text in outputs:
        assert "workers: 2, replicas: 2" in text and "global batch: 8" in text
        resumed = [line for line in text.splitlines() if line.startswith("resuming at epoch")]
        assert resumed and int(resumed[0].split()[3]) >= done - 1, text[-2000:]
    assert epochs_logged(out) == list(range(30))  # each epoch exactly once
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "finished" and run["workers"] == 2 and run["loop"] == "multiworker"
    assert run["steps_per_epoch"] == 2  # 8 training examples a worker, global batch 8
    assert not (out / "backup").exists()
    for sub in ("train", "validation", "images"):
        assert any(f.startswith("events.out.tfevents") for f in os.listdir(out / "logs" / sub))
    with open(out / "metrics.csv", newline="") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert np.mean(losses[-5:]) < np.mean(losses[:5]), losses
    assert len(weights(out)) > 0


@pytest.mark.slow
def test_a_fit_run_is_not_resumed_by_the_cluster_loop(tiny_data_dir, tmp_path):
    out = tmp_path / "run"
    cmd = fit_cmd(tiny_data_dir, out, "--epochs", "3", "--fine_tune_epochs", "0")
    record = fit.run_record(fit.make_parser().parse_args(cmd[3:]))
    (out / "backup").mkdir(parents=True)
    from lens_tfds.substructure.substructure_dataset_builder import Builder
    (out / "run.json").write_text(json.dumps({"status": "running", "loop": "fit", "args": record,
                                              "data_version": str(Builder.VERSION)}))
    proc = start(cmd, multiworker.local_cluster(1)[0])
    text = proc.communicate(timeout=120)[0]
    assert proc.returncode == 2, text[-2000:]
    assert "was started by the fit loop; resume it without TF_CONFIG" in text


@pytest.mark.slow
def test_xla_and_stream_are_refused_under_tf_config(tiny_data_dir, tmp_path):
    for flag, message in (("--xla", "--xla is for one machine"), ("--stream", "--stream does not run")):
        proc = start(fit_cmd(tiny_data_dir, tmp_path / flag.strip("-"), flag), multiworker.local_cluster(1)[0])
        text = proc.communicate(timeout=120)[0]
        assert proc.returncode == 2, text[-2000:]
        assert message in text and "Traceback" not in text
