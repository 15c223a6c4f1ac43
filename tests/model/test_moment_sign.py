"""Three chambers can push either way in a plane; the daemon's laws still use u >= 0.

The inverse of (1) delivers a moment of the other sign in the same plane (the chambers on the
far side push). The daemon's laws keep ``u >= 0`` all the same, because their feedback is the
tracker's bending angle, which cannot go negative: a manipulator pushed through straight is
measured bent by the same amount in the opposite plane, so past straight a planar law would
see the error with the wrong sign. These tests pin both halves of that reasoning.
"""

import math

import numpy as np
import pytest

from labd.model import bending_angles, chamber_pressures, planar_moment, quat_from_bending
from labd.scenarios import load_scenario, paper_scenarios_dir, run_scenario


@pytest.mark.parametrize("plane", [0.0, 0.7, -2.0])
def test_the_chambers_can_deliver_a_moment_of_the_other_sign_in_the_plane(plane) -> None:
    pressures = chamber_pressures(-0.4, plane, c=0.01)
    assert np.all(pressures >= 0)
    assert planar_moment(pressures, 0.01, plane) == pytest.approx(-0.4)


def test_a_bend_past_straight_is_measured_as_a_positive_angle_in_the_opposite_plane() -> None:
    plane = 0.5
    theta, phi = bending_angles(quat_from_bending(0.3, plane + math.pi))  # bent "by -0.3"
    assert theta == pytest.approx(0.3)
    assert math.cos(phi - plane) == pytest.approx(-1.0)


def test_scenario_laws_default_to_u_at_least_zero(tmp_path) -> None:
    text = (paper_scenarios_dir() / "fig2b_pid_ki10.toml").read_text()
    text = text.replace("duration_s = 10.0", "duration_s = 1.0").replace(
        "u_min = -inf  # the paper's PID input goes below zero in Fig. 2\n", "")
    path = tmp_path / "default_limit.toml"
    path.write_text(text)
    scenario = load_scenario(path)
    assert scenario.controller.u_min == 0.0
    trajectory = run_scenario(scenario).trajectory
    unlimited = sum(trajectory.terms[name] for name in ("proportional", "derivative", "integral"))
    assert unlimited.min() < 0  # the law asks for a negative moment...
    assert trajectory.u.min() == 0.0  # ...and gets none
