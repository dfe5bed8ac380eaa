"""Plane geometry shared by the world's modules: angle wrapping and direction vectors,
polyline arc lengths and parallel offsets, the curvature-integrated centre lines of roads and
junction turns, lane polygons, and the clearance between two moving boxes."""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np
from shapely.geometry import Polygon

TURN_RAMP = 0.3  # clothoid-like ramps of junction turns (fraction of the turn)


def wrap_angle(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def direction_vector(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def polyline_length(points: np.ndarray) -> float:
    """Arc length of a polyline (K, 2): the sum of its segment lengths."""
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def cumulative_length(points: np.ndarray) -> np.ndarray:
    """(K,) arc length from the first point to each point of a polyline (K, 2); starts at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


# --------------------------------------------------------------------------------------------
# Curve geometry
# --------------------------------------------------------------------------------------------


def integrate_curvature(start: np.ndarray, heading: float, kappa: np.ndarray, ds: float) -> Tuple[np.ndarray, np.ndarray]:
    """Points (N+1, 2) and headings (N+1,) of the curve with curvature ``kappa`` per step ``ds``."""
    headings = heading + np.concatenate([[0.0], np.cumsum(kappa * ds)])
    mid = 0.5 * (headings[:-1] + headings[1:])
    steps = np.stack([np.cos(mid), np.sin(mid)], axis=1) * ds
    xy = np.asarray(start, dtype=float) + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return xy, headings


def bump_kappa(length: float, angle: float, ds: float, ramp: float = 0.5) -> np.ndarray:
    """Curvature per step ``ds`` of a smooth turn of total ``angle``: curvature rises from zero
    with a sin^2 ramp over the first ``ramp`` fraction, holds, and falls back to zero at the end
    (``ramp`` = 0.5: a pure sin^2 bump; smaller: closer to a circular arc)."""
    n = max(2, int(round(length / ds)))
    u = (np.arange(n) + 0.5) / n
    shape = np.ones(n)
    rising, falling = u < ramp, u > 1.0 - ramp
    shape[rising] = np.sin(np.pi * u[rising] / (2 * ramp)) ** 2
    shape[falling] = np.sin(np.pi * (1.0 - u[falling]) / (2 * ramp)) ** 2
    return angle * shape / (shape.sum() * ds)


def offset_polyline(xy: np.ndarray, heading: np.ndarray, distance: float) -> np.ndarray:
    """Parallel curve ``distance`` to the left (negative: right)."""
    return xy + distance * np.stack([-np.sin(heading), np.cos(heading)], axis=1)


def headings_of(xy: np.ndarray) -> np.ndarray:
    d = np.gradient(xy, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def connector_curve(p: np.ndarray, hp: float, q: np.ndarray, hq: float, ds: float = 0.25) -> Tuple[np.ndarray, np.ndarray]:
    """Smooth centre line from pose (p, hp) to pose (q, hq): a quintic lane shift when the
    headings agree, otherwise straight + symmetric sin^2 turn (+ straight) so that curvature is
    zero where it joins the lanes."""
    turn = float(wrap_angle(hq - hp))
    if abs(turn) < 1e-3:
        c, s = np.cos(hp), np.sin(hp)
        dx, dy = (q - p) @ np.array([[c, -s], [s, c]])
        if dx <= 0:
            raise ValueError("connector end lies behind its start")
        n = max(4, int(np.ceil(dx / ds)))
        u = np.linspace(0.0, 1.0, n + 1)
        lx = u * dx
        ly = dy * (10 * u**3 - 15 * u**4 + 6 * u**5)
        xy = p + np.stack([lx * c - ly * s, lx * s + ly * c], axis=1)
        return xy, headings_of(xy)
    u_dir, w_dir = direction_vector(hp), direction_vector(hq)
    a, b = np.linalg.solve(np.stack([u_dir, w_dir], axis=1), q - p)
    if a <= 0 or b <= 0:
        raise ValueError("connector tangents do not meet ahead of the start")
    d = min(a, b)
    # unit-length turn: distance from its start to the meeting point of the end tangents
    unit_xy, _ = integrate_curvature(np.zeros(2), 0.0, bump_kappa(1.0, turn, 1.0 / 400, TURN_RAMP), 1.0 / 400)
    ua, _ = np.linalg.solve(np.stack([np.array([1.0, 0.0]), direction_vector(turn)], axis=1), unit_xy[-1])
    length = d / ua
    pre = a - d
    pieces = []
    start = p.copy()
    if pre > 1e-3:
        n = max(1, int(np.ceil(pre / ds)))
        pieces.append(np.linspace(start, start + pre * u_dir, n + 1)[:-1])
        start = start + pre * u_dir
    step = length / max(8, int(round(length / ds)))
    curve, _ = integrate_curvature(start, hp, bump_kappa(length, turn, step, TURN_RAMP), step)
    post = float(np.linalg.norm(q - curve[-1]))
    if post > 0.05:
        pieces.append(curve[:-1])
        n = max(1, int(np.ceil(post / ds)))
        pieces.append(np.linspace(curve[-1], q, n + 1))
    else:
        # no closing straight: spread the (sub-millimetre) integration error along the turn
        u = np.linspace(0.0, 1.0, len(curve))[:, None]
        pieces.append(curve + u * (q - curve[-1]))
    xy = np.concatenate(pieces)
    return xy, headings_of(xy)


def polygon_between(left: np.ndarray, right: np.ndarray) -> Polygon:
    poly = Polygon(np.concatenate([left, right[::-1]]))
    if not poly.is_valid:
        poly = poly.buffer(0)
    return poly


def as_polygon(geom) -> Polygon:
    """Single Polygon of a union (tiny gaps closed; a convex hull as the last resort)."""
    if geom.geom_type == "Polygon":
        return geom
    closed = geom.buffer(0.05).buffer(-0.05)
    if closed.geom_type == "Polygon":
        return closed
    return geom.convex_hull


# --------------------------------------------------------------------------------------------
# Clearance of moving boxes
# --------------------------------------------------------------------------------------------


def _circles(xy: np.ndarray, heading: np.ndarray, length: float, width: float, n: int = 3) -> Tuple[np.ndarray, float]:
    """Centres (T, n, 2) and radius of n circles covering an oriented box."""
    seg = length / n
    offsets = (np.arange(n) + 0.5) * seg - length / 2
    d = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    centres = xy[:, None, :] + offsets[None, :, None] * d[:, None, :]
    return centres, math.hypot(seg / 2, width / 2)


def box_clearance(a_xy, a_h, a_size, a_valid, b_xy, b_h, b_size, b_valid) -> float:
    """Smallest gap between two boxes over the time steps where both exist (circle cover)."""
    both = a_valid & b_valid
    if not both.any():
        return np.inf
    ca, ra = _circles(a_xy[both], a_h[both], a_size[0], a_size[1])
    cb, rb = _circles(b_xy[both], b_h[both], b_size[0], b_size[1])
    d = np.linalg.norm(ca[:, :, None, :] - cb[:, None, :, :], axis=-1)
    return float(d.min() - ra - rb)
