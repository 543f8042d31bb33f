"""Particle propagation through a policy and a GP dynamics model."""

from __future__ import annotations

import math

import torch

from mcpilco.models.dynamics import DynamicsModel


def dropout_keep(
    shape: tuple[int, ...], p: float, generator: torch.Generator, device: torch.device
) -> tuple[torch.Tensor, float] | None:
    """Boolean keep masks with drop probability ``p`` rounded to a multiple of 1/256.

    Each decision compares one random byte with ``round(256 p)``, so one 64-bit random integer
    serves eight decisions: about four times cheaper than a float uniform per entry, which
    dominated the time of small rollouts. The schedule's values (0.25, 0.125) are exact.

    Returns:
        ``(keep [shape] bool, scale)`` with ``scale = 1 / (1 - p_used)``, or ``None`` when the
        rounded probability is zero.
    """
    thr = round(256 * p)
    if thr <= 0:
        return None
    if thr >= 256:
        raise ValueError(f"dropout probability must be below 1, got {p}")
    n = math.prod(shape)
    r = torch.randint(
        -(2**63),
        2**63 - 1,
        ((n + 7) // 8,),
        dtype=torch.int64,
        generator=generator,
        device=device,
    )
    keep = r.view(torch.uint8)[:n].view(shape) >= thr
    return keep, 256.0 / (256 - thr)


def rollout(
    model: DynamicsModel,
    policy: torch.nn.Module,
    x0: torch.Tensor,
    steps: int,
    generator: torch.Generator,
    dropout: float = 0.0,
    sample: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Propagate M particles for ``steps`` steps with reparameterised GP samples.

    The noise of every step and the dropout masks are drawn up front from ``generator``, so the
    whole rollout is a deterministic, differentiable function of the policy parameters.

    Args:
        model: A fitted dynamics model.
        policy: ``policy(x [M, dx]) -> u [M, du]``; with dropout it is called as
            ``policy(x, keep [M, num_basis] bool, scale)`` (inverted dropout, see
            :meth:`mcpilco.policies.rbf.RBFPolicy.forward`). A policy whose attribute
            ``time_varying`` is true also gets the step as ``t=t`` (e.g.
            :class:`mcpilco.tracking.TrackingPolicy`).
        x0: ``[M, dx]`` initial particles.
        steps: Horizon T.
        generator: Source of the sampling noise and dropout masks.
        dropout: Probability of dropping each basis activation (0 disables dropout).
        sample: ``False`` propagates the predictive mean (no sampling noise).

    Returns:
        ``states [T+1, M, dx]`` and ``inputs [T, M, du]``.
    """
    m = x0.shape[0]
    eps = (
        torch.randn(
            (steps, m, model.num_outputs), generator=generator, dtype=x0.dtype, device=x0.device
        )
        if sample
        else None
    )
    nb = getattr(policy, "num_basis", None)
    masks = dropout_keep((steps, m, nb), dropout, generator, x0.device) if nb else None
    xs, us = [x0], []
    x = x0
    timed = bool(getattr(policy, "time_varying", False))
    for t in range(steps):
        kw = {"t": t} if timed else {}
        u = policy(x, **kw) if masks is None else policy(x, masks[0][t], masks[1], **kw)
        x = model.step(x, u, None if eps is None else eps[t])
        xs.append(x)
        us.append(u)
    return torch.stack(xs), torch.stack(us)
