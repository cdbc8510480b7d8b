"""Exact integration of the unicycle of eq. (1) with controls held over a period.

Within a period the acceleration ``a`` and yaw rate ``w`` are constant, so speed and heading
change linearly and the displacement is the closed-form integral

    dz = e^{i theta0} (v0 t E1(i w t) + a t^2 E2(i w t)),
    E1(z) = (e^z - 1) / z,    E2(z) = (e^z (z - 1) + 1) / z^2,

evaluated by its power series for small |z| (no cancellation) and in closed form otherwise. The
speed limits 0 <= v <= v_max split the period where the speed saturates. This is exact up to
floating point, so the planner's rollouts and the simulated vehicle follow the same path and the
safety guarantee of Prop. 4.1 carries over without a sub-stepping margin.

Frame: map frame, x east, y north, theta counter-clockwise from east (companion/DESIGN.md §2).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _e1e2(z: complex) -> tuple[complex, complex]:
    if abs(z) < 0.5:
        # E1 = sum z^k / (k+1)!,  E2 = sum z^k / (k! (k+2))
        e1 = 0j
        e2 = 0j
        term = 1.0 + 0j  # z^k / k!
        for k in range(14):
            e1 += term / (k + 1)
            e2 += term / (k + 2)
            term = term * z / (k + 1)
        return e1, e2
    ez = np.exp(z)
    return (ez - 1.0) / z, (ez * (z - 1.0) + 1.0) / (z * z)


@njit(cache=True, inline="always")
def _phase_e(x: float, y: float, th: float, v: float, a: float, w: float, t: float, e1: complex, e2: complex):
    dz = (math.cos(th) + 1j * math.sin(th)) * (v * t * e1 + a * t * t * e2)
    return x + dz.real, y + dz.imag, th + w * t, v + a * t


@njit(cache=True)
def _phase(x: float, y: float, th: float, v: float, a: float, w: float, t: float):
    if t <= 0.0:
        return x, y, th, v
    e1, e2 = _e1e2(1j * w * t)
    return _phase_e(x, y, th, v, a, w, t, e1, e2)


@njit(cache=True)
def advance(x: float, y: float, th: float, v: float, a: float, w: float, t: float, v_max: float):
    """State after ``t`` seconds of acceleration ``a`` (m/s^2) and yaw rate ``w`` (rad/s).

    The speed saturates at 0 and ``v_max``; ``v`` is assumed to start inside [0, v_max].
    Returns ``(x, y, theta, v)``; theta is not wrapped.
    """
    e1, e2 = series(w, t)
    return advance_series(x, y, th, v, a, w, t, v_max, e1, e2)


@njit(cache=True, inline="always")
def series(w: float, t: float) -> tuple[complex, complex]:
    """E1 and E2 of a whole period of ``t`` seconds at yaw rate ``w``: what :func:`advance_series`
    takes, so a caller holding ``w`` and ``t`` over many periods computes them once."""
    return _e1e2(1j * w * t)


@njit(cache=True)
def advance_series(
    x: float, y: float, th: float, v: float, a: float, w: float, t: float, v_max: float, e1: complex, e2: complex
):
    """:func:`advance` given ``e1, e2 = series(w, t)`` (used when the speed does not saturate:
    the same arithmetic, so the same result bit for bit)."""
    if a > 0.0 and v + a * t > v_max:
        t1 = max((v_max - v) / a, 0.0)
        x, y, th, v = _phase(x, y, th, v, a, w, t1)
        x, y, th, _ = _phase(x, y, th, v_max, 0.0, w, t - t1)
        return x, y, th, v_max
    if a < 0.0 and v + a * t < 0.0:
        t1 = max(v / -a, 0.0)
        x, y, th, _ = _phase(x, y, th, v, a, w, t1)
        return x, y, th + w * (t - t1), 0.0
    if t <= 0.0:
        return x, y, th, v
    return _phase_e(x, y, th, v, a, w, t, e1, e2)


def advance_py(x: float, y: float, th: float, v: float, a: float, w: float, t: float, v_max: float):
    """Python-float convenience wrapper of :func:`advance`."""
    return tuple(
        float(q) for q in advance(float(x), float(y), float(th), float(v), float(a), float(w), float(t), float(v_max))
    )
