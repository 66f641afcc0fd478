"""orca_torch: ORCA rewards for imitation from a single temporally misaligned demonstration.

The maths lives in :mod:`orca_torch.functional` (pure tensor functions).
"""

from orca_torch import functional

__version__ = "0.1.0"

__all__ = ["functional", "__version__"]
