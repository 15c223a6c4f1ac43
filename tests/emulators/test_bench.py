"""The emulated bench: board voltages -> lagged pressures -> (1) -> plant -> tracker pose."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from labd.emulators import Bench, BoardEmulator
from labd.hardware import AuroraDriver, HandleStatus, RegulatorCalibration, open_transport
from labd.hardware.board import BoardDriver, ClearFaults, SetVoltages, encode
from labd.model import (
    BaseFrame,
    Chain,
    ChamberLimits,
    bending_angles,
    pressures_for_moment,
    quat_from_bending,
)
from labd.plant import Plant
from labd.profiles import REPOSITORY_PROFILES_DIR, load_profile

K, N, C = 0.004, 3, 1.2e-3  # the prototype's k [N m/rad], joints, c [N m/bar] (emulated.toml)


class FakeClock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def volts_for_theta(theta: float, plane: float) -> np.ndarray:
    """Board voltages that hold the prototype at tip angle ``theta``: u = k theta / n."""
    command = pressures_for_moment(K * theta / N, plane, C, ChamberLimits.uniform(2.5))
    return RegulatorCalibration.nominal().volts(command.pressures_bar)


def test_voltages_bend_the_plant_and_the_pose_follows_in_virtual_time() -> None:
    clock = FakeClock()
    chain = Chain.paper(N, length=0.03, mass=0.0015, stiffness=K, damping=3e-5)
    base = BaseFrame(
        rotation_fb=np.eye(3)[:, [1, 2, 0]],  # a base that is not the tracker's frame
        origin_mm=np.array([10.0, -20.0, -300.0]),
    )
    board = BoardEmulator(regulator_lag_s=0.05, clock=clock)
    bench = Bench(
        Plant(chain), board, moment_per_bar_n_m=C, base=base, bending_plane_rad=0.7, clock=clock
    )
    board.firmware.boot()
    mv0, mv1, mv2 = (round(v * 1000) for v in volts_for_theta(0.4, 0.7))
    board.firmware.receive(encode(ClearFaults(1)) + encode(SetVoltages(2, (mv0, mv1, mv2))))
    for _ in range(400):  # 2 s of 5 ms steps, far beyond the lag and the plant's settling
        clock.t += 0.005
        bench.step(0.005)
    assert bench.state.theta == pytest.approx(0.4, abs=2e-3)  # mV rounding of the command
    assert bench.state.u == pytest.approx(K * 0.4 / N, rel=5e-3)
    pose = bench.pose()
    assert pose is not None
    theta, phi = bending_angles(pose.quat_wxyz, base)
    assert theta == pytest.approx(bench.state.theta, abs=1e-9)
    assert phi == pytest.approx(0.7, abs=1e-9)
    # The tip sits in the bending plane, at the planar tip's distance from the base axis.
    x_m, y_m = bench.plant.tip()
    tip_b = base.rotation_fb.T @ (np.array(pose.pos_mm) - base.origin_mm)
    assert tip_b == pytest.approx(
        [1000 * x_m * math.cos(0.7), 1000 * x_m * math.sin(0.7), 1000 * y_m], abs=1e-9
    )
    assert np.allclose(quat_from_bending(theta, phi, base), pose.quat_wxyz, atol=1e-9)


async def test_real_drivers_move_the_emulated_bench_and_its_watchdog_relaxes_it() -> None:
    profile = load_profile("emulated", [REPOSITORY_PROFILES_DIR])
    assert profile.emulator is not None
    quiet = profile.emulator.model_copy(
        update={"tracker_noise_mm_rms": 0.0, "tracker_noise_deg_rms": 0.0}
    )
    bench = Bench.from_profile(profile.model_copy(update={"emulator": quiet}))
    with bench:
        tracker = AuroraDriver(await open_transport(bench.ports.tracker, baudrate=9600))
        board = await BoardDriver.open(bench.ports.board, watchdog_timeout_s=0.2)
        await tracker.start()
        try:
            await board.clear_faults()
            volts = volts_for_theta(0.3, 0.0)
            for _ in range(24):  # 0.6 s of set-points at the control rate
                board.send_voltages(volts)
                await asyncio.sleep(0.025)  # the control period, not synchronisation
            assert bench.state.theta == pytest.approx(0.3, abs=5e-3)
            sample = await tracker.next_sample(1.0)
            block = sample.handles[0]
            assert block.status is HandleStatus.VALID and block.quat_wxyz is not None
            theta, _ = bending_angles(block.quat_wxyz, bench.base)
            assert theta == pytest.approx(bench.state.theta, abs=0.02)
            # The "daemon" stops: the board vents by itself and the robot straightens.
            report = await board.next_fault(1.0)
            assert report.new_faults.name == "WATCHDOG"
            async with asyncio.timeout(2.0):
                while theta > 0.02:
                    block = (await tracker.next_sample(1.0)).handles[0]
                    assert block.quat_wxyz is not None
                    theta, _ = bending_angles(block.quat_wxyz, bench.base)
        finally:
            await tracker.stop()
            await board.close()


async def test_scikit_surgerynditracker_sees_the_plant_through_labd_emulate_s_bench() -> None:
    # The same bench `labd emulate` serves; an independent NDI client reads its tracker while
    # labd's board driver holds the plant bent, and its angles are the plant's.
    from test_aurora_emulator import _run_sksurgery

    profile = load_profile("emulated", [REPOSITORY_PROFILES_DIR])
    bench = Bench.from_profile(profile)
    with bench:
        board = await BoardDriver.open(bench.ports.board, watchdog_timeout_s=0.2)
        try:
            await board.clear_faults()
            volts = volts_for_theta(0.5, 0.0)
            for _ in range(24):
                board.send_voltages(volts)
                await asyncio.sleep(0.025)  # the control period, not synchronisation

            async def keep_holding() -> None:
                while True:
                    board.send_voltages(volts)
                    await asyncio.sleep(0.025)

            holder = asyncio.create_task(keep_holding())
            try:
                frames = await asyncio.to_thread(_run_sksurgery, bench.ports.tracker, 10,
                                                 valid_only=True)
            finally:
                holder.cancel()
            plant_theta = bench.state.theta
        finally:
            await board.close()
    assert plant_theta == pytest.approx(0.5, abs=0.01)
    # The first frames after TSTART are MISSING, as on a unit (NaN through that client).
    frames = [f for f in frames if not any(math.isnan(x) for x in f["tracking"][0][:4])]
    assert len(frames) >= 5
    for frame in frames:
        quat = frame["tracking"][0][:4]
        theta, _ = bending_angles(quat, bench.base)
        assert math.degrees(abs(theta - plant_theta)) < 1.0  # tracker noise 0.2 deg RMS
