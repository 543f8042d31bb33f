"""The tip of a planar serial arm, for a cost and a success criterion declared on it.

A planar arm with joint angles ``q_1 .. q_n`` (each relative to the link before it, the first
to the base's x axis) and link lengths ``l_1 .. l_n`` has its tip at
``sum_k l_k (cos phi_k, sin phi_k)`` with ``phi_k = q_1 + ... + q_k``. The target is a point in
the same plane: two state components (a target that comes with each episode, as Gymnasium's
``Reacher-v5`` observes it) or two numbers. ``cost.name = "planar-tip"`` and
``success = "planar-tip"`` are declared on it, so the state needs only the angles, velocities
and target: an observed fingertip offset can be left out of it (``[system.layout] ignore``),
and the model need not learn the arm's kinematics.

Example:
    >>> import torch
    >>> from mcpilco.spec import StateSpec
    >>> spec = StateSpec(("q1", "q2", "tx", "ty"), angles=(0, 1))
    >>> arm = PlanarArm.parse(spec, ["q1", "q2"], [0.1, 0.11], ["tx", "ty"])
    >>> x = torch.tensor([[0.0, torch.pi / 2, 0.1, 0.11]], dtype=torch.float64)
    >>> arm.distance(x).tolist()  # tip at (0.1, 0.11): on the target
    [0.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from mcpilco.spec import StateSpec


@dataclass(frozen=True)
class PlanarArm:
    """Joint indices into the state, link lengths and the target (per coordinate a state
    index, or None where ``target_value`` holds a fixed coordinate)."""

    joints: tuple[int, ...]
    lengths: tuple[float, ...]
    target_index: tuple[int | None, int | None]
    target_value: tuple[float, float]

    @classmethod
    def parse(
        cls, spec: StateSpec | None, joints: Any, lengths: Any, target: Any, field: str = "params"
    ) -> PlanarArm:
        """Resolve names against ``spec``; ``ValueError`` names ``FIELD.joints`` etc."""
        if spec is None:
            raise ValueError(f"{field}: a planar-arm tip needs the state description")
        names = list(spec.names)
        if not isinstance(joints, list | tuple) or not joints:
            raise ValueError(
                f"{field}.joints: expected a list of joint angle names, got {joints!r}"
            )
        idx = []
        for i, j in enumerate(joints):
            if j not in names:
                raise ValueError(f"{field}.joints[{i}]: {j!r} is not a state component {names}")
            idx.append(names.index(j))
        if not isinstance(lengths, list | tuple) or len(lengths) != len(idx):
            raise ValueError(
                f"{field}.lengths: expected {len(idx)} link lengths (one per joint), got "
                f"{lengths!r}"
            )
        for i, v in enumerate(lengths):
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v < math.inf:
                raise ValueError(f"{field}.lengths[{i}]: expected a length > 0, got {v!r}")
        if not isinstance(target, list | tuple) or len(target) != 2:
            raise ValueError(
                f"{field}.target: expected [x, y], each a state component name or a number, "
                f"got {target!r}"
            )
        t_idx: list[int | None] = []
        t_val: list[float] = []
        for i, t in enumerate(target):
            if isinstance(t, str):
                if t not in names:
                    raise ValueError(f"{field}.target[{i}]: {t!r} is not a state component {names}")
                t_idx.append(names.index(t))
                t_val.append(0.0)
            elif isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
                t_idx.append(None)
                t_val.append(float(t))
            else:
                raise ValueError(f"{field}.target[{i}]: expected a name or a number, got {t!r}")
        return cls(tuple(idx), tuple(float(v) for v in lengths), tuple(t_idx), tuple(t_val))  # type: ignore[arg-type]

    def tip(self, x: torch.Tensor) -> torch.Tensor:
        """``[..., 2]`` tip positions of states ``x [..., dx]``."""
        phi = torch.cumsum(x[..., list(self.joints)], dim=-1)
        ln = torch.tensor(self.lengths, dtype=x.dtype, device=x.device)
        return torch.stack(((ln * phi.cos()).sum(-1), (ln * phi.sin()).sum(-1)), dim=-1)

    def target(self, x: torch.Tensor) -> torch.Tensor:
        """``[..., 2]`` target positions of states ``x [..., dx]``."""
        parts = [
            x[..., i] if i is not None else torch.full_like(x[..., 0], v)
            for i, v in zip(self.target_index, self.target_value, strict=True)
        ]
        return torch.stack(parts, dim=-1)

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """``[...]`` distances from tip to target."""
        return self.squared_distance(x).sqrt()

    def squared_distance(self, x: torch.Tensor) -> torch.Tensor:
        """``[...]`` squared distances (smooth at the target, for a cost's gradient)."""
        d = self.tip(x) - self.target(x)
        return (d * d).sum(-1)
