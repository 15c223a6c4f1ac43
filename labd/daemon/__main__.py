"""``python -m labd.daemon control|api``: the two processes ``labd serve`` starts."""

import importlib
import sys

# Each role imports only its own side: the control process never loads FastAPI or viser.
_ROLES = {"control": ("labd.daemon.control", "run_control_process"),
          "api": ("labd.daemon.api", "run_api_process")}

if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in _ROLES:
        print("usage: python -m labd.daemon control|api (labd serve starts these; "
              "the configuration comes as one JSON line on stdin)", file=sys.stderr)
        sys.exit(2)
    module, main = _ROLES[sys.argv[1]]
    sys.exit(getattr(importlib.import_module(module), main)())
