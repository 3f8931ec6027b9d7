"""`python -m tdsg_ros.cli` = `tdsg` (used by `tdsg demo` to run its stages with the same interpreter)."""

import sys

from tdsg_ros.cli import main

sys.exit(main())
