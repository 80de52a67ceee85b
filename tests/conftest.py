"""Shared test configuration."""

import os

os.environ.setdefault("RERUN_ANALYTICS", "off")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

# The suite is dominated by many small tensor operations (ICP, IK steps, moment matching at
# test sizes), for which intra-op threads only add synchronisation: one thread measured 2-5x
# faster on the two-core CI machine, and the GP fits already run single-threaded.
torch.set_num_threads(1)

# The same for NumPy's and SciPy's OpenBLAS (L-BFGS-B, SVDs, hulls' linear algebra): one
# thread, as the learner runs them (hgrasp_torch.learning.run.limit_threads).
import scipy.linalg  # noqa: E402, F401
import scipy.optimize  # noqa: E402, F401
from threadpoolctl import threadpool_limits  # noqa: E402

threadpool_limits(limits=1)
