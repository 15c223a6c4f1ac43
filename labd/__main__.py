"""``python -m labd`` runs the command line."""

import sys

from labd.cli import main

sys.exit(main())
