"""Ray in these tests: local instances with 2 CPUs on the loopback address (Ray reads the switch when imported)."""

import os

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
