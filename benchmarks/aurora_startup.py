"""Start-up time of the Aurora driver at real timing, by what the last session left behind.

Run by hand:  .venv/bin/python benchmarks/aurora_startup.py [--repeat 3]
Scenarios: the unit at 9600 (a clean labd stop), at 115200 and tracking (a killed session, or
scikit-surgerynditracker's close()), at 14400 (a speed labd never probes: a break and a 3 s reset).
The emulator's latencies are the real unit's (INIT 0.1 s, PINIT 2 s, TSTART 1 s, reset 3 s) and
the driver's settings are its defaults. Reports the median time from ``start()`` to the first
VALID, in-volume frame, measured in one run, and each scenario's ratio to the clean one.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import statistics
import time

from _results import Result

from labd.emulators import AuroraEmulator, AuroraEmulatorConfig, sensor_pose_from_bending
from labd.hardware import AuroraDriver, AuroraSettings, DriverState, open_transport
from labd.hardware.aurora import encode_command

POSE = sensor_pose_from_bending(math.radians(20.0), math.radians(30.0), (0.0, 0.0, -200.0))


async def _start(port: str, *, stop: bool) -> tuple[float, int]:
    transport = await open_transport(port)
    driver = AuroraDriver(transport, AuroraSettings(reconnect=stop))
    started = time.perf_counter()
    await driver.start()
    await driver.first_valid_sample(10.0)
    elapsed = time.perf_counter() - started
    if stop:
        await driver.stop()
    else:  # a killed session: the port goes away, nothing more is sent
        await transport.close()
        await driver.wait_for_state(DriverState.FAILED, timeout_s=5.0)
    return elapsed, driver.stats.breaks


async def _scenario(name: str) -> tuple[float, int]:
    with AuroraEmulator(lambda: POSE, AuroraEmulatorConfig()) as emulator:
        if name == "at 9600 (clean stop)":
            await _start(emulator.port, stop=True)
        elif name == "at 115200, tracking (killed)":
            await _start(emulator.port, stop=False)
        else:
            await _start(emulator.port, stop=True)
            transport = await open_transport(emulator.port)
            await transport.write(encode_command("COMM", "10000"))  # another client
            await transport.read_until(b"\r", timeout_s=1.0)
            await transport.close()
        return await _start(emulator.port, stop=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    record = Result("aurora_startup")
    names = ["at 9600 (clean stop)", "at 115200, tracking (killed)", "at 14400 (reset needed)"]
    medians = {}
    for name in names:
        runs = [asyncio.run(_scenario(name)) for _ in range(args.repeat)]
        medians[name] = statistics.median(t for t, _ in runs)
        breaks = sorted({b for _, b in runs})
        print(f"{name:32s} median {medians[name]:6.2f} s  breaks {breaks}")
    clean = medians[names[0]]
    for name in names[1:]:
        print(f"{name:32s} / clean: {medians[name] / clean:5.2f}")
    record.write({f"start_{_slug(name)}_median_s": medians[name] for name in names}
                 | {f"start_{_slug(name)}_to_clean_ratio": medians[name] / clean
                    for name in names[1:]})


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.split(" (")[0]).strip("_")


if __name__ == "__main__":
    main()
