"""`tfds build` end to end: determinism across builds and runners, killed builds, bad input."""
import os
import re
import signal
import subprocess
import time

import numpy as np
import pytest

import lens_tfds  # noqa: F401  (registers the builder)
import tensorflow_datasets as tfds

CONFIG = "single_p01"
BEAM = ("--beam_pipeline_options=runner=FnApiRunner,direct_running_mode=multi_processing,"
        "direct_num_workers=2")


pytestmark = pytest.mark.slow  # builds datasets or starts processes


def build(data_dir, *extra, config=CONFIG, n=4, check=True):
    cmd = ["tfds", "build", "lens_tfds/substructure", "--config", config, "--data_dir", str(data_dir),
           f"--max_examples_per_split={n}", *extra]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def decoded(data_dir, config=CONFIG):
    out = {}
    for split in ("train", "validation", "test"):
        for ex in tfds.as_numpy(tfds.load(f"substructure/{config}", data_dir=str(data_dir), split=split)):
            out[(split, int(ex["seed"]))] = ex
    return out


def assert_same(a, b):
    assert sorted(a) == sorted(b)
    for key in a:
        for name in ("image", "label", "m_high", "delta_chi2"):
            np.testing.assert_array_equal(a[key][name], b[key][name])
        for name in ("mass", "x", "y"):
            np.testing.assert_array_equal(a[key]["subhalos"][name], b[key]["subhalos"][name])


def assert_not_loadable(data_dir, config):
    """tfds.load finds no finished dataset of `config` in `data_dir` (TFDS raises AssertionError)."""
    where = re.escape(str(data_dir))
    with pytest.raises(AssertionError, match=f"Dataset substructure: could not find data in {where}"):
        tfds.load(f"substructure/{config}", data_dir=str(data_dir), split="train", download=False)


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    d = tmp_path_factory.mktemp("plain")
    build(d)
    return decoded(d)


def test_prefix_is_balanced_and_matches_generate_example(plain):
    train = [plain[k] for k in sorted(plain) if k[0] == "train"]
    assert [int(e["label"]) for e in train] == [0, 1, 0, 1]
    assert train[1]["m_high"] < 1e9 <= train[3]["m_high"]
    ex = lens_tfds.generate_example(CONFIG, "validation", 3)
    np.testing.assert_array_equal(plain[("validation", int(ex["seed"]))]["image"], ex["image"])


def test_rebuild_gives_identical_examples(plain, tmp_path):
    build(tmp_path)
    assert_same(plain, decoded(tmp_path))


def test_beam_build_gives_the_same_examples(plain, tmp_path):
    build(tmp_path, BEAM)
    assert_same(plain, decoded(tmp_path))


def test_killed_build_leaves_nothing_loadable_and_next_build_succeeds(tmp_path):
    cmd = ["tfds", "build", "lens_tfds/substructure", "--config", "nsub_p01", "--data_dir", str(tmp_path),
           "--max_examples_per_split=400"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            cwd=os.path.dirname(os.path.dirname(__file__)), start_new_session=True)
    root = tmp_path / "substructure" / "nsub_p01"
    deadline = time.time() + 120
    while time.time() < deadline and not (root.exists() and any("incomplete" in p.name for p in root.iterdir())):
        time.sleep(0.2)
    time.sleep(2)  # some examples are written
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert root.exists(), "the build never started"
    assert_not_loadable(tmp_path, "nsub_p01")
    build(tmp_path, config="nsub_p01", n=2)
    assert len(decoded(tmp_path, "nsub_p01")) == 6


def test_unknown_config_is_a_clear_error(tmp_path):
    r = build(tmp_path, config="nsub_p02", check=False)
    assert r.returncode != 0 and "nsub_p02 not found" in r.stderr


def test_unusable_data_dir_is_a_clear_error(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    r = build(blocker / "data", check=False)
    assert r.returncode != 0 and "Not a directory" in r.stderr


def test_a_split_short_of_examples_fails_the_build_and_keeps_nothing(tmp_path, monkeypatch):
    """A generator that loses an example (as Beam's local runner did at 2 GB) must not give a
    dataset that loads as complete."""
    from lens_tfds.substructure import substructure_dataset_builder as sdb
    with pytest.raises(RuntimeError, match="train: 3 written, 4 asked for"):
        sdb.check_split_sizes({"train": 8, "test": 4}, 4, {"train": 3, "test": 4})
    sdb.check_split_sizes({"train": 8, "test": 4}, None, {"train": 8, "test": 4})

    generate = sdb.Builder._generate_examples

    def lossy(self, split, num_examples):
        return generate(self, split, 3 if split == "train" else num_examples)

    monkeypatch.setattr(sdb.Builder, "_generate_examples", lossy)
    builder = sdb.Builder(config=CONFIG, data_dir=str(tmp_path))
    with pytest.raises(RuntimeError, match="train: 3 written, 4 asked for"):
        builder.download_and_prepare(download_config=tfds.download.DownloadConfig(max_examples_per_split=4))
    assert_not_loadable(tmp_path, CONFIG)
