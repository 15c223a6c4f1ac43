"""The control process: the loop that ticks, the safety state machine, the laws, the e-stop door.

It owns the rig and the recorder and serves the control channel (``labd.daemon.channel``) on
a Unix socket. It imports nothing of the API process (``labd.daemon.api``): no FastAPI, no
viser, no HTTP beyond the e-stop door's one request line.
"""

from labd.daemon.control._estop_door import MAX_CONNECTIONS as ESTOP_DOOR_BACKLOG
from labd.daemon.control._estop_door import EstopDoor
from labd.daemon.control._law_runner import DEFAULT_CONTROLLER, LawRunner
from labd.daemon.control._laws import ControllerRejected, build_controller
from labd.daemon.control._loop import Daemon, SetpointRefused
from labd.daemon.control._process import run_control_process
from labd.daemon.control._safety import Fault, SafetyStateMachine, TransitionRefused
from labd.daemon.control._service import ControlService, ControlSocketBusy
from labd.daemon.control._timing import RollingStats, SlackCollector, TickStatistics

__all__ = [
    "DEFAULT_CONTROLLER",
    "ESTOP_DOOR_BACKLOG",
    "ControlService",
    "ControlSocketBusy",
    "ControllerRejected",
    "Daemon",
    "EstopDoor",
    "Fault",
    "LawRunner",
    "RollingStats",
    "SafetyStateMachine",
    "SetpointRefused",
    "SlackCollector",
    "TickStatistics",
    "TransitionRefused",
    "build_controller",
    "run_control_process",
]
