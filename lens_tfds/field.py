"""Subhalo deflections as the simulator evaluates them everywhere (the rays, the mass sheet and
the effective Einstein radius): the heavy subhalos exactly, the many light ones through their
summed field, computed on a square grid of nodes over the field of view and interpolated
(Catmull-Rom) to any point.

A light subhalo deflects by at most 7e-4" (1e8 M_sun, at Rs = 0.18"), and its field is smooth
on the node spacing except within its own cusp, so the interpolated sum costs one direct
evaluation per node instead of one per ray, ring point or edge point. Units: arcsec.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from lens_tfds import raytrace

_MARGIN = 2  # nodes beyond the field of view on each side: a Catmull-Rom stencil reaches 2


@dataclasses.dataclass(frozen=True, eq=False)
class SubhaloField:
    """One subhalo catalog's deflection. heavy, light: (K, 4) `raytrace.nfw_params` rows; fx, fy:
    (m, m) summed light deflection on the nodes (origin + spacing * (j, i)), arcsec."""

    heavy: np.ndarray
    light: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    origin: float
    spacing: float


def heavy_mask(mass, light_mass: float, count: int) -> np.ndarray:
    """Subhalos deflecting exactly: the most massive (element 0) and all of at least light_mass
    (M_sun); all `count` of them where the masses are not given (None)."""
    heavy = np.ones(count, bool) if mass is None else np.asarray(mass) >= light_mass
    heavy[0] = True
    return heavy


def build(subhalos: dict, half_width: float, spacing: float, light_mass: float) -> SubhaloField:
    """The field of a catalog (`x`, `y`, `Rs`, `alpha_Rs` arrays, arcsec, and `mass`, M_sun, without
    which all are heavy) on nodes `spacing` apart covering the square |x|, |y| <= half_width
    with the stencil margin."""
    params = raytrace.nfw_params(subhalos["x"], subhalos["y"], subhalos["Rs"], subhalos["alpha_Rs"])
    heavy = heavy_mask(subhalos.get("mass"), light_mass, len(params))
    m = int(np.ceil(2 * half_width / spacing)) + 1 + 2 * _MARGIN
    origin = -half_width - _MARGIN * spacing
    light = np.ascontiguousarray(params[~heavy])
    nodes = origin + spacing * np.arange(m)
    x = np.ascontiguousarray(np.broadcast_to(nodes[None, :], (m, m)).ravel())
    y = np.ascontiguousarray(np.broadcast_to(nodes[:, None], (m, m)).ravel())
    fx, fy = np.zeros(m * m), np.zeros(m * m)
    if len(light):
        raytrace.nfw_sum(x, y, light, fx, fy)
    return SubhaloField(np.ascontiguousarray(params[heavy]), light, fx.reshape(m, m), fy.reshape(m, m),
                        float(origin), float(spacing))


def deflection(x, y, field: SubhaloField):
    """Subhalo deflection (alpha_x, alpha_y), arcsec, at the points (x, y), shaped like x: the heavy
    subhalos exactly, the light ones interpolated (exactly off the grid)."""
    x = np.asarray(x, dtype=np.float64)
    xf = np.ascontiguousarray(x.ravel())
    yf = np.ascontiguousarray(np.broadcast_to(np.asarray(y, dtype=np.float64), x.shape).ravel())
    ax, ay = np.empty_like(xf), np.empty_like(xf)
    raytrace.subhalo_deflection(xf, yf, field.heavy, field.light, field.fx, field.fy, field.origin, field.spacing,
                                ax, ay)
    return ax.reshape(x.shape), ay.reshape(x.shape)
