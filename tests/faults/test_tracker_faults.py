"""Tracker faults through the Aurora emulator: cable, missing sensor, corruption, a frozen device.

For each: (a) the tick that sees the fault commands 0 V and the board's outputs follow;
(b) FAULT names the tracker and what happened; (c) the API keeps answering; (d) recovery only
after disarm + arm; (e) the run's events.jsonl has the fault and its reason.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
from faultlab import Lab, board_vents, fault_events, fault_seen, recovers_only_when_rearmed

from labd.hardware import DriverState

TICK_S = 0.025


def streaming(lab: Lab) -> bool:
    tracker = lab.daemon.rig.tracker
    return bool(tracker.state is DriverState.STREAMING and tracker.is_fresh(0.05))


async def test_tracker_cable_pulled_mid_run(lab: Lab) -> None:
    run = await lab.run_pressurised()
    injected = lab.now()
    lab.faults.tracker.unplug()
    status = await lab.wait(lambda s: s["state"] == "FAULT", 2, "FAULT")
    seen = fault_seen(lab, injected)
    assert seen.detected_after_s < 0.2  # the port hangs up at once; one poll notices
    assert seen.reason.startswith("tracker: reconnecting") and "aurora" in seen.reason
    assert status["command"]["voltages_v"] == [0.0, 0.0, 0.0]
    assert await board_vents(lab, seen) < 0.1  # the 0 V frame reaches the board
    lab.faults.tracker.replug()
    await recovers_only_when_rearmed(lab, lambda: streaming(lab))
    assert fault_events(await lab.events(run["id"])) == [seen.reason]


async def test_sensor_missing_for_one_frame_is_ridden_out(lab: Lab) -> None:
    await lab.run_pressurised()
    # Frames and ticks are both 40 Hz with their own jitter: when two frames fall between two
    # ticks, the loop never sees the missing one. Drop one frame at a time until it does.
    for attempt in range(1, 6):
        start = len(lab.ticks.snapshots)
        lab.faults.gate.miss_frames(1)
        await lab.until(lambda n=attempt: lab.faults.gate.missed == n, 1,
                        "the frame to go missing")
        await lab.until(lambda s0=start: len(lab.ticks.snapshots) - s0 > 40, 3,
                        "a second of ticks")
        seen_missing = [s for s in lab.ticks.samples[start:] if s is not None and not s.valid]
        if seen_missing:
            break
    states = {s.state for s in lab.ticks.snapshots[start:]}
    assert states == {"RUNNING"}
    assert 1 <= len(seen_missing) <= 2 and seen_missing[0].problem == "sensor missing"
    # The command was held over the missing tick, not dropped to 0 V.
    assert all(max(s.voltages_v) > 0.1 for s in lab.ticks.snapshots[start + 5:])


async def test_sensor_missing_for_a_second_faults(lab: Lab) -> None:
    run = await lab.run_pressurised()
    injected = lab.now()
    lab.faults.gate.miss_for(1.0)
    await lab.wait(lambda s: s["state"] == "FAULT", 2, "FAULT")
    seen = fault_seen(lab, injected)
    assert seen.reason == "tracker: sensor missing (3 ticks)"
    # Three ticks without a valid frame, the first up to a frame (and a poll) late.
    assert seen.detected_after_s < 3 * TICK_S + 0.1
    assert await board_vents(lab, seen) < 0.1  # the 0 V frame reaches the board
    await recovers_only_when_rearmed(lab, lambda: lab.daemon.rig.read().valid)
    assert fault_events(await lab.events(run["id"])) == [seen.reason]


async def test_a_few_corrupted_replies_are_ridden_out(lab: Lab) -> None:
    await lab.run_pressurised()
    start = len(lab.ticks.snapshots)
    crc_before = lab.daemon.rig.tracker.stats.crc_errors
    lab.faults.tracker.device.corrupt_replies(2)  # 25 ms of polls
    await lab.until(lambda: len(lab.ticks.snapshots) - start > 40, 3, "a second of ticks")
    assert lab.faults.tracker.device.counters.corrupted_replies == 2
    stats = lab.daemon.rig.tracker.stats
    assert stats.crc_errors + stats.protocol_errors > crc_before
    assert {s.state for s in lab.ticks.snapshots[start:]} == {"RUNNING"}


async def test_a_stream_of_corrupted_replies_faults(lab: Lab) -> None:
    run = await lab.run_pressurised()
    tracker = lab.daemon.rig.tracker
    injected = lab.now()
    lab.faults.tracker.device.corrupt_replies(8)  # 8 bad replies in a row (0.1 s): reconnect
    await lab.wait(lambda s: s["state"] == "FAULT", 2, "FAULT")
    seen = fault_seen(lab, injected)
    assert seen.reason.startswith("tracker: ")
    # Bad replies bring no new frames: on a loaded machine the stale-frame guard may be first.
    assert any(why in seen.reason for why in ("CRC", "c4 a5", "no new frame")), seen.reason
    assert seen.detected_after_s < 0.3
    assert tracker.stats.crc_errors + tracker.stats.protocol_errors >= 3
    assert await board_vents(lab, seen) < 0.1  # the 0 V frame reaches the board
    await recovers_only_when_rearmed(lab, lambda: streaming(lab))
    assert fault_events(await lab.events(run["id"])) == [seen.reason]


async def test_tracker_frozen_on_one_frame_number_faults(lab: Lab) -> None:
    run = await lab.run_pressurised()
    tracker = lab.daemon.rig.tracker
    repeats_before = tracker.stats.repeated_frames
    injected = lab.now()
    lab.faults.tracker_clock.freeze()  # the device answers every poll with the same frame
    await lab.wait(lambda s: s["state"] == "FAULT", 2, "FAULT")
    seen = fault_seen(lab, injected)
    frame = tracker.latest().frame
    assert seen.reason.startswith("tracker: no new frame for ")
    assert seen.reason.endswith(f"(frame {frame}) (3 ticks)")
    assert tracker.stats.repeated_frames > repeats_before + 5
    assert tracker.state is DriverState.STREAMING  # the device answers: only its data is old
    # Stale after 3.5 ticks, then 3 ticks of it.
    assert seen.detected_after_s < 6.5 * TICK_S + 0.1
    assert await board_vents(lab, seen) < 0.1  # the 0 V frame reaches the board
    lab.faults.tracker_clock.thaw()
    await recovers_only_when_rearmed(lab, lambda: streaming(lab))
    assert fault_events(await lab.events(run["id"])) == [seen.reason]


async def test_sensor_unplugged_from_the_tracker_and_plugged_back(lab: Lab) -> None:
    run = await lab.run_pressurised()
    device = lab.faults.tracker.device
    injected = lab.now()
    device.sensor_plugged = False  # the tool's plug pulled from the Aurora: handle DISABLED
    await lab.wait(lambda s: s["state"] == "FAULT", 2, "FAULT")
    seen = fault_seen(lab, injected)
    assert seen.reason == "tracker: sensor disabled (3 ticks)"
    assert seen.detected_after_s < 3 * TICK_S + 0.1
    assert await board_vents(lab, seen) < 0.1  # the 0 V frame reaches the board
    device.sensor_plugged = True  # the driver re-initialises and re-enables the handle
    await recovers_only_when_rearmed(lab, lambda: lab.daemon.rig.read().valid)
    assert fault_events(await lab.events(run["id"])) == [seen.reason]


async def test_a_reset_being_waited_out_shows_in_the_status(
    lab: Lab, caplog: pytest.LogCaptureFixture
) -> None:
    emulator = lab.faults.tracker
    device = emulator.device
    device.config = replace(device.config, reset_s=40.0)  # 2 s at the bench's time scale
    assert (await lab.status())["activity"] is None
    emulator.unplug()
    device.baud = 14400  # meanwhile another tool left the unit at a speed labd never tries
    emulator.replug()
    # The driver finds no answer at any speed it probes, sends a break and waits out the reset.
    message = "resetting the tracker, up to 12 s"
    await lab.wait(lambda s: s["activity"] == message, 5, "the reset in the status")
    assert lab.daemon.rig.activity() == message
    await lab.wait(lambda s: s["activity"] is None, 5, "the reset to end")
    await lab.until(lambda: streaming(lab), 5, "the tracker streaming again")
    assert lab.daemon.rig.tracker.stats.breaks == 1 and device.counters.resets == 1
    # labd serve logs it too (its log goes to stderr), on any tier: the rig is the same.
    assert f"the tracker answers at no speed: {message}" in caplog.text


async def test_the_status_says_what_the_tracker_link_obtained(lab: Lab) -> None:
    # A bench's latency depends on what the tty and the USB-serial adapter granted: the
    # operator reads it in the status instead of the daemon's log.
    link = (await lab.status())["links"]["tracker"]
    assert link["speed_baud"] == lab.faults.tracker.device.baud
    assert link["hardware_handshake"] is False
    assert isinstance(link["low_latency_mode"], bool)
    assert link["latency"]  # what was set and what was refused, in words
