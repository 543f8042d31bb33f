"""Particle propagation through a policy and a GP dynamics model."""

from __future__ import annotations

import torch

from mcpilco.models.dynamics import DynamicsModel


def dropout_masks(
    shape: tuple[int, ...], p: float, generator: torch.Generator, like: torch.Tensor
) -> torch.Tensor | None:
    """Inverted-dropout masks: 0 with probability ``p``, else ``1/(1-p)``; ``None`` when p = 0."""
    if p <= 0:
        return None
    keep = torch.rand(shape, generator=generator, dtype=like.dtype, device=like.device) >= p
    return keep.to(like.dtype) / (1.0 - p)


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
        policy: ``policy(x [M, dx], dropout_mask [M, num_basis] | None) -> u [M, du]``.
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
    masks = dropout_masks((steps, m, nb), dropout, generator, x0) if nb else None
    xs, us = [x0], []
    x = x0
    for t in range(steps):
        u = policy(x, None if masks is None else masks[t])
        x = model.step(x, u, None if eps is None else eps[t])
        xs.append(x)
        us.append(u)
    return torch.stack(xs), torch.stack(us)
