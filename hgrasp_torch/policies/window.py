"""Sample reuse: the last K rollouts of one grasp type feed each policy update.

The paper updates a lower-level policy after every grasp execution; one rollout cannot fit a
Gaussian, so each update sees a window of recent rollouts ``(s, theta, R)``. Osa's MATLAB
code keeps every sample (``maxlen=None`` here). The default ``K = 100`` is a compromise:
large enough for ``F = M + 1 <= 21`` feature weights per theta dimension and a 10 x 10
covariance, small enough that samples from policies many KL steps old drop out.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, ShapeError
from hgrasp_torch.policies._validation import as_float64

__all__ = ["RolloutWindow", "RolloutBatch", "DEFAULT_WINDOW"]

#: Default number of rollouts a window keeps.
DEFAULT_WINDOW = 100


class RolloutBatch(NamedTuple):
    """The window's contents, oldest first.

    Attributes:
        contexts: ``n x ds``.
        thetas: ``n x dtheta``.
        returns: ``n``.
    """

    contexts: Tensor
    thetas: Tensor
    returns: Tensor


class RolloutWindow:
    """A first-in first-out buffer of the last ``maxlen`` rollouts of one grasp type.

    Example:
        >>> window = RolloutWindow(context_dim=2, theta_dim=3, maxlen=50)
        >>> window.append(torch.zeros(2), torch.ones(3), 0.7)
        >>> window.append(torch.ones(2), torch.zeros(3), 0.2)
        >>> contexts, thetas, returns = window.batch()
        >>> contexts.shape, thetas.shape, returns.shape
        (torch.Size([2, 2]), torch.Size([2, 3]), torch.Size([2]))

    Args:
        context_dim: ``ds``.
        theta_dim: ``dtheta``.
        maxlen: ``K`` rollouts kept (default 100), or ``None`` to keep all (Osa's code).
    """

    def __init__(self, context_dim: int, theta_dim: int,
                 maxlen: int | None = DEFAULT_WINDOW) -> None:
        for name, v in (("context_dim", context_dim), ("theta_dim", theta_dim)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be an int >= 1; got {v!r}.")
        if maxlen is not None and (isinstance(maxlen, bool) or not isinstance(maxlen, int)
                                   or maxlen < 2):
            raise InputError(f"maxlen must be an int >= 2 or None; got {maxlen!r} (an update "
                             "needs at least 2 rollouts).")
        self._ds = context_dim
        self._dt = theta_dim
        self._maxlen = maxlen
        self._rows: deque[tuple[Tensor, Tensor, float]] = deque(maxlen=maxlen)

    @property
    def maxlen(self) -> int | None:
        """``K`` (``None``: unbounded)."""
        return self._maxlen

    @property
    def context_dim(self) -> int:
        return self._ds

    @property
    def theta_dim(self) -> int:
        return self._dt

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, context: Tensor | Any, theta: Tensor | Any, ret: float) -> None:
        """Adds one rollout, dropping the oldest when full.

        Args:
            context: ``ds`` context.
            theta: ``dtheta`` executed parameters.
            ret: the return R.
        """
        s = as_float64(context, "context", ndim=1, shape=(self._ds,),
                       hint=f"A context is a vector of length {self._ds}.")
        th = as_float64(theta, "theta", ndim=1, shape=(self._dt,),
                        hint=f"theta is a vector of length {self._dt}.")
        r = as_float64(ret, "ret", ndim=0, hint="A return is a single number.")
        self._rows.append((s, th, float(r)))

    def extend(self, contexts: Tensor | Any, thetas: Tensor | Any, returns: Tensor | Any) -> None:
        """Adds ``n`` rollouts in order.

        Args:
            contexts: ``n x ds``.
            thetas: ``n x dtheta``.
            returns: ``n``.
        """
        s = as_float64(contexts, "contexts", ndim=2, shape=(None, self._ds),
                       hint=f"Contexts are n x {self._ds}.")
        n = s.shape[0]
        th = as_float64(thetas, "thetas", ndim=2, shape=(n, self._dt),
                        hint=f"thetas are n x {self._dt} with n = {n}.")
        r = as_float64(returns, "returns", ndim=1, shape=(n,),
                       hint=f"returns are a length-{n} vector.")
        for i in range(n):
            self._rows.append((s[i].clone(), th[i].clone(), float(r[i])))

    def batch(self) -> RolloutBatch:
        """The kept rollouts as tensors, oldest first (copies).

        Raises:
            ShapeError: the window is empty.
        """
        if not self._rows:
            raise ShapeError("the rollout window is empty; append rollouts before an update.")
        s = torch.stack([row[0] for row in self._rows])
        th = torch.stack([row[1] for row in self._rows])
        r = torch.tensor([row[2] for row in self._rows], dtype=torch.float64)
        return RolloutBatch(s, th, r)

    def clear(self) -> None:
        """Drops every rollout."""
        self._rows.clear()

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable contents (for checkpoints)."""
        return {
            "type": "rollout_window",
            "context_dim": self._ds,
            "theta_dim": self._dt,
            "maxlen": self._maxlen,
            "contexts": [row[0].tolist() for row in self._rows],
            "thetas": [row[1].tolist() for row in self._rows],
            "returns": [row[2] for row in self._rows],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RolloutWindow:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(data, Mapping) or data.get("type") != "rollout_window":
            raise InputError("expected the output of RolloutWindow.to_dict() "
                             "(type 'rollout_window').")
        try:
            window = cls(int(data["context_dim"]), int(data["theta_dim"]), data["maxlen"])
            if data["returns"]:
                window.extend(data["contexts"], data["thetas"], data["returns"])
        except (KeyError, TypeError) as err:
            raise InputError(f"incomplete rollout window description ({err!r}).") from err
        return window

    def __repr__(self) -> str:
        return (f"RolloutWindow(context_dim={self._ds}, theta_dim={self._dt}, "
                f"maxlen={self._maxlen}, len={len(self)})")
