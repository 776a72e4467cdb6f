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
    """lenstronomy NFW parameters of M200 masses (M_sun).

    Returns (Rs, alpha_Rs): scale radius and deflection at Rs, both arcsec, arrays like `mass`.
    At fixed concentration r200, hence Rs, grows as M^(1/3) and alpha_Rs as rho0 Rs^2, so
    lenstronomy's `nfw_physical2angle` of 1 M_sun, scaled, is its value for any mass (to
    rounding), without astropy distances per catalog.
    """
    mass = np.asarray(mass, dtype=np.float64)
    rs1, alpha1 = _nfw_unit_angles(float(concentration), float(z_lens), float(z_source))
    scale = np.cbrt(mass)
    return rs1 * scale, alpha1 * scale**2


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
