"""Convex inner approximations used by the local problems.

* 2-norm balls ||v|| <= r become inscribed polytopes {v : C v <= r·s}: every point of
  the polytope lies in the ball (its vertices are on or inside the sphere).
* The non-convex "stay outside a ball" constraints (6), (16) become half-spaces
  tangent to the ball along the direction of a reference plan: a point in the
  half-space satisfies the true constraint (Cauchy-Schwarz).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from groundstation.control.types import FloatArray, frozen_array
from groundstation.errors import ModelError


@dataclass(frozen=True, slots=True)
class InscribedPolytope:
    """Unit-ball inner approximation {v : normals @ v <= offset} ⊂ {||v|| <= 1}.

    Scale both sides by r for a ball of radius r.

    Attributes:
        normals: (k, m) unit outward normals.
        offset: Common right-hand side (< 1) so the polytope's vertices lie on the unit sphere.
        vertices: (v, m) vertices of the polytope (all of norm <= 1).
    """

    normals: FloatArray
    offset: float
    vertices: FloatArray


def _vertices(normals: np.ndarray, offset: float) -> np.ndarray:
    """Vertices of {v : normals v <= offset} by enumerating m-subsets (small k only)."""
    k, m = normals.shape
    found = []
    for rows in itertools.combinations(range(k), m):
        sub = normals[list(rows)]
        if abs(np.linalg.det(sub)) < 1e-9:
            continue
        v = np.linalg.solve(sub, np.full(m, offset))
        if np.all(normals @ v <= offset + 1e-9):
            found.append(v)
    verts = np.unique(np.round(np.array(found), 12), axis=0)
    return verts


@lru_cache(maxsize=16)
def inscribed_polytope(dim: int, sides: int) -> InscribedPolytope:
    """Inner polytope of the unit ball in ``dim`` dimensions.

    In 2-D it is the regular ``sides``-gon (offset cos(π/sides)). In 3-D the normals
    are the two poles and ``sides`` azimuths on each of the rings at ±45° and 0°
    elevation (alternate rings rotated by half a step); the offset is chosen from the
    computed vertices so that the farthest vertex lies on the unit sphere.

    Args:
        dim: 2 or 3.
        sides: Number of azimuths (>= 4).
    """
    if dim not in (2, 3) or sides < 4:
        raise ModelError(f"no inscribed polytope for dim={dim}, sides={sides}")
    if dim == 2:
        angles = 2.0 * np.pi * (np.arange(sides) + 0.5) / sides
        normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    else:
        rows = [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])]
        for ring, elevation in enumerate((-np.pi / 4, 0.0, np.pi / 4)):
            shift = 0.5 if ring % 2 else 0.0
            for s in range(sides):
                az = 2.0 * np.pi * (s + shift) / sides
                rows.append(
                    np.array(
                        [
                            np.cos(elevation) * np.cos(az),
                            np.cos(elevation) * np.sin(az),
                            np.sin(elevation),
                        ]
                    )
                )
        normals = np.array(rows)
    verts = _vertices(normals, 1.0)
    scale = float(np.max(np.linalg.norm(verts, axis=1)))
    offset = 1.0 / scale
    return InscribedPolytope(frozen_array(normals), offset, frozen_array(verts * offset))


def separating_normal(point: FloatArray, other: FloatArray, fallback: FloatArray) -> FloatArray:
    """Unit vector from ``other`` to ``point``, or ``fallback`` if they coincide.

    The half-space n·(q - o) >= r then implies ||q - o|| >= r, for any unit n.
    """
    diff = np.asarray(point, dtype=float) - np.asarray(other, dtype=float)
    norm = np.linalg.norm(diff, axis=-1, keepdims=True)
    fb = np.broadcast_to(fallback, diff.shape)
    safe = norm[..., 0] > 1e-9
    out = np.where(safe[..., None], diff / np.where(norm > 1e-9, norm, 1.0), fb)
    return np.asarray(out, dtype=float)
