"""Planck15 distances, the lenstronomy unit conversions, and the host mass M_host."""
from __future__ import annotations

import functools

import numpy as np
from astropy.cosmology import Planck15
from lenstronomy.Cosmo.lens_cosmo import LensCosmo


@functools.lru_cache(maxsize=None)
def lens_cosmo(z_lens: float, z_source: float) -> LensCosmo:
    """lenstronomy's LensCosmo for Planck15 (cached: one per process)."""
    return LensCosmo(z_lens=z_lens, z_source=z_source, cosmo=Planck15)


@functools.lru_cache(maxsize=None)
def arcsec_per_kpc(z: float) -> float:
    """Angle subtended by 1 proper kpc at redshift z, arcsec (Planck15)."""
    return float(Planck15.arcsec_per_kpc_proper(z).value)


@functools.lru_cache(maxsize=None)
def _nfw_unit_angles(concentration: float, z_lens: float, z_source: float) -> tuple[float, float]:
    return tuple(float(v) for v in lens_cosmo(z_lens, z_source).nfw_physical2angle(1.0, concentration))


def nfw_angles(mass, concentration: float, z_lens: float, z_source: float):
    """lenstronomy NFW parameters of M200 masses (M_sun), today's conversion.

    Returns (Rs, alpha_Rs): scale radius and deflection at Rs, both arcsec, arrays like `mass`.
    At fixed concentration r200, hence Rs, grows as M^(1/3) and alpha_Rs as rho0 Rs^2, so
    lenstronomy's `nfw_physical2angle` of 1 M_sun, scaled, is its value for any mass (to
    rounding), without astropy distances per catalog.
    """
    return _scaled(mass, _nfw_unit_angles(float(concentration), float(z_lens), float(z_source)))


def _scaled(mass, unit_angles: tuple[float, float]):
    """(Rs, alpha_Rs) of M200 masses from those of 1 M_sun: Rs ~ M^(1/3), alpha_Rs ~ M^(2/3)."""
    scale = np.cbrt(np.asarray(mass, dtype=np.float64))
    return unit_angles[0] * scale, unit_angles[1] * scale**2


# lenstronomy's NFWParam.rhoc until 2020-12-12: the z = 0 critical density, h^2 M_sun / Mpc^3
RHO_CRIT0_2019 = 2.77536627e11
_ARCSEC = np.pi / 180 / 3600  # radians
_LN_HALF = np.log(0.5)


@functools.lru_cache(maxsize=None)
def _nfw_unit_angles_2019(concentration: float, z_lens: float, z_source: float) -> tuple[float, float]:
    lc = lens_cosmo(z_lens, z_source)
    h = float(Planck15.H0.value) / 100
    a_z = 1.0 / (1.0 + z_lens)
    r200 = (3 * h / (4 * np.pi * RHO_CRIT0_2019 * 200)) ** (1 / 3) / h * a_z  # Mpc, physical, of 1 M_sun
    c = concentration
    rho0 = 200 / 3 * RHO_CRIT0_2019 * c**3 / (np.log(1 + c) - c / (1 + c)) * h**2 / a_z**3  # M_sun / Mpc^3
    rs = r200 / c
    alpha_rs = 4 * rho0 * rs**2 * (1 + _LN_HALF)  # M_sun / Mpc^2
    return float(rs / lc.dd / _ARCSEC), float(alpha_rs / lc.sigma_crit / lc.dd / _ARCSEC)


def nfw_angles_2019(mass, concentration: float, z_lens: float, z_source: float):
    """lenstronomy NFW parameters of M200 masses (M_sun) as lenstronomy's
    `LensCosmo.nfw_physical2angle` gave them when the paper was written (before 2020-12-12):
    r200 encloses 200 x the z = 0 critical density in comoving units, a physical threshold of
    200 rho_crit,0 (1 + z_lens)^3. Returns (Rs, alpha_Rs), arcsec, arrays like `mass`; the
    same M^(1/3) and M^(2/3) scalings as `nfw_angles`."""
    return _scaled(mass, _nfw_unit_angles_2019(float(concentration), float(z_lens), float(z_source)))


def nfw_angles_of(convention: str, mass, concentration: float, z_lens: float, z_source: float):
    """(Rs, alpha_Rs), arcsec, of M200 masses (M_sun) in the named convention: "2019"
    (`nfw_angles_2019`) or "current" (`nfw_angles`, today's lenstronomy)."""
    if convention == "2019":
        return nfw_angles_2019(mass, concentration, z_lens, z_source)
    if convention == "current":
        return nfw_angles(mass, concentration, z_lens, z_source)
    raise ValueError(f"unknown NFW convention {convention!r}; known: '2019', 'current'")


def sigma_crit_arcsec2(z_lens: float, z_source: float) -> float:
    """Critical surface density in M_sun per arcsec^2."""
    return float(lens_cosmo(z_lens, z_source).sigma_crit_angle)


def host_mass(theta_E: float, fov: float, z_lens: float, z_source: float) -> float:
    """M_host in M_sun: the projected mass of the round SIE (an SIS, kappa = theta_E / 2r) centred
    in the square field of view of side `fov` arcsec.

    The square integral of 1/r over [-a, a]^2 is 8 a asinh(1), so M_host = Sigma_crit * 4 a
    asinh(1) theta_E. It is a constant of the variant [choice]: about 3.85e11 M_sun here.
    """
    half = fov / 2.0
    return sigma_crit_arcsec2(z_lens, z_source) * 4.0 * half * np.arcsinh(1.0) * theta_E
