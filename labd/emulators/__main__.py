"""``python -m labd.emulators``: the emulated bench as a child of the daemon (see _process)."""

import sys

from labd.emulators._process import child_main

sys.exit(child_main())
