"""What the bad-input tests look for in a daemon's output after abusing it."""

from pathlib import Path

#: Lines that mean the daemon itself failed: an exception escaped a route or the WebSocket
#: handler, a task died unseen, or the control tick raised. (uvicorn also logs, with a
#: traceback, the errors it handles itself, such as a text frame that is not UTF-8; those are
#: not the daemon's.)
APP_FAILURES = (
    "Exception in ASGI application",
    "ASGI callable",
    "Task exception was never retrieved",
    "tick failed",
    "internal error in the control tick",
    " failed\nTraceback",  # labd logging an exception it caught (a subscriber, say)
)


def assert_no_app_failure(log_path: Path) -> None:
    log = log_path.read_text(errors="replace")
    for sign in APP_FAILURES:
        assert sign not in log, f"{sign!r} in the daemon's output:\n{log[-4000:]}"
