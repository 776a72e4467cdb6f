"""The marginal ideal observer (`lens_tfds.observer`): the smooth fit recovers a smooth truth,
never explains less than the truth's own macro model does, and is deterministic."""
import numpy as np
import pytest

import lens_tfds
from lens_tfds import observer

CONFIG = "nsub_p01"
# Test-split indices of nsub_p01 with one source clump (13 fitted parameters: the lens's 6 and
# the clump's 7), the cheapest fits: even indices are macro-only, odd ones substructure.
MACRO_ONLY = (0, 2)
SUBSTRUCTURE = (5, 3)


def _perturbed(lens: dict, source: dict, rng: np.random.Generator) -> tuple[dict, dict]:
    """A start point away from the truth: 0.01 (arcsec, or ellipticity) on the SIE, 0.01 on the
    sheet, 3% on amplitudes, radii and Sersic indices, 0.01 on the clumps' shapes and centres."""
    lens = {k: v + rng.normal(0.0, 0.01) for k, v in lens.items()}
    source = {k: v * (1 + rng.normal(0.0, 0.03, v.shape)) if k in ("amp", "R_sersic", "n_sersic")
              else v + rng.normal(0.0, 0.01, v.shape) for k, v in source.items()}
    return lens, source


def _without_subhalos(example: dict) -> dict:
    empty = np.zeros(0, np.float32)
    return dict(example, subhalos={k: empty for k in example["subhalos"]},
                lens=dict(example["lens"], kappa_sheet=np.float32(0.0)), delta_chi2=np.float32(0.0))


def _smooth_cases():
    yield from ((f"macro_only_{i}", lens_tfds.generate_example(CONFIG, "test", i)) for i in MACRO_ONLY)
    i = SUBSTRUCTURE[0]
    yield f"substructure_{i}_without_subhalos", _without_subhalos(lens_tfds.generate_example(CONFIG, "test", i))


@pytest.mark.parametrize("name,example", list(_smooth_cases()), ids=lambda v: v if isinstance(v, str) else "")
def test_smooth_truth_is_recovered_from_a_perturbed_start(name, example):
    assert example["label"] == 0 or not len(example["subhalos"]["mass"])
    rng = np.random.default_rng(np.random.SeedSequence([15, int(example["seed"])]))
    lens, source = observer.smooth_truth(example)
    out = observer.delta_chi2_marginal(example, CONFIG, start=_perturbed(lens, source, rng))
    assert out["converged"], out["message"]
    assert out["chi2_start"] > 1e3  # the perturbation is far from the truth (hundreds of sigmas)
    # chi^2 ~ 0: below 1e-6 of the start and below 1e-2 in all, 2500 times under the smaller
    # detection threshold (25) of the limit curve. Where the fit ends at the truth's own image
    # it reaches ~1e-20 (rounding); where it ends at a mass-sheet partner of the truth (below),
    # the renderer's adaptive supersampling, whose thresholds follow theta_E, refines a few
    # pixels differently: 2.4e-3 for test example 5 without its subhalos, at lambda = 0.979.
    assert out["delta_chi2_marginal"] < min(1e-6 * out["chi2_start"], 1e-2)
    # The model found is the truth up to the mass-sheet transformation that the sheet allows:
    # theta_E -> lambda theta_E, kappa = 1 - lambda, source plane scaled by lambda about the lens.
    fit_lens, fit_src = out["lens"], out["source"]
    lam = 1.0 - fit_lens["kappa_sheet"]
    # Tolerances: 1e-4 (relative, or arcsec: 1/600 pixel), far below the 1e-2 perturbation.
    np.testing.assert_allclose(fit_lens["theta_E"] / lam, lens["theta_E"], rtol=1e-4)
    for k in ("center_x", "center_y", "e1", "e2"):
        np.testing.assert_allclose(fit_lens[k], lens[k], atol=1e-4)
    np.testing.assert_allclose(fit_src["R_sersic"] / lam, source["R_sersic"], rtol=1e-4)
    for k in ("amp", "n_sersic"):
        np.testing.assert_allclose(fit_src[k], source[k], rtol=1e-4)
    for k in ("e1", "e2"):
        np.testing.assert_allclose(fit_src[k], source[k], atol=1e-4)
    for k in ("center_x", "center_y"):
        np.testing.assert_allclose((fit_src[k] - (1 - lam) * fit_lens[k]) / lam, source[k], atol=1e-4)


def test_macro_only_from_the_truth_is_zero_at_once():
    out = observer.delta_chi2_marginal(lens_tfds.generate_example(CONFIG, "test", MACRO_ONLY[0]), CONFIG)
    assert out["delta_chi2_marginal"] == 0.0 and out["nfev"] == 1 and out["converged"]


@pytest.fixture(scope="module")
def substructure_fits():
    out = []
    for i in SUBSTRUCTURE:
        ex = lens_tfds.generate_example(CONFIG, "test", i)
        out.append((ex, observer.delta_chi2_marginal(ex, CONFIG)))
    return out


@pytest.mark.slow
def test_marginal_lies_between_zero_and_the_known_macro_model_signal(substructure_fits):
    for ex, out in substructure_fits:
        assert ex["label"] == 1 and ex["delta_chi2"] > 25
        # The start (the truth's macro model, no sheet) renders the twin: chi^2 there is the
        # stored delta_chi2, to float32 rounding (the variance uses the stored float32 sigma).
        np.testing.assert_allclose(out["chi2_start"], float(ex["delta_chi2"]), rtol=1e-5)
        assert out["converged"], out["message"]
        assert 0.0 <= out["delta_chi2_marginal"] <= float(ex["delta_chi2"]) * (1 + 1e-5)
        # The smooth model absorbs most of the signal of these two (97% and 99.6%).
        assert out["delta_chi2_marginal"] < 0.9 * out["chi2_start"]
        assert out["n_params"] == 6 + 7 * len(ex["source"]["amp"])
        assert out["nfev"] > out["n_params"] and out["wall_s"] > 0


def test_same_example_same_result(substructure_fits):
    ex, first = substructure_fits[0]
    again = observer.delta_chi2_marginal(lens_tfds.generate_example(CONFIG, "test", SUBSTRUCTURE[0]), CONFIG)
    for k in ("delta_chi2_marginal", "chi2_start", "nfev", "njev", "status"):
        assert again[k] == first[k], k
    assert again["lens"] == first["lens"]
    for k, v in first["source"].items():
        np.testing.assert_array_equal(again["source"][k], v)
