"""Sampling statistics of macro models, sources and subhalo populations, on enough draws to
catch a wrong distribution."""
import dataclasses

import numpy as np
import pytest
from scipy import stats

from lens_tfds import macro, population, source
from lens_tfds.config import CONFIGS, VariantConfig, get_config


def power_law_cdf(m, lo, hi, slope):
    a = slope + 1
    return (m**a - lo**a) / (hi**a - lo**a)


def test_mass_function_is_the_power_law():
    rng = np.random.default_rng(1)
    m = population.sample_mass_function(rng, 20000, 1e6, 1e9, -1.9)
    assert m.min() >= 1e6 and m.max() <= 1e9
    assert stats.kstest(m, lambda v: power_law_cdf(v, 1e6, 1e9, -1.9)).pvalue > 1e-3
    # the test has the power to see a wrong slope
    assert stats.kstest(m, lambda v: power_law_cdf(v, 1e6, 1e9, -1.8)).pvalue < 1e-6


def test_m_high_halves_are_log_uniform():
    cfg = CONFIGS["nsub_p01"]
    rng = np.random.default_rng(2)
    for half, (lo, hi) in enumerate([(8, 9), (9, 11)]):
        logm = np.log10([population.draw_m_high(rng, cfg, half) for _ in range(5000)])
        assert lo <= logm.min() and logm.max() <= hi
        assert stats.kstest(logm, stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3


def test_nsub_counts_follow_rounded_normal():
    cfg = CONFIGS["nsub_p01"]
    rng = np.random.default_rng(3)
    pops = [population.draw_masses(rng, cfg, 5e9) for _ in range(4000)]
    n = np.array([len(p) for p in pops])
    assert abs(n.mean() - 60) < 4 * 15 / np.sqrt(len(n))
    assert abs(n.std() - 15) < 0.6
    assert all(p[0] == 5e9 and p[1:].max(initial=0) <= 5e9 and p.min() >= 1e6 for p in pops)


def test_host_mass_value():
    assert 3.84e11 < population.host_mass(CONFIGS["fsub_p01"]) < 3.86e11


@pytest.mark.parametrize("m_high", [1.2e8, 7e8, 3e9, 3.8e9, 2e10, 9e10])
def test_fsub_band(m_high):
    cfg = CONFIGS["fsub_p01"]
    m_host = population.host_mass(cfg)
    rng = np.random.default_rng(4)
    for _ in range(40):
        m = population.draw_masses(rng, cfg, m_high)
        assert m[0] == m_high and m[1:].max(initial=0) <= m_high and m.min() >= 1e6
        f, reduced = m.sum() / m_host, m[1:].sum() / m_host
        if m_high < 0.01 * m_host:
            assert 0.0095 <= f <= 0.0105
        else:  # saturating: the rest fills the band on its own, below 1e9 M_sun
            assert 0.0095 <= reduced <= 0.0105 and m[1:].max() <= 1e9
            assert f > 0.0195


def test_fsub_population_size_is_hundreds():
    cfg = CONFIGS["fsub_p01"]
    rng = np.random.default_rng(5)
    n = [len(population.draw_masses(rng, cfg, 10 ** rng.uniform(8, 9))) for _ in range(50)]
    assert 300 < np.median(n) < 1500


def test_source_distributions():
    cfg = CONFIGS["single_p01"]
    rng = np.random.default_rng(6)
    draws = [source.draw_source(rng, cfg) for _ in range(4000)]
    counts = np.bincount([len(d["amp"]) for d in draws], minlength=5)[1:]
    assert stats.chisquare(counts).pvalue > 1e-3
    cat = {k: np.concatenate([d[k] for d in draws]) for k in draws[0]}
    scale = 0.1 / cat["R_sersic"].min()
    kpc = cat["R_sersic"] * scale
    assert 0.0145 < cat["R_sersic"].min() < 0.0147  # 0.1 kpc at z = 0.6 in arcsec
    assert stats.kstest(kpc, stats.uniform(0.1, 0.9).cdf).pvalue > 1e-3
    assert stats.kstest(cat["n_sersic"], stats.uniform(0.5, 3.5).cdf).pvalue > 1e-3
    e = np.hypot(cat["e1"], cat["e2"])
    assert e.max() <= 0.4
    # uniform over the disk |e| <= 0.4: |e|^2 / 0.16 is uniform
    assert stats.kstest(e**2 / 0.16, "uniform").pvalue > 1e-3
    # amp 1 per pixel: 1 / (5" / 79)^2 = 249.64 counts/s/arcsec^2 in lenstronomy's units.
    np.testing.assert_allclose(cat["amp"], 249.64, rtol=1e-12)
    dim = source.draw_source(np.random.default_rng(6), CONFIGS["nsub_p01_dim"])
    np.testing.assert_array_equal(dim["amp"], 1.0)
    single = [d for d in draws if len(d["amp"]) == 1]
    assert all(d["center_x"][0] == 0 and d["center_y"][0] == 0 for d in single)
    offsets = np.concatenate([np.stack([d["center_x"], d["center_y"]], 1) for d in draws if len(d["amp"]) > 1])
    np.testing.assert_allclose(offsets.var(axis=0), 0.01, rtol=0.05)


def test_macro_ranges():
    cfg = CONFIGS["single_p01"]
    rng = np.random.default_rng(7)
    d = [macro.draw_macro(rng, cfg) for _ in range(3000)]
    cx = np.array([v["center_x"] for v in d])
    e1 = np.array([v["e1"] for v in d])
    assert stats.kstest(cx, stats.uniform(-0.25, 0.5).cdf).pvalue > 1e-3
    assert stats.kstest(e1, stats.uniform(0, 0.1).cdf).pvalue > 1e-3
    assert all(v["theta_E"] == 1.0 for v in d)


def test_uniform_positions_cover_the_field():
    rng = np.random.default_rng(8)
    x, y = population.uniform_positions(rng, 20000, 5.0)
    assert stats.kstest(x, stats.uniform(-2.5, 5).cdf).pvalue > 1e-3
    assert abs(y.mean()) < 0.05


@pytest.mark.parametrize("change,message", [
    (dict(p=-0.1), "p = -0.1"),
    (dict(num_pixels=0), "num_pixels"),
    (dict(m_range=(1e8, 1e12), m_min=1e9), "m_high inside the mass function"),
    (dict(population="clusters"), "population"),
    (dict(source_amp_unit="jansky"), "source_amp_unit 'jansky'"),
    (dict(source_amp=0.0), "source_amp = 0.0"),
])
def test_impossible_configs_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(CONFIGS["single_p01"], **change)


def test_unknown_config_names_the_known_ones():
    with pytest.raises(ValueError, match="unknown config 'nsub_p02'.*nsub_p01"):
        get_config("nsub_p02")
    assert len(CONFIGS) == 13 and isinstance(CONFIGS["single_p10_l010"], VariantConfig)
    assert CONFIGS["nsub_p01_dim"].lenstronomy_amp == 1.0  # the 12 paper configs and one extra
    assert CONFIGS["single_p10_l005"].correlation_length == 0.05


def test_mass_function_mean_is_the_sample_mean():
    rng = np.random.default_rng(7)
    for lo, hi, slope in ((1e6, 1e9, -1.9), (1e6, 3e10, -1.9), (1e6, 1e8, -2.0), (1e6, 1e8, -1.5)):
        m = population.sample_mass_function(rng, 400_000, lo, hi, slope)
        stderr = m.std() / np.sqrt(len(m))
        assert abs(population.mass_function_mean(lo, hi, slope) - m.mean()) < 5 * stderr, (lo, hi, slope)
    from scipy import integrate  # and against the integral, where the closed form has its log branch
    num = integrate.quad(lambda v: v**-1.0, 1e6, 1e8)[0] / integrate.quad(lambda v: v**-2.0, 1e6, 1e8)[0]
    assert abs(population.mass_function_mean(1e6, 1e8, -2.0) / num - 1) < 1e-6
