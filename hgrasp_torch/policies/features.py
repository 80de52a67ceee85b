r"""Context features for the lower-level policies (paper eq. 22).

The contextual Gaussian policy's mean is linear in features of the context,
``mu(s) = phi(s)^T w``. The paper uses squared-exponential features centred on ``M``
contexts drawn at random from the data,

.. math::

    \phi_i(s) = \exp\left(-\tfrac12 (s_i^f - s)^\top \Lambda_\phi (s_i^f - s)\right),
    \qquad \Lambda_\phi = \operatorname{diag}(h_1^{-2}, \dots, h_{d_s}^{-2}),

plus, here, a constant bias feature ``phi_0(s) = 1`` (on by default) so that a policy can
have a non-zero mean far from every centre and a constant context reduces to plain episodic
policy search.

A linear trend
--------------
Away from every centre the squared-exponential features vanish and the mean falls back to
the bias: one theta for every new context. Given ``linear_dims``, the features also hold
those context dimensions, centred and scaled, ``(s_k - c_k) / a_k``, after the bias: the
*trend* columns ``[1, (s_k - c_k) / a_k ...]``. The mean is then a linear trend in those
dimensions plus squared-exponential corrections, and far from the data it follows the
trend. :func:`~hgrasp_torch.policies.gaussian.fit_mean_weights` fits such features in two
stages (the trend on the data, then the corrections on what the trend leaves), so that the
centres, which can also separate the data, do not take over what the trend explains.

Refreshing the centres
----------------------
:meth:`SquaredExponentialFeatures.refreshed` draws new centres (and, by default, new
bandwidths) from a larger data set. That **changes the meaning of the policy's weights
w**: the same ``w`` under new features is a different mean function. Use
:meth:`hgrasp_torch.policies.ContextualGaussianPolicy.with_features`, which refits ``w`` by
ridge least squares so that the new mean matches the old one on the contexts it is given
(typically the recent contexts of that grasp type); the covariance is kept unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal, Protocol, runtime_checkable

import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, ShapeError
from hgrasp_torch.policies._validation import as_float64, check_positive

__all__ = [
    "ContextFeatures",
    "SquaredExponentialFeatures",
    "features_from_dict",
    "bandwidth_heuristic",
]

BandwidthRule = Literal["median", "std"]

#: Contexts used at most to compute the median pairwise-distance heuristic (a random subset
#: beyond that keeps it O(1) in the data size).
_MEDIAN_SUBSET = 512


@runtime_checkable
class ContextFeatures(Protocol):
    """What a policy or a REPS value function needs from a feature map."""

    @property
    def context_dim(self) -> int:
        """Length ``ds`` of a context vector."""
        ...

    @property
    def dim(self) -> int:
        """Number ``F`` of features (columns of the output)."""
        ...

    def __call__(self, contexts: Tensor) -> Tensor:
        """Maps ``n x ds`` contexts to ``n x F`` float64 features."""
        ...

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable description; :func:`features_from_dict` inverts it."""
        ...


def bandwidth_heuristic(
    contexts: Tensor | Any,
    rule: BandwidthRule = "median",
    scale: float = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Per-dimension bandwidths ``h`` (``ds``) for squared-exponential features.

    Rules:
        ``"std"``: ``h_k = scale * std_k``, the standard deviation of dimension ``k``.
        ``"median"`` (default): ``h_k = scale * std_k * m``, where ``m`` is the median
        pairwise Euclidean distance between the contexts after dividing each dimension by
        its standard deviation. The exponent of eq. 22 is then ``-scale^-2 / 2`` at the
        median distance whatever ``ds`` is, so features do not vanish in the 30-D contexts
        of eq. 9 (the per-dimension ``"std"`` rule gives ``exp(-ds)``-small features there).

    A dimension that is constant in the data gets ``h_k = 1`` (it cannot be scaled from the
    data; with all contexts equal there it contributes a factor 1). With fewer than two
    distinct contexts every ``h_k`` is 1.

    Args:
        contexts: ``n x ds`` contexts.
        rule: ``"median"`` or ``"std"``.
        scale: multiplies every bandwidth (> 0).
        generator: draws the subset for the median rule when ``n > 512``.

    Returns:
        ``ds`` float64 bandwidths, all > 0.
    """
    s = as_float64(contexts, "contexts", ndim=2,
                   hint="Contexts are n x ds: reshape a single context with reshape(1, -1).")
    scale = check_positive(scale, "bandwidth_scale")
    if rule not in ("median", "std"):
        raise InputError(f"bandwidth rule must be 'median' or 'std'; got {rule!r}.")
    n, ds = s.shape
    std = s.std(dim=0, unbiased=False) if n > 1 else torch.zeros(ds, dtype=torch.float64)
    tiny = 1e-12 * s.abs().amax(dim=0).clamp_min(1.0)
    varying = std > tiny
    h = torch.ones(ds, dtype=torch.float64)
    if not bool(varying.any()):
        return h
    if rule == "std":
        h[varying] = std[varying]
    else:
        z = s[:, varying] / std[varying]
        if n > _MEDIAN_SUBSET:
            z = z[torch.randperm(n, generator=generator)[:_MEDIAN_SUBSET]]
        d = torch.cdist(z, z)
        iu = torch.triu_indices(z.shape[0], z.shape[0], offset=1)
        pair = d[iu[0], iu[1]]
        pair = pair[pair > 0]
        m = float(torch.quantile(pair, 0.5)) if pair.numel() else 1.0  # as numpy.median
        h[varying] = std[varying] * m
    return h * scale


def _linear_dims(dims: Sequence[int], ds: int) -> tuple[int, ...]:
    """``dims`` as a tuple, checked to be distinct context dimensions in ``[0, ds)``."""
    out = tuple(dims)
    if any(isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < ds for k in out) \
            or len(set(out)) != len(out):
        raise InputError(f"linear_dims must be distinct context dimensions in [0, {ds}); "
                         f"got {list(out)}.")
    return out


class SquaredExponentialFeatures:
    r"""Squared-exponential context features with an optional bias (paper eq. 22).

    ``phi(s) = [1, exp(-0.5 * sum_k ((s_k - c_ik) / h_k)^2) for i = 1..M]`` (the leading 1
    only when ``bias``). ``M = 0`` centres with a bias gives the constant feature of plain
    (non-contextual) episodic policy search.

    Example:
        >>> s = torch.randn(50, 3, dtype=torch.float64)
        >>> phi = SquaredExponentialFeatures.from_data(s, num_centres=10)
        >>> phi(s).shape
        torch.Size([50, 11])

    Args:
        centres: ``M x ds`` centres ``s^f``.
        bandwidths: ``ds`` bandwidths ``h`` (``Lambda_phi = diag(h^-2)``), all > 0.
        bias: prepend a constant feature 1.
        bandwidth_rule: the rule :meth:`refreshed` re-applies (``"median"``, ``"std"``), or
            ``None`` to keep these bandwidths on refresh.
        bandwidth_scale: the scale :meth:`refreshed` re-applies.
        linear_dims: context dimensions that also enter linearly (the trend), none by
            default.
        linear_offset: ``len(linear_dims)`` offsets ``o_k`` (default 0).
        linear_scale: ``len(linear_dims)`` scales ``a_k`` > 0 (default 1).

    Instances are immutable; they copy their inputs.
    """

    def __init__(
        self,
        centres: Tensor | Any,
        bandwidths: Tensor | Any,
        bias: bool = True,
        *,
        bandwidth_rule: BandwidthRule | None = None,
        bandwidth_scale: float = 1.0,
        linear_dims: Sequence[int] = (),
        linear_offset: Tensor | Any | None = None,
        linear_scale: Tensor | Any | None = None,
    ) -> None:
        c = as_float64(centres, "centres", ndim=2, allow_empty=True,
                       hint="Centres are M x ds (use shape (0, ds) for no centres).")
        h = as_float64(bandwidths, "bandwidths", ndim=1, shape=(c.shape[1],),
                       hint="Pass one bandwidth per context dimension.")
        if bool((h <= 0).any()):
            raise InputError(f"bandwidths must all be > 0; got {h.tolist()}.")
        if c.shape[1] == 0:
            raise ShapeError("centres must have at least one context dimension (ds >= 1).")
        if c.shape[0] == 0 and not bias:
            raise InputError("features with no centres and no bias would be empty; "
                             "set bias=True or give at least one centre.")
        if bandwidth_rule is not None and bandwidth_rule not in ("median", "std"):
            raise InputError(f"bandwidth_rule must be 'median', 'std' or None; "
                             f"got {bandwidth_rule!r}.")
        dims = _linear_dims(linear_dims, c.shape[1])
        nl = len(dims)
        off = (torch.zeros(nl, dtype=torch.float64) if linear_offset is None else
               as_float64(linear_offset, "linear_offset", ndim=1, shape=(nl,), allow_empty=True,
                          hint="Pass one offset per linear dimension."))
        sc = (torch.ones(nl, dtype=torch.float64) if linear_scale is None else
              as_float64(linear_scale, "linear_scale", ndim=1, shape=(nl,), allow_empty=True,
                         hint="Pass one scale per linear dimension."))
        if bool((sc <= 0).any()):
            raise InputError(f"linear_scale must all be > 0; got {sc.tolist()}.")
        self._centres = c
        self._bandwidths = h
        self._bias = bool(bias)
        self._rule = bandwidth_rule
        self._scale = check_positive(bandwidth_scale, "bandwidth_scale")
        self._linear_dims = dims
        self._linear_offset = off
        self._linear_scale = sc

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_data(
        cls,
        contexts: Tensor | Any,
        num_centres: int = 10,
        *,
        bandwidth: BandwidthRule | Tensor | Any = "median",
        bandwidth_scale: float = 1.0,
        bias: bool = True,
        generator: torch.Generator | None = None,
        linear_dims: Sequence[int] = (),
    ) -> SquaredExponentialFeatures:
        """Draws ``min(num_centres, n)`` distinct rows of ``contexts`` as centres.

        Args:
            contexts: ``n x ds`` contexts seen so far.
            num_centres: ``M``; 0 gives bias-only features.
            bandwidth: ``"median"`` / ``"std"`` (see :func:`bandwidth_heuristic`) or an
                explicit ``ds`` vector.
            bandwidth_scale: multiplies heuristic bandwidths.
            bias: include the constant feature.
            generator: torch generator for the random choice of centres.
            linear_dims: context dimensions of the trend; each is centred on its mean in
                ``contexts`` and scaled by its standard deviation there (1 where it is
                constant).

        Returns:
            New features.
        """
        s = as_float64(contexts, "contexts", ndim=2,
                       hint="Contexts are n x ds: reshape a single context with reshape(1, -1).")
        if isinstance(num_centres, bool) or not isinstance(num_centres, int) or num_centres < 0:
            raise InputError(f"num_centres must be an int >= 0; got {num_centres!r}.")
        centres = s[torch.randperm(s.shape[0], generator=generator)[:num_centres]]
        dims = list(_linear_dims(linear_dims, s.shape[1]))
        trend: dict[str, Any] = {}
        if dims:
            lin = s[:, dims]  # scaled as the "std" bandwidth rule scales (1 where constant)
            trend = {"linear_dims": dims, "linear_offset": lin.mean(dim=0),
                     "linear_scale": bandwidth_heuristic(lin, "std")}
        if isinstance(bandwidth, str):
            h = bandwidth_heuristic(s, bandwidth, bandwidth_scale, generator)  # type: ignore[arg-type]
            return cls(centres, h, bias, bandwidth_rule=bandwidth,  # type: ignore[arg-type]
                       bandwidth_scale=bandwidth_scale, **trend)
        h = as_float64(bandwidth, "bandwidth", ndim=1, shape=(s.shape[1],),
                       hint="Pass 'median', 'std' or one bandwidth per context dimension.")
        return cls(centres, h, bias, bandwidth_rule=None, bandwidth_scale=bandwidth_scale,
                   **trend)

    def refreshed(
        self,
        contexts: Tensor | Any,
        num_centres: int | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> SquaredExponentialFeatures:
        """New features whose centres (and heuristic bandwidths) are drawn from ``contexts``.

        The result has a different meaning for the policy's weights; refit them with
        :meth:`ContextualGaussianPolicy.with_features` (see the module docstring).

        Args:
            contexts: ``n x ds`` contexts (all data of this grasp type so far).
            num_centres: ``M`` of the new features (default: this one's ``M``).
            generator: for the random choice of centres.

        Returns:
            New features; bandwidths are recomputed by this object's rule, or kept if it has
            none (explicit bandwidths); the trend keeps its dimensions, centred and scaled
            on ``contexts``.
        """
        m = self.num_centres if num_centres is None else num_centres
        bw: Any = self._bandwidths if self._rule is None else self._rule
        s = as_float64(contexts, "contexts", ndim=2, shape=(None, self.context_dim),
                       hint=f"Contexts are n x {self.context_dim}.")
        return SquaredExponentialFeatures.from_data(
            s, m, bandwidth=bw, bandwidth_scale=self._scale, bias=self._bias,
            generator=generator, linear_dims=self._linear_dims)

    # ----------------------------------------------------------------- properties
    @property
    def context_dim(self) -> int:
        """``ds``."""
        return int(self._centres.shape[1])

    @property
    def num_centres(self) -> int:
        """``M``."""
        return int(self._centres.shape[0])

    @property
    def dim(self) -> int:
        """``F = M + 1 + L`` with a bias and ``L`` linear dimensions (``M + L`` without)."""
        return self.num_centres + int(self._bias) + len(self._linear_dims)

    @property
    def linear_dims(self) -> tuple[int, ...]:
        """The context dimensions of the trend (empty: none)."""
        return self._linear_dims

    @property
    def trend_dim(self) -> int:
        """Leading columns that form the trend: the bias and the linear columns; 0 when
        there are no linear dimensions (the features are then fitted in one piece)."""
        return int(self._bias) + len(self._linear_dims) if self._linear_dims else 0

    @property
    def bias(self) -> bool:
        return self._bias

    @property
    def centres(self) -> Tensor:
        """``M x ds`` (a copy)."""
        return self._centres.clone()

    @property
    def bandwidths(self) -> Tensor:
        """``ds`` (a copy)."""
        return self._bandwidths.clone()

    # ----------------------------------------------------------------- evaluation
    def __call__(self, contexts: Tensor | Any) -> Tensor:
        """Features of ``contexts``.

        Args:
            contexts: ``n x ds``.

        Returns:
            ``n x F`` float64: the bias column, the linear columns, the centres'.
        """
        s = as_float64(contexts, "contexts", ndim=2, shape=(None, self.context_dim),
                       hint=f"Contexts are n x {self.context_dim}; reshape a single "
                            "context with reshape(1, -1).")
        return self._evaluate(s)

    def _evaluate(self, s: Tensor) -> Tensor:
        """As ``__call__`` for an already validated ``n x ds`` float64 tensor."""
        cols = []
        if self._bias:
            cols.append(torch.ones(s.shape[0], 1, dtype=torch.float64))
        if self._linear_dims:
            cols.append((s[:, list(self._linear_dims)] - self._linear_offset) / self._linear_scale)
        if self.num_centres:
            z = s / self._bandwidths
            zc = self._centres / self._bandwidths
            sq = (z.unsqueeze(1) - zc.unsqueeze(0)).square().sum(dim=-1)  # exact, n x M
            cols.append(torch.exp(-0.5 * sq))
        return torch.cat(cols, dim=1)

    # ----------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable; float64 values survive a JSON round trip exactly."""
        return {
            "type": "squared_exponential",
            "centres": self._centres.tolist(),
            "context_dim": self.context_dim,
            "bandwidths": self._bandwidths.tolist(),
            "bias": self._bias,
            "bandwidth_rule": self._rule,
            "bandwidth_scale": self._scale,
            "linear_dims": list(self._linear_dims),
            "linear_offset": self._linear_offset.tolist(),
            "linear_scale": self._linear_scale.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SquaredExponentialFeatures:
        """Inverse of :meth:`to_dict`."""
        try:
            ds = int(data["context_dim"])
            centres = torch.tensor(data["centres"], dtype=torch.float64).reshape(-1, ds)
            return cls(centres, data["bandwidths"], bool(data["bias"]),
                       bandwidth_rule=data.get("bandwidth_rule"),
                       bandwidth_scale=float(data.get("bandwidth_scale", 1.0)),
                       linear_dims=[int(k) for k in data.get("linear_dims", ())],
                       linear_offset=data.get("linear_offset"),
                       linear_scale=data.get("linear_scale"))
        except (KeyError, TypeError, RuntimeError) as err:
            raise InputError(
                f"not a squared-exponential feature description ({err!r}); expected the "
                "output of SquaredExponentialFeatures.to_dict()."
            ) from err

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SquaredExponentialFeatures):
            return NotImplemented
        return (self._bias == other._bias and self._rule == other._rule
                and math.isclose(self._scale, other._scale)
                and self._centres.shape == other._centres.shape
                and bool(torch.equal(self._centres, other._centres))
                and bool(torch.equal(self._bandwidths, other._bandwidths))
                and self._linear_dims == other._linear_dims
                and bool(torch.equal(self._linear_offset, other._linear_offset))
                and bool(torch.equal(self._linear_scale, other._linear_scale)))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return (f"SquaredExponentialFeatures(context_dim={self.context_dim}, "
                f"num_centres={self.num_centres}, bias={self._bias}, "
                f"bandwidth_rule={self._rule!r}, linear_dims={list(self._linear_dims)})")


def features_from_dict(data: Mapping[str, Any]) -> ContextFeatures:
    """Rebuilds features from ``to_dict()`` output, dispatching on its ``"type"``."""
    kind = data.get("type") if isinstance(data, Mapping) else None
    if kind == "squared_exponential":
        return SquaredExponentialFeatures.from_dict(data)
    raise InputError(
        f"unknown feature type {kind!r}; expected 'squared_exponential' (the output of "
        "SquaredExponentialFeatures.to_dict())."
    )
