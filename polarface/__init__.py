"""polarface: facial appearance capture from polarized smartphone flash images."""

import os as _os

# On a busy machine, OpenMP's default spin-waiting makes torch's CPU threads up to ~10x slower
# (measured on 2 cores). Passive waiting costs nothing when the machine is idle. Must be set before
# torch is first imported; a user's own setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
