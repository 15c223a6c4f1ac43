"""``labd.bluesky`` with a real RunEngine against a real ``labd serve --profile sim``."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import threading
import warnings
from collections.abc import Iterator
from typing import Any

import pytest
from bluesky import RunEngine
from bluesky.plans import list_scan
from bluesky.run_engine import call_in_bluesky_event_loop
from bluesky.utils import RunEngineInterrupted
from served import TOKEN, Served

from labd.bluesky import LabdBench

pytestmark = pytest.mark.timeout(180)
TOLERANCE = 0.02


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with Served(tmp_path_factory.mktemp("bluesky-data")) as daemon:
        yield daemon


@pytest.fixture
def engine(served: Served) -> Iterator[tuple[RunEngine, LabdBench]]:
    RE = RunEngine({})
    bench = LabdBench(served.url, token=TOKEN, tolerance_rad=TOLERANCE, settle_time_s=0.3,
                      name="bench")
    bench.connect_in(RE)
    yield RE, bench
    bench.close()
    if served.status()["state"] == "ESTOP":
        served.http.post("/api/estop/reset").raise_for_status()


def collect(RE: RunEngine) -> list[tuple[str, dict[str, Any]]]:
    documents: list[tuple[str, dict[str, Any]]] = []
    RE.subscribe(lambda name, doc: documents.append((name, doc)))
    return documents


def test_a_list_scan_moves_the_setpoint_and_records_the_readings(
    served: Served, engine: tuple[RunEngine, LabdBench]
) -> None:
    RE, bench = engine
    documents = collect(RE)
    points = [0.2, 0.5, 0.3]
    RE(list_scan([bench], bench, points))

    names = [name for name, _ in documents]
    assert names[0] == "start" and names[-1] == "stop"
    assert names.count("descriptor") == 1 and names.count("event") == len(points)
    start = documents[0][1]
    assert start["plan_name"] == "list_scan" and start["motors"] == ["bench"]
    descriptor = next(doc for name, doc in documents if name == "descriptor")
    keys = descriptor["data_keys"]
    assert {"bench-theta", "bench-theta_d", "bench-pressures", "bench-estimate",
            "bench-state"} <= set(keys)
    assert keys["bench-theta"]["units"] == "rad" and keys["bench-pressures"]["shape"] == [3]
    configuration = descriptor["configuration"]["bench"]["data"]
    assert configuration["bench-tolerance"] == TOLERANCE
    events = [doc for name, doc in documents if name == "event"]
    for point, event in zip(points, events, strict=True):
        data = event["data"]
        assert data["bench-theta_d"] == pytest.approx(point)
        assert abs(data["bench-theta"] - point) <= 2 * TOLERANCE  # settled, plus tracker noise
        assert data["bench-state"] == "RUNNING"
        assert max(data["bench-pressures"]) > 0.0  # bending takes pressure
        assert math.isfinite(data["bench-estimate"])
    assert documents[-1][1]["exit_status"] == "success"
    # Unstaged: disarmed and vented.
    status = served.status()
    assert status["state"] == "IDLE" and status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("interrupt", ["abort", "halt"])
def test_an_abort_or_a_halt_estops_the_robot(
    served: Served, engine: tuple[RunEngine, LabdBench], interrupt: str
) -> None:
    RE, bench = engine
    documents = collect(RE)
    first_event = threading.Event()
    RE.subscribe(lambda name, doc: first_event.set(), "event")
    states: list[str] = []

    def abort_after_the_first_point() -> None:
        if first_event.wait(60):
            states.append(served.status()["state"])
            RE.abort("operator") if interrupt == "abort" else RE.halt()

    aborter = threading.Thread(target=abort_after_the_first_point)
    aborter.start()
    with contextlib.suppress(RunEngineInterrupted):
        RE(list_scan([bench], bench, [0.3, 0.8, 0.3, 0.8, 0.3, 0.8]))
    aborter.join(10)

    assert states == ["RUNNING"]  # pressurised when the abort came
    assert documents[-1][0] == "stop" and documents[-1][1]["exit_status"] == "abort"
    assert len([name for name, _ in documents if name == "event"]) < 6
    status = served.status()
    assert status["state"] == "ESTOP"
    assert status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]
    assert status["command"]["voltages_v"] == [0.0, 0.0, 0.0]


def test_closing_the_bench_mid_move_cancels_the_move_and_leaks_no_socket(
    served: Served, engine: tuple[RunEngine, LabdBench]
) -> None:
    _, bench = engine

    async def start_a_move() -> Any:
        return bench.set(0.4)  # IDLE: theta stays put, so the move waits to settle

    move = call_in_bluesky_event_loop(start_a_move())
    served.wait(lambda s: s["setpoint"]["theta_rad"] == 0.4, 5.0, "the move's setpoint")
    assert not move.done
    gc.collect()  # what earlier tests left behind is not this test's
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        bench.close()
        gc.collect()
    assert move.done and not move.success
    assert isinstance(move.exception(), asyncio.CancelledError)
    assert [str(w.message) for w in caught if issubclass(w.category, ResourceWarning)] == []
