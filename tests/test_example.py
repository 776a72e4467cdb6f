"""Examples: determinism, balance, the position and Einstein-radius constraints, the truth
catalog and the ideal-observer signal."""
import numpy as np
import pytest

import lens_tfds
from lens_tfds import example, noise, placement, render, sheet
from lens_tfds.config import CONFIGS

N = 48  # substructure and macro-only examples of the cheap `single` population


@pytest.fixture(scope="module")
def singles():
    return [lens_tfds.generate_example("single_p01", "train", i) for i in range(2 * N)]


def test_same_seed_same_example_in_any_order():
    a = [lens_tfds.generate_example("nsub_p10", "test", i) for i in (5, 2)]
    b = [lens_tfds.generate_example("nsub_p10", "test", i) for i in (2, 5)][::-1]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["image"], y["image"])
        np.testing.assert_array_equal(x["subhalos"]["mass"], y["subhalos"]["mass"])
    again = lens_tfds.generate_from_seed(CONFIGS["nsub_p10"], int(a[0]["seed"]))
    np.testing.assert_array_equal(again["image"], a[0]["image"])
    assert int(a[0]["seed"]) == 2_000_000_005


def test_noise_levels_share_truths_but_not_noise():
    lo = lens_tfds.generate_example("single_p01", "train", 3)
    hi = lens_tfds.generate_example("single_p33", "train", 3)
    assert lo["m_high"] == hi["m_high"] and lo["x_high"] == hi["x_high"]
    np.testing.assert_allclose(hi["noise"]["sigma"], 33 * lo["noise"]["sigma"], rtol=1e-5)
    assert not np.array_equal(lo["image"], hi["image"])


def test_classes_and_mass_halves_interleave(singles):
    labels = np.array([e["label"] for e in singles])
    np.testing.assert_array_equal(labels, np.arange(2 * N) % 2)
    m = np.array([e["m_high"] for e in singles[1::2]])
    assert np.all(m[0::2] < 1e9) and np.all(m[1::2] >= 1e9)
    assert all(e["n_sub"] == 0 and e["m_high"] == 0 and e["delta_chi2"] == 0 for e in singles[0::2])


def test_most_massive_subhalo_obeys_both_constraints(singles):
    cfg = CONFIGS["single_p01"]
    offsets = []
    for ex in singles[1::2]:
        lens, subs, src = example._truth(ex, cfg)
        r = np.hypot(ex["x_high"] - lens["center_x"], ex["y_high"] - lens["center_y"])
        assert abs(r - 1.0) <= 0.25 + 1e-6
        offsets.append(r - 1.0)
        twin = render.macro_image(cfg, lens, src)
        j = int(np.floor((ex["x_high"] + 2.5) / cfg.pixel_scale))
        i = int(np.floor((ex["y_high"] + 2.5) / cfg.pixel_scale))
        outside = ~placement.annulus_mask(cfg, lens)
        assert twin[i, j] >= twin[outside].max()
        assert ex["subhalos"]["mass"][0] == ex["m_high"] and ex["subhalos"]["x"][0] == ex["x_high"]
    assert min(offsets) < -0.05 and max(offsets) > 0.05  # both sides of the ring are used


def test_effective_einstein_radius_matches_twin(singles):
    cfg = CONFIGS["single_p01"]
    for ex in singles[1:16:2]:
        lens, subs, src = example._truth(ex, cfg)
        twin = sheet.effective_einstein_radius({k: v for k, v in lens.items() if k != "kappa_sheet"}, None)
        assert abs(float(ex["lens"]["theta_E_eff"]) - twin) <= cfg.pixel_scale
        np.testing.assert_allclose(ex["lens"]["theta_E_eff"], sheet.effective_einstein_radius(lens, subs), atol=1e-5)
        np.testing.assert_allclose(-ex["lens"]["kappa_sheet"], sheet.mean_subhalo_convergence(subs, 5.0), rtol=1e-5)


def test_stored_sheet_and_einstein_radius_follow_from_the_stored_catalog():
    """Hundreds of subhalos: the stored kappa_sheet and theta_E_eff are what the subhalo field of
    the stored catalog gives (the builder's definition), within a pixel of the twin's radius."""
    cfg = CONFIGS["fsub_p01"]
    for index in (1, 3):
        ex = lens_tfds.generate_example("fsub_p01", "train", index)
        lens, subs, _ = example._truth(ex, cfg)
        assert len(subs["x"]) > 100
        deflector = render.subhalo_field(cfg, subs)
        np.testing.assert_allclose(-ex["lens"]["kappa_sheet"], sheet.mean_subhalo_convergence(deflector, 5.0),
                                   rtol=1e-6)
        np.testing.assert_allclose(ex["lens"]["theta_E_eff"], sheet.effective_einstein_radius(lens, deflector),
                                   atol=1e-5)
        twin = sheet.effective_einstein_radius({k: v for k, v in lens.items() if k != "kappa_sheet"}, None)
        assert abs(float(ex["lens"]["theta_E_eff"]) - twin) <= cfg.pixel_scale


def test_delta_chi2_recomputed_from_truth(singles):
    cfg = CONFIGS["single_p01"]
    for ex in singles[1:12:2]:
        lens, subs, src = example._truth(ex, cfg)
        sub = lens_tfds.render_noiseless(ex)
        twin = render.macro_image(cfg, lens, src)
        var = noise.variance(cfg, sub, float(ex["noise"]["sigma"]))
        np.testing.assert_allclose(ex["delta_chi2"], np.sum((sub - twin) ** 2 / var), rtol=1e-4)
    heavy = [e["delta_chi2"] for e in singles[1::2] if e["m_high"] > 3e10]
    light = [e["delta_chi2"] for e in singles[1::2] if e["m_high"] < 3e8]
    assert np.median(heavy) > 30 * np.median(light)


def test_anywhere_subhalo_is_anywhere():
    r = []
    for i in range(1, 40, 2):
        ex = lens_tfds.generate_example("anywhere_p01", "train", i)
        r.append(np.hypot(ex["x_high"] - ex["lens"]["center_x"], ex["y_high"] - ex["lens"]["center_y"]))
    assert np.mean(np.abs(np.array(r) - 1.0) > 0.25) > 0.4


def test_place_returns_none_without_bright_band():
    cfg = CONFIGS["single_p01"]
    lens = dict(theta_E=1.0, center_x=0.0, center_y=0.0)
    n = cfg.num_pixels
    twin = np.zeros((n, n))
    twin[n // 2, n // 2] = 1.0  # the only light sits at the lens centre, outside the annulus
    assert placement.place_most_massive(np.random.default_rng(0), cfg, lens, twin) is None


def test_bad_requests_are_refused():
    with pytest.raises(ValueError, match="unknown config"):
        lens_tfds.generate_example("nsub_p99", "train", 0)
    with pytest.raises(ValueError, match="unknown split"):
        lens_tfds.generate_example("nsub_p01", "dev", 0)
    with pytest.raises(ValueError, match="out of range"):
        lens_tfds.generate_example("nsub_p01", "train", -1)


def test_dim_config_holds_the_same_lenses_250_times_fainter():
    bright = lens_tfds.generate_example("nsub_p01", "train", 3)
    dim = lens_tfds.generate_example("nsub_p01_dim", "train", 3)
    for group in ("lens", "subhalos"):
        for key in bright[group]:
            np.testing.assert_array_equal(bright[group][key], dim[group][key])
    np.testing.assert_allclose(bright["source"]["amp"], 249.64, rtol=1e-6)
    np.testing.assert_array_equal(dim["source"]["amp"], 1.0)
    ratio = lens_tfds.render_noiseless(bright) / lens_tfds.render_noiseless(dim)
    np.testing.assert_allclose(ratio, 249.64, rtol=1e-6)  # the renderer is linear in amp
    # Poisson noise is relatively 250x ** 0.5 smaller: the ideal observer sees far more.
    assert bright["delta_chi2"] > 50 * dim["delta_chi2"] > 0


def test_a_build_process_logs_its_progress(monkeypatch, caplog):
    monkeypatch.setattr(example, "PROGRESS_EVERY", 2)
    monkeypatch.setattr(example, "_MADE", {"n": 0, "start": 0.0})
    config = CONFIGS["single_p01"]
    with caplog.at_level("INFO", logger="lens_tfds.example"):
        keyed = [example.keyed_example(i, config, "validation") for i in range(5)]
    assert [k for k, _ in keyed] == list(range(5))
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines  # after the 2nd and the 4th example
    assert "substructure/single_p01" in lines[1] and "has made 4 examples" in lines[1]
    assert "from validation" in lines[1] and "a full build makes 100000" in lines[1]
