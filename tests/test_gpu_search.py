"""benchmarks/gpu_search.py: its d4 against training.data's, and a tiny search end to end."""
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

import models

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_search.py"
_SPEC = importlib.util.spec_from_file_location("gpu_search", _PATH)
gpu_search = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(gpu_search)


def test_d4_codes_are_the_eight_symmetries_of_lens_fits_d4():
    from training import data

    x = np.random.default_rng(0).normal(size=(1, 79, 79, 1)).astype(np.float32)
    library = [data.rotate(x, np.array([k * math.pi / 2], np.float32), "nearest", np.array([flip])).numpy()
               for k in range(4) for flip in (False, True)]
    ours = [gpu_search.d4(x, np.array([code])) for code in range(8)]
    matches = [[int(np.array_equal(a, b)) for b in library] for a in ours]
    assert np.array_equal(np.sum(matches, axis=0), np.ones(8))  # each library element once
    assert np.array_equal(np.sum(matches, axis=1), np.ones(8))
    batch = np.concatenate([x, x[:, ::-1]])
    both = gpu_search.d4(batch, np.array([1, 6]))  # per image: its own code
    np.testing.assert_array_equal(both[1], gpu_search.d4(batch[1:], np.array([6]))[0])


@pytest.mark.slow
def test_a_tiny_search_trains_saves_and_reports(tmp_path):
    out = tmp_path / "search"
    assert gpu_search.main(["--models", "paper_cnn", "--train_examples", "48", "--val_examples", "32",
                            "--epochs", "2", "--batch_size", "16", "--workers", "2", "--out", str(out)]) == 0
    record = json.loads((out / "search.json").read_text())
    result = record["results"]["paper_cnn"]
    assert len(result["val_auc"]) == 2 and all(0 <= a <= 1 for a in result["val_auc"])
    assert result["params"] == models.build_model("paper_cnn").count_params()
    assert result["images_per_s"] > 0 and len(result["tpr_at_fpr_0.1"]) == 6
    import keras
    val = gpu_search.make_split("nsub_p01", "validation", 4, 1)
    import lens_tfds
    np.testing.assert_array_equal(val["image"][3], lens_tfds.generate_example("nsub_p01", "validation", 3)["image"])
    p = keras.models.load_model(out / "paper_cnn.keras").predict(val["image"], verbose=0)
    assert p.shape == (4, 2) and np.allclose(p.sum(1), 1, rtol=1e-5)
    with pytest.raises(SystemExit):
        gpu_search.main(["--models", "paper_cnn_where", "--out", str(out)])


def test_a_longer_exposure_observes_the_same_lens_with_less_noise():
    import lens_tfds

    from lens_tfds.example import example_seed, generate_from_seed

    assert gpu_search.variant("nsub_p01") == lens_tfds.get_config("nsub_p01")
    plain = lens_tfds.generate_example("nsub_p01", "train", 1)
    long = generate_from_seed(gpu_search.variant("nsub_p01", 1e5), example_seed("train", 1))
    assert long["m_high"] == plain["m_high"] and long["label"] == plain["label"] == 1
    assert float(long["noise"]["exposure_time"]) == 1e5
    clean = lens_tfds.render_noiseless(plain)
    np.testing.assert_allclose(lens_tfds.render_noiseless(long), clean)  # the same truth
    arcs = clean > 0.1 * clean.max()
    rms = [np.sqrt(np.mean((ex["image"].reshape(clean.shape) - clean)[arcs] ** 2)) for ex in (plain, long)]
    # At 1% Gaussian noise the Poisson part dominates at 1000 s; 100 times the counts cut it tenfold.
    assert rms[1] < 0.6 * rms[0], rms
