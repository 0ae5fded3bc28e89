"""Convex primitives the procedural library is built from.

Every primitive is the convex hull of a point set, so each one is convex by construction and
can be handed to MuJoCo as a collision mesh unchanged. Coordinates are metres, z up.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

ArrayLike = Sequence[float] | np.ndarray

# A low-poly unit sphere (42 vertices) for capsule ends: smooth enough for contact, cheap to hull.
_UNIT_SPHERE = trimesh.creation.icosphere(subdivisions=1).vertices.copy()


def hull(points: np.ndarray) -> trimesh.Trimesh:
    """Convex hull of a point cloud as a watertight, outward-wound mesh."""
    mesh = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    return mesh


def box(size: ArrayLike, center: ArrayLike = (0.0, 0.0, 0.0),
        rotation: np.ndarray | None = None) -> trimesh.Trimesh:
    """Axis-aligned box of full edge lengths ``size`` (optionally rotated about its centre)."""
    half = 0.5 * np.asarray(size, dtype=np.float64)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                       dtype=np.float64) * half
    if rotation is not None:
        corners = corners @ np.asarray(rotation, dtype=np.float64).T
    return hull(corners + np.asarray(center, dtype=np.float64))


def ring(z: float, radius: float, sections: int, center_xy: ArrayLike = (0.0, 0.0),
         phase: float = 0.0) -> np.ndarray:
    """Points of a horizontal circle (a regular ``sections``-gon) at height ``z``."""
    ang = phase + np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    cx, cy = float(center_xy[0]), float(center_xy[1])
    return np.stack([cx + radius * np.cos(ang), cy + radius * np.sin(ang),
                     np.full(sections, z)], axis=1)


def lathe(profile: Sequence[tuple[float, float]], sections: int = 40,
          center_xy: ArrayLike = (0.0, 0.0)) -> trimesh.Trimesh:
    """Solid of revolution about the vertical axis through ``center_xy``.

    ``profile`` is a list of (z, radius). The result is the hull of the rings, which equals the
    true solid of revolution when the radius profile is concave (bulging barrels, domes,
    frustums); a waisted profile would be filled in, which is why bodies with necks are built
    from several lathe parts.
    """
    pts = [ring(z, max(r, 1e-4), sections, center_xy) for z, r in profile]
    return hull(np.concatenate(pts, axis=0))


def cylinder(radius: float, z0: float, z1: float, center_xy: ArrayLike = (0.0, 0.0),
             sections: int = 40) -> trimesh.Trimesh:
    """Vertical cylinder between heights ``z0`` and ``z1``."""
    return lathe([(z0, radius), (z1, radius)], sections, center_xy)


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to ``axis`` (and to each other)."""
    axis = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    return u, v


def rod(p0: ArrayLike, p1: ArrayLike, radius: float, sections: int = 16) -> trimesh.Trimesh:
    """Cylinder of ``radius`` from ``p0`` to ``p1`` (flat ends)."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    u, v = _frame(p1 - p0)
    ang = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    circle = radius * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
    return hull(np.concatenate([p0 + circle, p1 + circle], axis=0))


def capsule(p0: ArrayLike, p1: ArrayLike, radius: float) -> trimesh.Trimesh:
    """Capsule (hull of two spheres): handle and arch segments, so polyline joints stay smooth."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    sph = _UNIT_SPHERE * radius
    return hull(np.concatenate([p0 + sph, p1 + sph], axis=0))


def flat_bar(p0: ArrayLike, p1: ArrayLike, width: float, thickness: float,
             up: ArrayLike = (0.0, 0.0, 1.0)) -> trimesh.Trimesh:
    """Rectangular bar from ``p0`` to ``p1``; ``thickness`` is measured along ``up``."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    axis /= np.linalg.norm(axis)
    up = np.asarray(up, dtype=np.float64)
    side = np.cross(up, axis)
    side /= np.linalg.norm(side)
    up = np.cross(axis, side)
    corners = [p + s * 0.5 * width * side + t * 0.5 * thickness * up
               for p in (p0, p1) for s in (-1, 1) for t in (-1, 1)]
    return hull(np.array(corners))


def wall_sector(a0: float, a1: float, z0: float, z1: float, r_in0: float, r_out0: float,
                r_in1: float, r_out1: float, center_xy: ArrayLike = (0.0, 0.0)) -> trimesh.Trimesh:
    """One convex piece of a round (possibly flared) wall between angles ``a0`` and ``a1``.

    Radii are given at the bottom (``z0``) and top (``z1``). A ring of such sectors makes an
    open bowl or basket whose every collision part is convex.
    """
    cx, cy = float(center_xy[0]), float(center_xy[1])
    pts = []
    for a in (a0, a1):
        c, s = np.cos(a), np.sin(a)
        for z, r_in, r_out in ((z0, r_in0, r_out0), (z1, r_in1, r_out1)):
            pts.append([cx + r_in * c, cy + r_in * s, z])
            pts.append([cx + r_out * c, cy + r_out * s, z])
    return hull(np.array(pts))


def arc_points(center: ArrayLike, radius_u: float, radius_v: float, u: ArrayLike, v: ArrayLike,
               a0: float, a1: float, n: int) -> np.ndarray:
    """``n`` points on an elliptic arc ``center + ru cos(a) u + rv sin(a) v``, a in [a0, a1]."""
    center = np.asarray(center, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    ang = np.linspace(a0, a1, n)
    return center + radius_u * np.cos(ang)[:, None] * u + radius_v * np.sin(ang)[:, None] * v


def polyline_capsules(points: np.ndarray, radius: float) -> list[trimesh.Trimesh]:
    """Capsules along consecutive points (an arched handle from straight segments)."""
    return [capsule(points[i], points[i + 1], radius) for i in range(len(points) - 1)]


def tapered_rod(p0: ArrayLike, p1: ArrayLike, r0: float, r1: float,
                sections: int = 16) -> trimesh.Trimesh:
    """Truncated cone from ``p0`` (radius ``r0``) to ``p1`` (radius ``r1``): spouts, lamp poles."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    u, v = _frame(p1 - p0)
    ang = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    circle = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v
    return hull(np.concatenate([p0 + r0 * circle, p1 + r1 * circle], axis=0))


def rounded_box(size: ArrayLike, radius: float,
                center: ArrayLike = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Box of full size ``size``, edges and corners rounded by ``radius`` (hull of 8 spheres)."""
    half = 0.5 * np.asarray(size, dtype=np.float64) - radius
    center = np.asarray(center, dtype=np.float64)
    sph = _UNIT_SPHERE * radius
    pts = [center + np.array([sx, sy, sz]) * half + sph
           for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    return hull(np.concatenate(pts, axis=0))


def transform(mesh: trimesh.Trimesh, matrix: np.ndarray) -> trimesh.Trimesh:
    """A transformed copy (primitives are shared building blocks, never mutate in place)."""
    out = mesh.copy()
    out.apply_transform(matrix)
    return out
