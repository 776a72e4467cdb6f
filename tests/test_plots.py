"""Tests of `lens_tfds.plots` (console script `lens-plots`) on a few generated examples."""
from __future__ import annotations

import numpy as np
import pytest

import lens_tfds
from lens_tfds import plots
from lens_tfds.config import pixel_centres

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(8)
    return head == PNG_MAGIC and path.stat().st_size > 5000


@pytest.fixture(scope="module")
def nsub_example():
    return lens_tfds.generate_example("nsub_p01", "train", 1)


@pytest.fixture(scope="module")
def single_examples():
    return [lens_tfds.generate_example("single_p01", "train", i) for i in range(4)]


def _hand_example(label, masses, xs, ys, m_host=1e11, centre=(0.1, -0.2)):
    masses = np.asarray(masses, np.float32)
    return {
        "label": label,
        "m_high": np.float32(masses[0] if len(masses) else 0.0),
        "f_sub": np.float32(masses.sum() / m_host),
        "x_high": np.float32(xs[0] if len(xs) else 0.0),
        "y_high": np.float32(ys[0] if len(ys) else 0.0),
        "lens": {"theta_E": np.float32(1.0), "center_x": np.float32(centre[0]),
                 "center_y": np.float32(centre[1]), "M_host": np.float32(m_host)},
        "subhalos": {"mass": masses, "x": np.asarray(xs, np.float32), "y": np.asarray(ys, np.float32)},
    }


def test_appendix_statistics_hand_catalog():
    cx, cy = 0.1, -0.2
    # radii about the lens centre (0.1, -0.2): 1.1 (in), 0.75 (in), 1.29 (in), 1.31 (out), 0.5 (out), 2.0 (out)
    radii = [1.1, 0.75, 1.29, 1.31, 0.5, 2.0]
    angles = [0.3, 2.0, -1.0, 4.0, 1.0, 5.5]
    xs = [cx + r * np.cos(a) for r, a in zip(radii, angles)]
    ys = [cy + r * np.sin(a) for r, a in zip(radii, angles)]
    masses = [5e9, 1e6, 3e7, 2e8, 1e7, 8e8]  # in range 4e6..4e9: 3e7 (in annulus), 2e8, 1e7, 8e8 (out)
    ex = _hand_example(1, masses, xs, ys)
    macro = _hand_example(0, [], [], [])
    stats = plots.appendix_statistics([macro, ex])
    assert len(stats["m_high"]) == 1  # the macro-only example is skipped
    assert stats["n_sub"][0] == 6
    assert stats["n_annulus"][0] == 3  # r = 1.1, 0.75, 1.29
    assert stats["n_annulus_range"][0] == 1  # only the 3e7 at r = 1.29 (5e9 too heavy, 1e6 too light)
    assert stats["r_high_offset"][0] == pytest.approx(0.1, abs=1e-5)
    reduced = (sum(masses) - 5e9) / 1e11
    assert stats["f_sub_reduced"][0] == pytest.approx(reduced, rel=1e-5)
    assert stats["m_high"][0] == pytest.approx(5e9, rel=1e-6)
    assert stats["fsub_above"][0]  # 5e9 >= 1% of M_host = 1e9

def test_appendix_statistics_fsub_above_flag():
    # m_high >= 1% of M_host marks the images whose reduced f_sub the paper shows for fsub
    heavy = _hand_example(1, [2e9, 1e6], [1.1, 0.0], [-0.2, 0.0], m_host=1e11)
    light = _hand_example(1, [5e8, 1e6], [1.1, 0.0], [-0.2, 0.0], m_host=1e11)
    stats = plots.appendix_statistics([heavy, light])
    assert stats["fsub_above"].tolist() == [True, False]


def test_summarize_and_format():
    stats = {k: np.array(v) for k, v in {
        "m_high": [1e8, 1e9, 1e10], "f_sub": [0.001, 0.002, 0.003], "f_sub_reduced": [0.0, 0.001, 0.002],
        "n_sub": [10, 20, 60], "n_annulus": [1, 2, 9], "n_annulus_range": [0, 1, 2],
        "r_high_offset": [0.05, 0.1, 0.2]}.items()}
    s = plots.summarize(stats)
    assert s["n_examples"] == 3
    assert s["n_sub"]["median"] == 20 and s["n_sub"]["min"] == 10 and s["n_sub"]["max"] == 60
    assert s["n_annulus"]["median"] == 2
    assert s["r_high_offset"]["mean"] == pytest.approx(0.35 / 3)
    text = plots.format_summary(s, "nsub_p01", "train")
    assert "3 substructure examples" in text and "median 20" in text


def test_convergence_maps_match_truth(nsub_example):
    config = lens_tfds.get_config("nsub_p01")
    smooth, sub = plots.convergence_maps(nsub_example, config)
    assert smooth.shape == sub.shape == (79, 79)
    assert np.all(np.isfinite(smooth)) and np.all(smooth > 0) and np.all(sub > 0)
    # the sheet cancels the mean subhalo convergence over the field of view
    assert sub.mean() == pytest.approx(-float(nsub_example["lens"]["kappa_sheet"]), rel=0.05)
    # an SIE has kappa = theta_E / (2 r) for a round lens; with |e| <= 0.14 it is within ~15% of that
    lens = nsub_example["lens"]
    c = pixel_centres(config.num_pixels, config.pixel_scale)
    r = np.hypot(c[None, :] - lens["center_x"], c[:, None] - lens["center_y"])
    ring = np.abs(r - 1.0) < 0.05
    assert np.median(smooth[ring]) == pytest.approx(0.5, rel=0.15)


def _png_size(path) -> tuple[int, int]:
    """(width, height) in pixels, from the PNG's IHDR chunk."""
    head = path.read_bytes()[16:24]
    return int.from_bytes(head[:4], "big"), int.from_bytes(head[4:], "big")


@pytest.mark.slow
def test_fig1_png(tmp_path, nsub_example):
    out = tmp_path / "fig1.png"
    plots.plot_pipeline(nsub_example, "nsub_p01", str(out))
    assert _is_png(out)
    assert _png_size(out) == (2310, 484)  # five panels in a row: 21" x 4.4" at 110 dpi


@pytest.mark.parametrize("ncols, size", [(2, (520, 570)), (3, (780, 570)), (9, (1040, 285))])
def test_grid_png(tmp_path, single_examples, ncols, size):
    out = tmp_path / "sub" / "grid.png"  # parent folders are made
    plots.plot_grid(single_examples, str(out), ncols=ncols, title="test")
    assert _is_png(out)
    # 2.6" x 2.85" per panel at 100 dpi: four examples fill 2 x 2, 2 rows of 3, or one row of 4
    assert _png_size(out) == size


def test_appendix_png_on_generated(tmp_path, single_examples, nsub_example):
    examples = single_examples + [nsub_example]
    stats = plots.appendix_statistics(examples)
    assert len(stats["m_high"]) == 3  # single indices 1, 3 and the nsub example
    assert stats["n_sub"].tolist() == [1, 1, int(nsub_example["n_sub"])]
    assert np.all(stats["r_high_offset"] <= 0.25 + 1e-6)  # placement band of the most massive
    np.testing.assert_allclose(stats["f_sub"], [float(e["f_sub"]) for e in examples if e["label"]], rtol=1e-6)
    out = tmp_path / "appendix.png"
    plots.plot_appendix(stats, str(out), population="nsub")
    assert _is_png(out)


# --------------------------------------------------------------------------- CLI

def test_cli_grid(tmp_path, capsys):
    out = tmp_path / "g.png"
    assert plots.main(["grid", "--config", "single_p01", "--n", "2", "--out", str(out)]) == 0
    assert _is_png(out)


@pytest.mark.parametrize("argv, message", [
    (["fig1", "--config", "nope", "--out", "x.png"], "unknown config 'nope'"),
    (["fig1", "--config", "nsub_p01", "--index", "2", "--out", "x.png"], "macro-only"),
    (["grid", "--config", "nsub_p01", "--split", "training", "--out", "x.png"], "unknown split"),
    (["appendix", "--config", "nsub_p01", "--data_dir", "/nonexistent/dir", "--out", "x.png"],
     "data_dir '/nonexistent/dir' does not exist"),
])
def test_cli_bad_input(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    assert plots.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.png").exists()


def test_cli_unbuilt_config(tmp_path, capsys):
    assert plots.main(["appendix", "--config", "fsub_p33", "--data_dir", str(tmp_path),
                       "--out", str(tmp_path / "a.png")]) == 2
    err = capsys.readouterr().err
    assert f"config 'fsub_p33' is not built in '{tmp_path}'" in err and "tfds build" in err
    assert "Traceback" not in err


def test_cli_appendix_on_built_config(tiny_data_dir, tmp_path, capsys):
    import tensorflow_datasets as tfds
    train = list(tfds.as_numpy(tfds.load("substructure/single_p01", data_dir=tiny_data_dir, split="train")))
    out, js = tmp_path / "app.png", tmp_path / "summary.json"
    assert plots.main(["appendix", "--config", "single_p01", "--data_dir", tiny_data_dir, "--split", "train",
                       "--out", str(out), "--summary_json", str(js)]) == 0
    assert _is_png(out)
    text = capsys.readouterr().out
    n_sub = sum(int(e["label"]) for e in train)
    assert n_sub == len(train) // 2 and f"{n_sub} substructure examples" in text  # classes interleaved
    import json
    summary = json.loads(js.read_text())
    assert summary["n_sub"]["median"] == 1 and summary["n_read"] == len(train)  # single: one subhalo each


def test_out_names_a_folder_or_a_png():
    assert plots.out_path("figures", "fig1") == "figures/fig1.png"
    assert plots.out_path("figures/mine.PNG", "grid") == "figures/mine.PNG"
