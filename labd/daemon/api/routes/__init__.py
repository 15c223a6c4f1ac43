"""The API's routes, one router per noun; ``create_app`` includes them all."""

from labd.daemon.api.routes.control import router as control
from labd.daemon.api.routes.runs import router as runs
from labd.daemon.api.routes.safety import router as safety
from labd.daemon.api.routes.simulation import router as simulation
from labd.daemon.api.routes.status import router as status
from labd.daemon.api.routes.telemetry import router as telemetry

#: In the order the OpenAPI page lists them.
ROUTERS = (status, control, safety, simulation, telemetry, runs)

__all__ = ["ROUTERS"]
