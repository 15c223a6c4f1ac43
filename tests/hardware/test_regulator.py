"""Regulator calibration: pressure <-> volts per channel."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from labd.hardware import RegulatorCalibration, RegulatorChannel
from labd.profiles import load_profile

channels = st.builds(RegulatorChannel, st.floats(0.0, 1.0), st.floats(0.5, 5.0))


@given(channels, st.floats(0.0, 10.0))
def test_volts_and_pressure_invert_each_other(channel: RegulatorChannel, p: float) -> None:
    assert channel.pressure_bar(channel.volts(p)) == pytest.approx(p, rel=1e-12, abs=1e-12)


@given(channels, st.floats(0.0, 3.3), st.floats(0.0, 3.3))
def test_pressure_is_monotone_and_zero_below_the_dead_band(
    channel: RegulatorChannel, a: float, b: float
) -> None:
    low, high = sorted((a, b))
    assert 0.0 <= channel.pressure_bar(low) <= channel.pressure_bar(high)
    assert channel.pressure_bar(min(low, channel.offset_v)) == 0.0


def test_zero_pressure_is_zero_volts_whatever_the_offset() -> None:
    assert RegulatorChannel(0.3, 1.0).volts(0.0) == 0.0


def test_unreachable_pressure_is_refused_not_clipped() -> None:
    calibration = RegulatorCalibration.nominal(offset_v=0.1, gain_bar_per_v=1.0)
    assert np.allclose(calibration.max_pressure_bar(), 3.2)
    with pytest.raises(ValueError, match="full scale"):
        calibration.volts([0.0, 3.5, 0.0])
    with pytest.raises(ValueError):
        calibration.volts([0.0, -0.1, 0.0])


def test_profile_calibration_reaches_the_chamber_limits() -> None:
    profile = load_profile("garriga2018")
    assert profile.regulators is not None
    calibration = RegulatorCalibration.from_profile(profile.regulators)
    volts = calibration.volts(profile.actuation.max_pressure_bar)
    assert np.all(volts <= calibration.full_scale_v)
    assert np.allclose(calibration.pressures_bar(volts), profile.actuation.max_pressure_bar)
