"""Planar curve helpers shared by the road builder and the traffic simulation."""

from __future__ import annotations

import numpy as np


def unit(angle: np.ndarray | float) -> np.ndarray:
    """Unit vectors ``(..., 2)`` pointing along ``angle`` (radians)."""
    angle = np.asarray(angle, dtype=float)
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def wrap(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped into ``[-pi, pi)``."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def arc(origin: np.ndarray, heading: float, curvature: float,
        s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(K, 2)`` and headings ``(K,)`` at arc lengths ``s`` ``(K,)`` of a circular arc.

    The chord of an arc of length s is ``s * sinc(k s / 2)`` along ``heading + k s / 2``, which
    stays exact as the curvature goes to zero (a straight line).
    """
    half = curvature * s / 2
    chord = s * np.sinc(half / np.pi)
    points = origin + chord[:, None] * unit(heading + half)
    return points, heading + curvature * s


def polyline_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``(K,)`` of a polyline ``(K, 2)``, starting at 0."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """The polyline ``(K, 2)`` resampled at a uniform ``spacing`` (the last step may be shorter)."""
    s = polyline_lengths(points)
    targets = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    if len(targets) > 1 and targets[-1] - targets[-2] < 1e-6:
        targets = targets[:-1]
    return np.stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])], 1)


def resample_count(points: np.ndarray, count: int) -> np.ndarray:
    """The polyline ``(K, 2)`` resampled at ``count`` evenly spaced points, ends kept."""
    s = polyline_lengths(points)
    targets = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])], 1)


def bezier_turn(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float,
                samples: int = 64) -> np.ndarray:
    """A cubic Bezier ``(samples, 2)`` from ``p0`` heading ``h0`` to ``p1`` heading ``h1``.

    The control distance ``4/3 tan(dtheta/4) R`` makes the curve a near-perfect circular arc
    when the geometry allows one, so speed limits from its curvature are smooth.
    """
    chord = float(np.linalg.norm(p1 - p0))
    turn = abs(float(wrap(h1 - h0)))
    if turn < 1e-3:
        control = chord / 3
    else:
        radius = chord / (2 * np.sin(turn / 2))
        control = 4 / 3 * np.tan(turn / 4) * radius
    c0 = p0 + control * unit(h0)
    c1 = p1 - control * unit(h1)
    t = np.linspace(0.0, 1.0, samples)[:, None]
    return ((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t ** 2 * c1
            + t ** 3 * p1)


def headings(points: np.ndarray) -> np.ndarray:
    """Tangent angle ``(K,)`` at each vertex of a polyline ``(K, 2)`` (central differences)."""
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def smoothstep(x: np.ndarray) -> np.ndarray:
    """``3x^2 - 2x^3`` on ``[0, 1]``, clamped outside: a lane-change blend with zero end slopes."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def chaikin(points: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Corner-cut a polyline ``(K, 2)`` so walking paths turn smoothly; the ends are kept."""
    for _ in range(iterations):
        q = 0.75 * points[:-1] + 0.25 * points[1:]
        r = 0.25 * points[:-1] + 0.75 * points[1:]
        middle = np.stack([q, r], axis=1).reshape(-1, 2)[1:-1]
        points = np.concatenate([points[:1], middle, points[-1:]])
    return points
