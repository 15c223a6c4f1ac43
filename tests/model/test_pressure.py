"""Pressure map (1): round trip, non-negativity, the minimum-pressure choice, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from labd.model import (
    CHAMBER_DIRECTIONS,
    ChamberLimits,
    bending_moment,
    chamber_pressures,
    limit_pressures,
    planar_moment,
    pressures_for_moment,
)

moments = st.floats(0.0, 10.0)
planes = st.floats(-math.pi, math.pi)
calibrations = st.floats(1e-4, 10.0)
pressure = st.floats(-5.0, 10.0)
limit = st.floats(0.1, 5.0)


def paper_formula(p: np.ndarray, c: float) -> tuple[float, float]:
    """(1.a) and (1.b) exactly as the paper writes them (an independent computation)."""
    p0, p1, p2 = p
    u = c * math.sqrt(max(0.0, p0**2 + p1**2 + p2**2 - p0 * p1 - p1 * p2 - p0 * p2))
    phi = math.atan2(math.sqrt(3) * (p1 - p2), p1 + p2 - 2 * p0)
    return u, phi


def angle_between(a: float, b: float) -> float:
    return abs(math.remainder(a - b, math.tau))


@given(moments, planes, calibrations)
def test_round_trip_recovers_moment_and_plane(u: float, phi: float, c: float) -> None:
    back = bending_moment(chamber_pressures(u, phi, c), c)
    assert back.u == pytest.approx(u, rel=1e-9, abs=1e-12)
    if u > 1e-9:
        assert angle_between(back.phi, phi) < 1e-7


@given(moments, planes, calibrations)
def test_pressures_are_never_negative_and_one_chamber_vents(u: float, phi: float, c: float) -> None:
    p = chamber_pressures(u, phi, c)
    assert p.shape == (3,)
    assert np.all(p >= 0.0)
    assert np.min(p) == 0.0


@given(moments, planes, calibrations)
def test_vented_chamber_is_the_one_facing_away_from_phi(u: float, phi: float, c: float) -> None:
    p = chamber_pressures(u, phi, c)
    facing = CHAMBER_DIRECTIONS @ np.array([math.cos(phi), math.sin(phi)])
    # Ties (phi exactly on a chamber's axis) leave two candidates at zero pressure.
    assert p[np.argmin(facing)] == pytest.approx(0.0, abs=1e-9 * (1 + u / c))


@given(st.tuples(pressure, pressure, pressure).map(np.array), calibrations)
def test_vector_form_equals_the_papers_closed_form(p: np.ndarray, c: float) -> None:
    p = np.abs(p)
    u, phi = paper_formula(p, c)
    moment = bending_moment(p, c)
    # Compare u^2: the closed form's square root amplifies its rounding near u = 0.
    scale = c**2 * (1 + float(p @ p))
    assert moment.u**2 == pytest.approx(u**2, abs=1e-12 * scale)
    if u > 1e-6 * math.sqrt(scale):
        assert angle_between(moment.phi, phi) < 1e-7


@given(st.tuples(pressure, pressure, pressure).map(np.array), calibrations)
def test_minimum_pressure_choice_is_least_among_equivalent_inputs(p: np.ndarray, c: float) -> None:
    """Any non-negative P with the same (u, phi) is P_min plus a common pressure."""
    p = np.abs(p)
    moment = bending_moment(p, c)
    p_min = chamber_pressures(moment.u, moment.phi, c)
    common = p - p_min
    assert np.allclose(common, common.mean(), atol=1e-8 * (1 + np.abs(p).max()))
    assert np.all(p_min <= p + 1e-8 * (1 + np.abs(p).max()))


@given(st.floats(-math.pi / 3 + 1e-3, math.pi / 3 - 1e-3), st.floats(0.01, 5.0))
def test_intermediate_planes_follow_p1_equals_m_p2(phi: float, u: float) -> None:
    """Between chambers 1 and 2, P0 vents and tan(phi) = sqrt(3) (m - 1) / (m + 1)."""
    p0, p1, p2 = chamber_pressures(u, phi, c=1.0)
    assert p0 == 0.0
    m = p1 / p2
    assert math.tan(phi) == pytest.approx(math.sqrt(3) * (m - 1) / (m + 1), rel=1e-9, abs=1e-12)


def test_negative_moment_bends_the_other_way() -> None:
    forward = chamber_pressures(1.0, 0.3, 0.5)
    backward = chamber_pressures(-1.0, 0.3 + math.pi, 0.5)
    assert np.allclose(forward, backward, atol=1e-12)


@given(st.tuples(pressure, pressure, pressure).map(np.array), st.tuples(limit, limit, limit))
def test_limits_are_respected_and_flagged(
    p: np.ndarray, max_bar: tuple[float, float, float]
) -> None:
    command = limit_pressures(p, ChamberLimits(max_bar))
    out = command.pressures_bar
    assert np.all(out >= 0.0)
    assert np.all(out <= np.array(max_bar))
    inside = bool(np.all(p >= 0) and np.all(p <= np.array(max_bar)))
    assert command.clamped is (not inside)
    if inside:
        assert np.array_equal(out, p)


@given(moments, planes, st.floats(1e-3, 1.0), st.tuples(limit, limit, limit))
def test_saturation_keeps_the_bending_plane(
    u: float, phi: float, c: float, max_bar: tuple[float, float, float]
) -> None:
    wanted = chamber_pressures(u, phi, c)
    command = pressures_for_moment(u, phi, c, ChamberLimits(max_bar))
    got = bending_moment(command.pressures_bar, c)
    assert got.u <= u * (1 + 1e-12) + 1e-15
    assert command.clamped is bool(np.any(wanted > np.array(max_bar)))
    if got.u > 1e-9:
        assert angle_between(got.phi, phi) < 1e-6


def test_rejects_what_cannot_be_commanded() -> None:
    with pytest.raises(ValueError):
        chamber_pressures(math.nan, 0.0, 1.0)
    with pytest.raises(ValueError):
        chamber_pressures(1.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        limit_pressures(np.array([0.0, math.inf, 0.0]), ChamberLimits.uniform(2.5))
    with pytest.raises(ValueError):
        ChamberLimits((2.5, 0.0, 2.5))


@given(moments, planes, calibrations, planes)
def test_planar_moment_is_the_projection_on_the_plane(
    u: float, phi: float, c: float, plane: float
) -> None:
    p = chamber_pressures(u, phi, c)
    assert planar_moment(p, c, plane) == pytest.approx(
        u * math.cos(phi - plane), abs=1e-9 * (1 + u)
    )
