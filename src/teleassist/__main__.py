"""``python -m teleassist`` runs the command line (same as ``teleassist``)."""

import sys

from .cli import main

sys.exit(main())
