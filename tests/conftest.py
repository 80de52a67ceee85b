"""Shared test configuration."""

import os

os.environ.setdefault("RERUN_ANALYTICS", "off")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

# The suite is dominated by many small tensor operations (ICP, IK steps, moment matching at
# test sizes), for which intra-op threads only add synchronisation: one thread measured 2-5x
# faster on the two-core CI machine, and the GP fits already run single-threaded.
torch.set_num_threads(1)
