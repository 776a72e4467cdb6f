"""lens-predict on good and bad FITS / .npy files, with and without calibration or a shipped net."""
import csv
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from astropy.io import fits

from training import calibration, predict, runs


def _sigmoid(x):
    return 1 / (1 + np.exp(-np.asarray(x, dtype=np.float64)))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A RUN folder whose network gives p_substructure = sigmoid(mean pixel value), exactly."""
    import keras
    inp = keras.Input((79, 79, 1))
    dense = keras.layers.Dense(2, activation="softmax")
    model = keras.Model(inp, dense(keras.layers.Flatten()(inp)))
    kernel = np.zeros((79 * 79, 2), "float32")
    kernel[:, 1] = 1 / (79 * 79)
    dense.set_weights([kernel, np.zeros(2, "float32")])
    run = tmp_path_factory.mktemp("run")
    model.save(run / "model.keras")
    (run / "run.json").write_text(json.dumps({"config": "nsub_p01"}))
    return run


def _const(*values, shape=(79, 79)):
    """A stack of images, each filled with one of `values`."""
    return np.stack([np.full(shape, v, np.float32) for v in values])


def test_read_images_accepts_single_images_and_stacks(tmp_path):
    np.save(tmp_path / "one.npy", _const(0.5)[0])
    np.save(tmp_path / "chan.npy", _const(0.5)[0][..., None])
    np.save(tmp_path / "stack.npy", _const(1, 2, 3)[..., None].astype(np.float64))
    fits.PrimaryHDU(_const(1, 2)).writeto(tmp_path / "stack.fits")
    # Primary HDU without data and the image in the first extension, as survey cutouts often are.
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(_const(4)[0].astype(">f8"))]).writeto(
        tmp_path / "ext.fits")
    shapes = {name: predict.read_images(tmp_path / name).shape
              for name in ("one.npy", "chan.npy", "stack.npy", "stack.fits", "ext.fits")}
    assert shapes == {"one.npy": (1, 79, 79, 1), "chan.npy": (1, 79, 79, 1),
                      "stack.npy": (3, 79, 79, 1), "stack.fits": (2, 79, 79, 1),
                      "ext.fits": (1, 79, 79, 1)}
    ext = predict.read_images(tmp_path / "ext.fits")
    assert ext.dtype == np.float32 and float(ext.max()) == 4.0


def _bad_files(folder):
    """One file of each bad kind, with the phrase its message must contain."""
    np.save(folder / "wrong_shape.npy", np.zeros((80, 80), np.float32))
    nan = _const(0.1, 0.2, 0.3)
    nan[1, 3, 4] = np.nan
    np.save(folder / "nan.npy", nan)
    inf = _const(0.1)
    inf[0, 0, 0] = np.inf
    fits.PrimaryHDU(inf).writeto(folder / "inf.fits")
    (folder / "text.fits").write_text("this is not a FITS file\n")
    fits.BinTableHDU.from_columns([fits.Column(name="a", format="E", array=np.zeros(3))]).writeto(
        folder / "table.fits")
    np.save(folder / "objects.npy", np.array([{"a": 1}], dtype=object))
    np.save(folder / "strings.npy", np.array(["a", "b"]))
    (folder / "image.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    return {
        "wrong_shape.npy": "shape (80, 80) is not a 79x79 image",
        "nan.npy": "1 NaN or inf pixel(s) (image 1 of 3)",
        "inf.fits": "1 NaN or inf pixel(s)",
        "text.fits": "not a readable FITS file",
        "table.fits": "no image HDU",
        "objects.npy": "not a readable .npy array",
        "strings.npy": "not real numbers",
        "image.png": "unsupported file type",
        "missing.npy": "no such file",
    }


def test_read_images_names_each_bad_kind(tmp_path):
    for name, phrase in _bad_files(tmp_path).items():
        with pytest.raises(predict.ImageFileError) as err:
            predict.read_images(tmp_path / name)
        assert phrase in str(err.value), (name, str(err.value))


def test_lens_predict_keeps_good_results_when_some_files_are_bad(run_dir, tmp_path, capsys):
    bad = _bad_files(tmp_path)
    np.save(tmp_path / "good.npy", _const(2.0)[0])
    fits.PrimaryHDU(_const(-1.0, 0.0, 3.0)).writeto(tmp_path / "stack.fits")
    files = [tmp_path / "good.npy", *[tmp_path / n for n in bad], tmp_path / "stack.fits"]
    out_csv = tmp_path / "p.csv"
    status = predict.main(["--model_dir", str(run_dir), "--out", str(out_csv),
                           *map(str, files)])
    captured = capsys.readouterr()
    assert status == predict.EXIT_BAD_FILE

    expected = [(str(tmp_path / "good.npy"), 0, _sigmoid(2.0))] + [
        (str(tmp_path / "stack.fits"), i, _sigmoid(v)) for i, v in enumerate((-1.0, 0.0, 3.0))]
    lines = [line.split("\t") for line in captured.out.splitlines()]
    assert [(f, int(i)) for f, i, _ in lines] == [(f, i) for f, i, _ in expected]
    np.testing.assert_allclose([float(p) for *_, p in lines], [p for *_, p in expected], atol=1e-4)

    with open(out_csv, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["file", "index", "p_substructure"]
    assert [(r["file"], int(r["index"])) for r in rows] == [(f, i) for f, i, _ in expected]
    np.testing.assert_allclose([float(r["p_substructure"]) for r in rows],
                               [p for *_, p in expected], atol=1e-4)

    messages = {line.split(": ")[1]: line for line in captured.err.splitlines()}
    for name, phrase in bad.items():
        assert phrase in messages[str(tmp_path / name)]  # one line, naming file and problem
    assert f"{len(bad)} of {len(files)} file(s) could not be classified" in captured.err
    assert "Traceback" not in captured.err
    assert f"using {run_dir}" in captured.err


def test_lens_predict_applies_stored_temperature(run_dir, tmp_path, capsys):
    calibrated = tmp_path / "run"
    shutil.copytree(run_dir, calibrated)
    calibration.write_calibration(calibrated, 2.0, {"config": "nsub_p01", "split": "validation"},
                                  0.7, 0.6, model_sha256=runs.model_digest(calibrated))
    np.save(tmp_path / "x.npy", _const(3.0, -2.0))
    assert predict.main(["--model_dir", str(calibrated), str(tmp_path / "x.npy")]) == 0
    captured = capsys.readouterr()
    # Logit difference v divided by T = 2.
    np.testing.assert_allclose([float(line.split("\t")[2]) for line in captured.out.splitlines()],
                               _sigmoid([1.5, -1.0]), atol=1e-4)
    assert "applying temperature T = 2" in captured.err

    # A temperature fitted for another model.keras (the run was retrained) is not applied.
    calibration.write_calibration(calibrated, 2.0, {}, 0.7, 0.6, model_sha256="0" * 64)
    assert predict.main(["--model_dir", str(calibrated), str(tmp_path / "x.npy")]) == 0
    captured = capsys.readouterr()
    assert "fitted for another model.keras" in captured.err
    np.testing.assert_allclose([float(line.split("\t")[2]) for line in captured.out.splitlines()],
                               _sigmoid([3.0, -2.0]), atol=1e-4)

    assert predict.main(["--model_dir", str(calibrated), "--no_calibration",
                         str(tmp_path / "x.npy")]) == 0
    raw = [float(line.split("\t")[2]) for line in capsys.readouterr().out.splitlines()]
    np.testing.assert_allclose(raw, _sigmoid([3.0, -2.0]), atol=1e-4)


def test_lens_predict_tta_averages_the_eight_views_and_uses_their_own_temperature(run_dir, tmp_path, capsys):
    import keras
    inp = keras.Input((79, 79, 1))
    dense = keras.layers.Dense(2, activation="softmax")
    model = keras.Model(inp, dense(keras.layers.Flatten()(inp)))
    kernel = np.zeros((79 * 79, 2), "float32")
    kernel[0, 1] = 1.0  # logit = the top-left pixel: over the 8 views, each corner twice
    dense.set_weights([kernel, np.zeros(2, "float32")])
    run = tmp_path / "corner"
    run.mkdir()
    model.save(run / "model.keras")
    image = np.zeros((1, 79, 79), np.float32)
    image[0, 0, 0], image[0, 0, -1], image[0, -1, 0], image[0, -1, -1] = 2.0, -1.0, 0.5, 3.0
    np.save(tmp_path / "x.npy", image)

    def p(*args):
        assert predict.main([*args, str(tmp_path / "x.npy")]) == 0
        return float(capsys.readouterr().out.split("\t")[2])

    assert p("--model_dir", str(run)) == pytest.approx(_sigmoid(2.0), abs=1e-6)
    assert p("--model_dir", str(run), "--tta", "d4") == pytest.approx(
        _sigmoid([2.0, -1.0, 0.5, 3.0]).mean(), abs=1e-6)
    # The plain temperature is for the plain output only; --tta d4 reads calibration_d4.json.
    digest = runs.model_digest(run)
    calibration.write_calibration(run, 2.0, {}, 0.7, 0.6, model_sha256=digest)
    assert p("--model_dir", str(run), "--tta", "d4") == pytest.approx(
        _sigmoid([2.0, -1.0, 0.5, 3.0]).mean(), abs=1e-6)
    calibration.write_calibration(run, 4.0, {}, 0.7, 0.6, model_sha256=digest, tta="d4")
    assert (run / "calibration_d4.json").is_file()
    mean = _sigmoid([2.0, -1.0, 0.5, 3.0]).mean()
    assert p("--model_dir", str(run), "--tta", "d4") == pytest.approx(
        _sigmoid(np.log(mean / (1 - mean)) / 4.0), abs=1e-6)
    # An invariant network (the mean pixel) gives the same p either way.
    np.save(tmp_path / "x.npy", np.random.default_rng(1).normal(size=(1, 79, 79)).astype(np.float32) + 0.3)
    assert p("--model_dir", str(run_dir), "--tta", "d4") == pytest.approx(p("--model_dir", str(run_dir)), abs=1e-6)


def test_shipped_network_is_used_when_present_and_its_absence_is_an_error(
        run_dir, tmp_path, capsys, monkeypatch):
    np.save(tmp_path / "x.npy", _const(1.0)[0])
    shipped = tmp_path / "shipped"
    monkeypatch.setattr(runs, "shipped_dir", lambda config=runs.DEFAULT_SHIPPED: shipped / config)

    assert predict.main([str(tmp_path / "x.npy")]) == predict.EXIT_NO_NETWORK
    captured = capsys.readouterr()
    assert "no network 'nsub_p01' is shipped with this package" in captured.err and "shipped: none" in captured.err
    assert captured.out == ""

    shutil.copytree(run_dir, shipped / "nsub_p01")
    assert predict.main([str(tmp_path / "x.npy")]) == 0
    captured = capsys.readouterr()
    assert "using the shipped nsub_p01 network" in captured.err
    assert float(captured.out.split("\t")[2]) == pytest.approx(_sigmoid(1.0), abs=1e-4)


@pytest.mark.slow
def test_console_script_exit_status_and_clean_errors(run_dir, tmp_path):
    np.save(tmp_path / "good.npy", _const(0.0)[0])
    np.save(tmp_path / "bad.npy", np.zeros((3, 3)))
    result = subprocess.run(
        [sys.executable, "-m", "training.predict", "--model_dir", str(run_dir),
         str(tmp_path / "good.npy"), str(tmp_path / "bad.npy")],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert result.stdout == f"{tmp_path / 'good.npy'}\t0\t0.500000\n"
    assert f"{tmp_path / 'bad.npy'}: shape (3, 3)" in result.stderr
    assert "Traceback" not in result.stderr

    missing = subprocess.run([sys.executable, "-m", "training.predict", "--model_dir",
                              str(tmp_path / "no_run"), str(tmp_path / "good.npy")],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "no such folder" in missing.stderr


def _survey_image(path, shape=(151, 201), scale=predict.PIXEL_SCALE, wcs=True):
    """A FITS image whose pixel (x, y) holds 1000 y + x, with a TAN WCS of `scale` arcsec pixels."""
    from astropy.wcs import WCS
    y, x = np.indices(shape)
    header = None
    if wcs:
        w = WCS(naxis=2)
        w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
        w.wcs.crval = [150.1, 2.2]
        w.wcs.crpix = [40.0, 30.0]
        w.wcs.cdelt = [-scale / 3600, scale / 3600]
        header = w.to_header()
    fits.PrimaryHDU((1000.0 * y + x).astype(np.float32), header=header).writeto(path)
    return WCS(header) if wcs else None


def test_a_survey_image_is_cut_around_its_centre_or_a_given_position(tmp_path):
    w = _survey_image(tmp_path / "field.fits")
    notes = []
    cut = predict.read_images(tmp_path / "field.fits", notes=notes)[0, ..., 0]
    assert cut.shape == (79, 79) and cut[39, 39] == 1000 * 75 + 100  # the central pixel (100, 75)
    assert cut[0, 0] == 1000 * (75 - 39) + (100 - 39)  # rows and columns as stored, not flipped
    assert "centred on pixel (100.0, 75.0)" in notes[0]
    sky = w.pixel_to_world(150, 60)
    cut = predict.read_images(tmp_path / "field.fits", center=(sky.ra.deg, sky.dec.deg))[0, ..., 0]
    assert cut[39, 39] == 1000 * 60 + 150
    with pytest.raises(predict.ImageFileError, match="does not lie inside the"):
        predict.read_images(tmp_path / "field.fits", center=(sky.ra.deg + 0.01, sky.dec.deg))


def test_a_survey_image_of_another_pixel_scale_or_without_a_wcs_is_refused(tmp_path):
    _survey_image(tmp_path / "acs.fits", scale=0.05)
    with pytest.raises(predict.ImageFileError, match='pixel scale 0.0500" x 0.0500", the networks'):
        predict.read_images(tmp_path / "acs.fits")
    _survey_image(tmp_path / "drizzled.fits", scale=0.06)  # within 6%: cut, with a note
    notes = []
    predict.read_images(tmp_path / "drizzled.fits", notes=notes)
    assert 'training data: 0.0633"; the lens is 1.055 times as many pixels across' in notes[0]
    _survey_image(tmp_path / "bare.fits", wcs=False)
    with pytest.raises(predict.ImageFileError, match="without a celestial WCS"):
        predict.read_images(tmp_path / "bare.fits")
    np.save(tmp_path / "one.npy", _const(0.5)[0])
    with pytest.raises(predict.ImageFileError, match="--center needs a 2-D FITS image"):
        predict.read_images(tmp_path / "one.npy", center=(150.0, 2.0))
    import lens_tfds
    assert predict.PIXEL_SCALE == lens_tfds.config.get_config("nsub_p01").pixel_scale


def test_lens_predict_classifies_the_cutout_of_a_survey_image(run_dir, tmp_path, capsys):
    _survey_image(tmp_path / "field.fits")
    assert predict.main(["--model_dir", str(run_dir), "--no_calibration", str(tmp_path / "field.fits")]) == 0
    out, err = capsys.readouterr()
    assert f"{tmp_path / 'field.fits'}: 79x79 cutout centred on pixel (100.0, 75.0)" in err
    y, x = np.indices((79, 79))
    expected = _sigmoid(np.mean(1000.0 * (y + 36) + (x + 61)))
    name, index, p = out.strip().split("\t")
    assert (name, index) == (str(tmp_path / "field.fits"), "0")
    assert float(p) == pytest.approx(expected, abs=1e-5)


def _with_lens_light(ex, ratio):
    """Example `ex` observed with a de Vaucouleurs lens light (R_sersic = theta_E) whose surface
    brightness at theta_E is `ratio` x the mean arc signal (`lens_light`), through lenstronomy."""
    import lens_tfds
    from lens_tfds import noise
    from lens_tfds.example import lens_light
    config = lens_tfds.get_config("nsub_p01")
    sigma = float(ex["noise"]["sigma"])
    clean = lens_tfds.render_reference(ex, lens_light=lens_light(ex, ratio), supersampling_factor=2)
    without = lens_tfds.render_reference(ex, supersampling_factor=2)
    return noise.observe(np.random.default_rng(0), config, clean, sigma), clean - without


def test_a_bright_centre_is_lens_light_not_a_training_image():
    import lens_tfds
    sims = np.stack([lens_tfds.generate_example(c, "test", i)["image"].reshape(79, 79)
                     for c in ("nsub_p01", "nsub_p33", "single_p10_l010") for i in range(20)])
    s = predict.central_brightness(sims)
    assert s.max() < predict.CENTRE_LIMIT  # benchmarks/lens_light.py: at most 0.31 in 1,000 a config
    assert predict.bright_centre_warning(sims) is None
    # Units and a sky pedestal change nothing, as they change nothing for the networks.
    np.testing.assert_allclose(predict.central_brightness(1e3 * sims + 50.0), s, rtol=1e-4, atol=1e-6)
    assert predict.central_brightness(_const(7.0))[0] == 0.0

    ex = lens_tfds.generate_example("nsub_p01", "test", 0)
    observed, light = _with_lens_light(ex, 0.3)
    row, col = np.unravel_index(np.argmax(light), light.shape)  # the light sits on the lens centre
    assert abs(col - (39 + ex["lens"]["center_x"] / (5 / 79))) <= 1
    assert abs(row - (39 + ex["lens"]["center_y"] / (5 / 79))) <= 1
    assert predict.central_brightness(observed[None])[0] > 1.0
    warning = predict.bright_centre_warning(np.stack([sims[0], observed]))
    assert warning.startswith("warning: image 1 of 2 has a bright centre") and "lens light" in warning


def test_lens_predict_warns_of_a_bright_centre_and_still_classifies(run_dir, tmp_path, capsys):
    import lens_tfds
    ex = lens_tfds.generate_example("nsub_p01", "test", 1)
    observed, _ = _with_lens_light(ex, 1.0)
    np.save(tmp_path / "plain.npy", ex["image"].reshape(79, 79))
    np.save(tmp_path / "lit.npy", observed.astype(np.float32))
    files = [str(tmp_path / "plain.npy"), str(tmp_path / "lit.npy")]
    assert predict.main(["--model_dir", str(run_dir), "--no_calibration", *files]) == 0
    out, err = capsys.readouterr()
    assert [line.split("\t")[0] for line in out.strip().splitlines()] == files
    warned = [line for line in err.splitlines() if "bright centre" in line]
    assert len(warned) == 1 and warned[0].startswith(f"lens-predict: {files[1]}: warning: the image")


def test_list_shows_the_data_versions_that_the_files_say_and_dash_where_they_do_not(tmp_path, monkeypatch, capsys):
    def fake(name, run=None, metrics=None):
        folder = tmp_path / "shipped" / name
        folder.mkdir(parents=True)
        (folder / "model.keras").write_bytes(b"")  # listed by its presence; never loaded here
        (folder / "run.json").write_text(json.dumps({"args": {"config": name, "model": "paper_cnn"}, **(run or {})}))
        (folder / "metrics.json").write_text(json.dumps({"split": "test", "n": 10, "accuracy": 0.5, "roc_auc": 0.6,
                                                         "macro_only": {"accuracy": 0.7}, **(metrics or {})}))

    fake("nsub_p01", {"data_version": "2.0.0"}, {"data_version": "3.1.0"})
    fake("single_p01")
    fake("fsub_p01", metrics={"data_version": "3.0.0"})
    monkeypatch.setattr(runs, "shipped_dir", lambda config=runs.DEFAULT_SHIPPED: tmp_path / "shipped" / config)
    predict.print_networks()
    header, *lines = capsys.readouterr().out.splitlines()
    assert header.split() == ["network", "config", "model", "split", "n", "accuracy", "AUC", "macro-only",
                              "trained", "on", "evaluated", "on"]
    assert [line.split() for line in lines] == [
        ["fsub_p01", "fsub_p01", "paper_cnn", "test", "10", "0.500", "0.600", "0.700", "-", "3.0.0"],
        ["nsub_p01", "nsub_p01", "paper_cnn", "test", "10", "0.500", "0.600", "0.700", "2.0.0", "3.1.0", "(default)"],
        ["single_p01", "single_p01", "paper_cnn", "test", "10", "0.500", "0.600", "0.700", "-", "-"]]
    # Right-aligned under their headers, as the other columns are.
    assert all(len(line.removesuffix("  (default)")) == len(header) for line in lines)
