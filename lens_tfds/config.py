"""Dataset variants: one frozen dataclass per variant and the table of the 12 paper configs
and one extra.

Every number that defines an image lives here, in the units the simulator uses (arcsec, M_sun,
seconds), so a variant is fully described by its config and nothing else.

Frame of every image: arcsec, origin at the image centre, x along array columns and y along rows;
pixel [i, j] of an n x n image with pixels d wide has its centre at (x0 + j d, x0 + i d), where
x0 = -(n - 1) d / 2 (`pixel_centres`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

POPULATIONS = ("single", "nsub", "fsub", "anywhere")
AMP_UNITS = ("pixel", "arcsec2")
# Where sigma = p x the mean noiseless signal is taken: "annulus", every pixel of theta_E +-
# mask_half_width (builder 3.0.0); "arc_pixels", those above arc_fraction of its maximum (2.x).
SIGMA_REGIONS = ("annulus", "arc_pixels")
# M200 -> (Rs, alpha_Rs): "2019", lenstronomy's LensCosmo before 2020-12-12 (r200 from
# 200 rho_crit,0 (1 + z)^3, builder 3.0.0); "current", today's 200 rho_crit(z_lens) (2.x).
NFW_CONVENTIONS = ("2019", "current")
SPLITS = {"train": 0.8, "validation": 0.1, "test": 0.1}


@dataclasses.dataclass(frozen=True, kw_only=True)
class VariantConfig:
    """One dataset variant of the paper (simulation.md, "Dataset variants").

    Attributes are physical settings: arcsec for angles, M_sun for masses, seconds for time.
    """

    name: str
    population: str
    p: float  # Gaussian sigma as a fraction of the mean noiseless signal in `sigma_region`
    correlation_length: float = 0.0  # arcsec; 0 means white Gaussian noise
    num_pixels: int = 79
    fov: float = 5.0  # arcsec, side of the square field of view
    z_lens: float = 0.2
    z_source: float = 0.6
    theta_E: float = 1.0  # arcsec, SIE Einstein radius
    psf_fwhm: float = 0.07  # arcsec
    exposure_time: float = 1000.0  # s
    # Each clump's amplitude (Sersic surface brightness at R_sersic), in `source_amp_unit`:
    # "pixel" is counts/s per pixel area, the paper's "unity ... integrated over units of an
    # angle squared"; "arcsec2" is counts/s/arcsec^2, lenstronomy's unit since 0.6.0.
    source_amp: float = 1.0
    source_amp_unit: str = "pixel"
    sigma_region: str = "annulus"
    concentration: float = 15.0
    nfw_convention: str = "2019"
    # R_sersic along the semi-major axis (lenstronomy before 2021-06-29, builder 3.0.0), or the
    # product average sqrt(a b) (today's default, builder 2.x)
    sersic_major_axis: bool = True
    m_min: float = 1e6  # M_sun
    m_split: float = 1e9  # M_sun, boundary of the two m_high halves
    m_range: tuple[float, float] = (1e8, 1e11)  # M_sun, range of m_high
    mass_slope: float = -1.9  # dN/dm ~ m^slope
    nsub_mean: float = 60.0
    nsub_std: float = 15.0
    fsub_target: float = 0.01
    fsub_tolerance: float = 0.0005
    ring_band: float = 0.25  # arcsec, |theta_E - r_high| <= ring_band
    mask_half_width: float = 0.35  # arcsec, annulus theta_E +- this for threshold and noise
    arc_fraction: float = 0.1  # arc pixels exceed this fraction of the annulus maximum
    num_examples: int = 100_000

    def __post_init__(self):
        problems = []
        if self.population not in POPULATIONS:
            problems.append(f"population {self.population!r} is not one of {POPULATIONS}")
        if not 0 <= self.p < 10:
            problems.append(f"p = {self.p} must be a non-negative fraction")
        if self.correlation_length < 0:
            problems.append(f"correlation_length = {self.correlation_length} must be >= 0")
        if self.num_pixels <= 0:
            problems.append(f"num_pixels = {self.num_pixels} must be positive")
        if self.fov <= 0:
            problems.append(f"fov = {self.fov} must be positive")
        if not self.z_source > self.z_lens > 0:
            problems.append(f"need 0 < z_lens < z_source, got {self.z_lens}, {self.z_source}")
        low, high = self.m_range
        if not self.m_min < low < self.m_split < high:
            problems.append(
                f"need m_min < m_range[0] < m_split < m_range[1] (m_high inside the mass function), "
                f"got {self.m_min:g} < {low:g} < {self.m_split:g} < {high:g}")
        if self.num_examples < 10 or self.num_examples % 20:
            problems.append(f"num_examples = {self.num_examples} must be a positive multiple of 20")
        if self.source_amp_unit not in AMP_UNITS:
            problems.append(f"source_amp_unit {self.source_amp_unit!r} is not one of {AMP_UNITS}")
        if self.sigma_region not in SIGMA_REGIONS:
            problems.append(f"sigma_region {self.sigma_region!r} is not one of {SIGMA_REGIONS}")
        if self.nfw_convention not in NFW_CONVENTIONS:
            problems.append(f"nfw_convention {self.nfw_convention!r} is not one of {NFW_CONVENTIONS}")
        if not self.source_amp > 0:
            problems.append(f"source_amp = {self.source_amp} must be positive")
        if self.psf_fwhm <= 0 or self.exposure_time <= 0:
            problems.append("psf_fwhm and exposure_time must be positive")
        if problems:
            raise ValueError(f"invalid config {self.name!r}: " + "; ".join(problems))

    @property
    def pixel_scale(self) -> float:
        """Pixel side in arcsec."""
        return self.fov / self.num_pixels

    @property
    def lenstronomy_amp(self) -> float:
        """A clump's amplitude in lenstronomy's units, counts/s/arcsec^2 at R_sersic."""
        if self.source_amp_unit == "pixel":
            return self.source_amp / self.pixel_scale ** 2
        return self.source_amp

    @property
    def split_sizes(self) -> dict[str, int]:
        """Number of examples in each split (80/10/10)."""
        return {s: int(round(f * self.num_examples)) for s, f in SPLITS.items()}


def first_pixel_centre(num_pixels: int, pixel_scale: float) -> float:
    """x0: the centre (arcsec) of pixel 0 along either axis, -(n - 1) d / 2."""
    return float(-(num_pixels - 1) / 2 * pixel_scale)


def pixel_centres(num_pixels: int, pixel_scale: float) -> np.ndarray:
    """(n,) float64: the pixel centres along either axis, arcsec, x0 + d * (0, 1, ..., n - 1).
    Column j of the image sits at x = centres[j], row i at y = centres[i]."""
    return first_pixel_centre(num_pixels, pixel_scale) + pixel_scale * np.arange(num_pixels)


_TABLE = (
    [(f"{pop}_p{p:02d}", pop, p / 100, 0.0) for pop in ("single", "nsub", "fsub") for p in (1, 10, 33)]
    + [(f"single_p10_l{round(L * 100):03d}", "single", 0.10, L) for L in (0.05, 0.1)]
    + [("anywhere_p01", "anywhere", 0.01, 0.0)]
)

CONFIGS: dict[str, VariantConfig] = {
    name: VariantConfig(name=name, population=pop, p=p, correlation_length=L)
    for name, pop, p, L in _TABLE
}
# Not in the paper: nsub_p01's lenses at builder 1.x's brightness (amp 1 per arcsec^2, 250 times
# fainter), an axis of sensitivity against source brightness.
CONFIGS["nsub_p01_dim"] = VariantConfig(name="nsub_p01_dim", population="nsub", p=0.01,
                                        source_amp=1.0, source_amp_unit="arcsec2")


def get_config(name: str) -> VariantConfig:
    """The config called `name`, or a ValueError listing the known names."""
    try:
        return CONFIGS[name]
    except KeyError:
        raise ValueError(f"unknown config {name!r}; known configs: {', '.join(CONFIGS)}") from None
