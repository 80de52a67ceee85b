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


import contextlib  # noqa: E402
import pathlib  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import uuid  # noqa: E402

import pytest  # noqa: E402


class SmallDisk:
    """A tmpfs mounted for one test: a real file system that can be filled to its last
    byte and remounted read-only (the faults a run must survive)."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = path

    def fill(self) -> pathlib.Path:
        """Writes a file until the file system is full; returns it (unlink to free)."""
        filler = self.path / "filler"
        with open(filler, "wb", buffering=0) as f:
            for chunk in (1 << 20, 4096, 1):
                with contextlib.suppress(OSError):
                    while True:
                        f.write(b"\0" * chunk)
        return filler

    def read_only(self) -> None:
        subprocess.run(["mount", "-o", "remount,ro", str(self.path)], check=True)


@pytest.fixture()
def small_disk(tmp_path):
    """A 96 MB :class:`SmallDisk` at ``tmp_path / "disk"``; skips where mounting is not
    allowed (it needs root)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if shutil.which("mount") is None or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=96m", f"hgrasp-{uuid.uuid4().hex[:6]}",
             str(disk)], capture_output=True).returncode != 0:
        pytest.skip("mounting a tmpfs needs root (a real full disk and read-only file system)")
    yield SmallDisk(disk)
    subprocess.run(["umount", "-l", str(disk)], capture_output=True)


# ---------------------------------------------------- robot models and PyBullet clients
# (the kinematics tests and the simulator's bridge tests share them)

@pytest.fixture(scope="session")
def arm_model():
    """The iiwa + Shadow Hand :class:`~hgrasp_torch.kinematics.RobotModel`."""
    from hgrasp_torch.kinematics import RobotModel

    return RobotModel("iiwa_shadow")


@pytest.fixture(scope="session")
def free_model():
    """The free-floating Shadow Hand's :class:`~hgrasp_torch.kinematics.RobotModel`."""
    from hgrasp_torch.kinematics import RobotModel

    return RobotModel("shadow_hand_free")


@pytest.fixture()
def bullet():
    """A PyBullet DIRECT client, disconnected after the test."""
    import pybullet as p

    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)
