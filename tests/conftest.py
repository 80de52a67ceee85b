"""Shared test configuration."""

import os

os.environ.setdefault("RERUN_ANALYTICS", "off")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

# Two cores on CI: more threads than that only adds contention.
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
