"""Particle propagation through a policy and a GP dynamics model."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from mcpilco.gp.fused import predict_backward, predict_forward
from mcpilco.models.dynamics import DeltaStateModel, DynamicsModel, SpeedIntegrationModel
from mcpilco.policies.rbf import RBFConstants, RBFPolicy, rbf_backward, rbf_constants, rbf_forward
from mcpilco.rollout_kernel import RolloutKernel, check_kernel

if TYPE_CHECKING:
    from mcpilco.measurement import MeasurementModel


def dropout_keep(
    shape: tuple[int, ...], p: float, generator: torch.Generator, device: torch.device
) -> tuple[torch.Tensor, float] | None:
    """Boolean keep masks with drop probability ``p`` rounded to a multiple of 1/256.

    Each decision compares one random byte with ``thr = round(256 p)``, so one 64-bit random
    integer serves eight decisions: about four times cheaper than a float uniform per entry,
    which dominated the time of small rollouts. The schedule's values (0.25, 0.125) are exact.
    When ``thr`` is a power of two (those two values) ``byte >= thr`` is ``byte & ~(thr - 1)``
    being non-zero: one AND on the 64-bit words and a cast to bool, 6-8x faster than comparing
    the bytes (same decisions).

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
    if thr & (thr - 1) == 0:
        high = (256 - thr) * 0x0101010101010101  # the bits >= thr of every byte
        r &= high - 2**64 if high >= 2**63 else high
        keep = r.view(torch.uint8)[:n].view(shape).bool()
    else:
        keep = r.view(torch.uint8)[:n].view(shape) >= thr
    return keep, 256.0 / (256 - thr)


class FusedStep:
    """One time step of an RBF policy on a GP model with a fused predictor, as one graph node.

    ``x -> (x_next, u)``: state features (sin/cos of the angles), the policy, the GP prediction
    at ``[features, u]``, the reparameterised sample (clipped to the model's
    :attr:`~mcpilco.models.dynamics.DynamicsModel.output_bounds`) and the integration, with a
    hand-written backward that chains the policy's and the GP's
    (:func:`mcpilco.policies.rbf.rbf_backward`, :func:`mcpilco.gp.fused.predict_backward`). Per
    time step (forward and backward) that is two Python functions and about 185 dispatched
    tensor operations instead of about 20 graph nodes and 250 operations, and the features are
    computed once for policy and model; what the policy needs of its parameters is made once per
    rollout (:meth:`constants`). The policy may see another state than the model (``xp``: the
    online estimate of MC-PILCO4PMS, see :func:`mcpilco.rollout.pms_rollout`); then the
    gradient reaches both. Build with :meth:`build`, which returns ``None`` when the pair does
    not qualify (then the rollout calls policy and model as usual).
    ``tests/test_rollout.py`` and ``tests/test_pms.py`` check states and gradients against that
    path.
    """

    def __init__(self, model: DynamicsModel, policy: RBFPolicy) -> None:
        assert model.posterior is not None and model.posterior.predictor is not None
        self.fp = model.posterior.predictor
        self.policy = policy
        spec = model.spec
        dt, dev = model.dtype, model.device
        eye = torch.eye(spec.dim, dtype=dt, device=dev)
        self.angles = bool(spec.angles)
        self.p_lin = eye[list(spec.non_angles)].t().contiguous()  # [dx, nl]
        self.p_ang = eye[list(spec.angles)].t().contiguous()  # [dx, na]
        self.num_lin = len(spec.non_angles)
        self.num_features = spec.feature_dim
        self.a, self.b = model.integration_matrices()  # x_next = x A^T + d B^T
        self.a_t, self.b_t = self.a.t(), self.b.t()
        self.bounds = model.output_bounds
        self.p_lin_t, self.p_ang_t = self.p_lin.t(), self.p_ang.t()

    @classmethod
    def build(cls, model: DynamicsModel, policy: Any, dtype: torch.dtype) -> FusedStep | None:
        if type(policy) is not RBFPolicy or type(model) not in (
            DeltaStateModel,
            SpeedIntegrationModel,
        ):
            return None
        post = model.posterior
        if (
            post is None
            or post.predictor is None
            or not post.fused
            or policy.spec != model.spec
            or not (model.dtype == post.predictor.dtype == policy.centres.dtype == dtype)
        ):
            return None
        return cls(model, policy)

    def constants(self, scale: float) -> RBFConstants:
        """The policy's per-rollout constants (:func:`mcpilco.policies.rbf.rbf_constants`)."""
        pol = self.policy
        return rbf_constants(pol.log_lengthscales, pol.centres, pol.weights, scale)

    def __call__(
        self,
        x: Tensor,
        keep: Tensor | None,
        k: RBFConstants,
        eps: Tensor | None,
        xp: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """One step from ``x`` ``[M, dx]`` with the policy constants ``k`` of
        :meth:`constants`; the policy sees ``xp`` (default: ``x``)."""
        mask = None if keep is None else keep.view(torch.uint8)
        return _FusedStepFn.apply(x, xp, k.inv, k.cz, k.w_eff, self, k, mask, eps)

    def features(self, x: Tensor) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Features ``[M, F]`` of ``x`` and the sines and cosines of its angles."""
        if not self.angles:
            return x, None, None
        xa = torch.mm(x, self.p_ang)
        sa, ca = torch.sin(xa), torch.cos(xa)
        return torch.cat([torch.mm(x, self.p_lin), sa, ca], 1), sa, ca

    def features_backward(
        self, g_f: Tensor, sa: Tensor | None, ca: Tensor | None, g_x: Tensor | None
    ) -> Tensor:
        """``g_x`` plus the gradient that ``g_f`` (on the features) sends to the state."""
        if not self.angles:
            return g_f if g_x is None else g_x + g_f
        nl, na = self.num_lin, sa.shape[1]
        g_a = g_f[:, nl : nl + na] * ca - g_f[:, nl + na :] * sa
        if g_x is None:
            return torch.mm(g_f[:, :nl], self.p_lin_t).addmm_(g_a, self.p_ang_t)
        return g_x.addmm_(g_f[:, :nl], self.p_lin_t).addmm_(g_a, self.p_ang_t)


class _FusedStepFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, xp, inv, cz, w_eff, st: FusedStep, k: RBFConstants, mask, eps):  # type: ignore[override]
        f, sa, ca = st.features(x)
        fp, spa, cpa = (f, None, None) if xp is None else st.features(xp)
        u, rbf_saved = rbf_forward(fp, k, st.policy.u_max, mask)
        mean, var, gp_saved = predict_forward(torch.cat([f, u], 1), st.fp, True)
        sd = inside = None
        if eps is None:
            d = mean
        else:
            sd = var.sqrt()
            d = torch.addcmul(mean, sd, eps)
        if st.bounds is not None:
            dc = torch.clamp(d, *st.bounds)
            inside, d = dc == d, dc
        x_next = torch.mm(x, st.a_t).addmm_(d, st.b_t)
        ctx.st, ctx.k, ctx.split = st, k, xp is not None  # k: per-rollout, shared by the steps
        ctx.n_rbf = len(rbf_saved)
        ctx.save_for_backward(sa, ca, spa, cpa, sd, eps, inside, *rbf_saved, *gp_saved)
        return x_next, u

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_xn, g_u):  # type: ignore[override]
        st: FusedStep = ctx.st
        sa, ca, spa, cpa, sd, eps, inside, *rest = ctx.saved_tensors
        rbf_saved, gp_saved = rest[: ctx.n_rbf], rest[ctx.n_rbf :]
        if g_xn is None:
            m = rbf_saved[0].shape[0]  # f [M, F]
            g_xn = torch.zeros(m, st.a.shape[0], dtype=st.a.dtype, device=st.a.device)
        g_x = torch.mm(g_xn, st.a)
        g_d = torch.mm(g_xn, st.b)
        if inside is not None:  # a clipped output does not depend on the inputs
            g_d = g_d * inside
        g_var = None if eps is None else g_d * eps * (0.5 / sd)
        g_q = predict_backward(st.fp, gp_saved, g_d, g_var)
        nf = st.num_features
        g_pol = g_q[:, nf:] if g_u is None else g_q[:, nf:] + g_u
        g_fp, g_inv, g_cz, g_w = rbf_backward(rbf_saved, ctx.k, g_pol)
        if ctx.split:
            g_xp = st.features_backward(g_fp, spa, cpa, None)
            g_x = st.features_backward(g_q[:, :nf], sa, ca, g_x)
        else:
            g_xp = None
            g_x = st.features_backward(g_fp + g_q[:, :nf], sa, ca, g_x)
        return g_x, g_xp, g_inv, g_cz, g_w, None, None, None, None


Noise = tuple[Tensor | None, tuple[Tensor, float] | None]
"""The random numbers of one rollout: model noise ``eps [T, M, num_outputs]`` (None without
sampling) and the dropout masks ``(keep [T, M, num_basis] bool, scale)`` (None without
dropout)."""

RolloutFn = Callable[..., tuple[Tensor, Tensor]]
"""A particle rollout called like :func:`rollout` (``model, policy, x0, steps, generator``,
then ``dropout`` and ``sample`` by keyword), returning ``states [T+1, M, dx]`` and ``inputs
[T, M, du]``."""


def draw_noise(
    model: DynamicsModel,
    policy: torch.nn.Module,
    particles: int,
    steps: int,
    generator: torch.Generator,
    dropout: float,
    sample: bool,
    like: Tensor,
) -> Noise:
    """Every random number of :func:`rollout` for ``particles`` particles, in its order: the
    model noise (standard normal, dtype and device of ``like``), then the dropout masks."""
    eps = (
        torch.randn(
            (steps, particles, model.num_outputs),
            generator=generator,
            dtype=like.dtype,
            device=like.device,
        )
        if sample
        else None
    )
    nb = getattr(policy, "num_basis", None)
    masks = dropout_keep((steps, particles, nb), dropout, generator, like.device) if nb else None
    return eps, masks


def rollout(
    model: DynamicsModel,
    policy: torch.nn.Module,
    x0: torch.Tensor,
    steps: int,
    generator: torch.Generator,
    dropout: float = 0.0,
    sample: bool = True,
    fused: bool = True,
    observe: Callable[[int, Tensor], Tensor] | None = None,
    noise: Noise | None = None,
    kernel: str = "auto",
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
            :class:`mcpilco.policies.tracking.TrackingPolicy`).
        x0: ``[M, dx]`` initial particles.
        steps: Horizon T.
        generator: Source of the sampling noise and dropout masks.
        dropout: Probability of dropping each basis activation (0 disables dropout).
        sample: ``False`` propagates the predictive mean (no sampling noise).
        fused: Take each time step as one :class:`FusedStep` node where the policy and model
            qualify (same numbers; ``False`` calls policy and model separately).
        observe: What the policy sees instead of the state: ``observe(t, x_t)`` is called with
            the particles of every step ``t = 0 .. T`` in order and returns the policy's input
            ``[M, dx]`` (e.g. the online estimate of MC-PILCO4PMS,
            :func:`mcpilco.rollout.pms_rollout`); gradients flow through it.
        noise: The random numbers of :func:`draw_noise` for these particles (``generator``,
            ``dropout`` and ``sample`` are then not used): :mod:`mcpilco.parallel` draws them
            for the whole batch and rolls out slices of it.
        kernel: ``"auto"`` (default) or ``"numba"``: where the fused step applies with a SE,
            polynomial or SE + polynomial GP kernel on the CPU and without ``observe``, roll
            out all steps as one compiled :class:`mcpilco.rollout_kernel.RolloutKernel` (same
            numbers up to rounding; ``"numba"`` refuses to run without numba); ``"torch"``:
            never (``optim.kernel`` in the config).

    Returns:
        ``states [T+1, M, dx]`` and ``inputs [T, M, du]``.
    """
    step, compiled = _kernel_step(model, policy, x0, fused, kernel, observe)
    if noise is None:
        noise = draw_noise(model, policy, x0.shape[0], steps, generator, dropout, sample, x0)
    eps, masks = noise
    if compiled:
        assert step is not None
        return RolloutKernel(step)(x0, steps, eps, masks)
    timed = bool(getattr(policy, "time_varying", False))
    return _stepwise(model, policy, x0, steps, step, eps, masks, observe, timed)


def _kernel_step(
    model: DynamicsModel,
    policy: torch.nn.Module,
    x0: Tensor,
    fused: bool,
    kernel: str,
    observe: Callable[[int, Tensor], Tensor] | None = None,
) -> tuple[FusedStep | None, bool]:
    """The pair's :class:`FusedStep` (None where it does not apply or ``fused`` is false) and
    whether the compiled kernel rolls it out (``kernel``, see :func:`rollout`)."""
    if kernel != "auto":
        check_kernel(kernel, "kernel")
    timed = bool(getattr(policy, "time_varying", False))
    step = FusedStep.build(model, policy, x0.dtype) if fused and not timed else None
    compiled = kernel != "torch" and RolloutKernel.reason(model, policy, x0, step, observe) is None
    return step, compiled


def _stepwise(
    model: DynamicsModel,
    policy: torch.nn.Module,
    x0: Tensor,
    steps: int,
    step: FusedStep | None,
    eps: Tensor | None,
    masks: tuple[Tensor, float] | None,
    observe: Callable[[int, Tensor], Tensor] | None,
    timed: bool,
) -> tuple[Tensor, Tensor]:
    """:func:`rollout` one step at a time: a :class:`FusedStep` node per step (``step``), or
    policy and model called separately (``step`` None)."""
    xs, us = [x0], []
    x = x0
    xp = None if observe is None else observe(0, x0)
    k = None if step is None else step.constants(1.0 if masks is None else masks[1])
    for t in range(steps):
        e = None if eps is None else eps[t]
        if step is not None:
            keep = None if masks is None else masks[0][t]
            x, u = step(x, keep, k, e, xp=xp)
        else:
            kw = {"t": t} if timed else {}
            seen = x if xp is None else xp
            u = policy(seen, **kw) if masks is None else policy(seen, masks[0][t], masks[1], **kw)
            x = model.step(x, u, e)
        if observe is not None:
            xp = observe(t + 1, x)
        xs.append(x)
        us.append(u)
    return torch.stack(xs), torch.stack(us)


def pms_noise(
    model: DynamicsModel,
    policy: torch.nn.Module,
    measurement: MeasurementModel,
    particles: int,
    steps: int,
    generator: torch.Generator,
    dropout: float,
    sample: bool,
    like: torch.Tensor,
) -> tuple[torch.Tensor, Noise]:
    """Every random number of :func:`pms_rollout` in its order: the measurement noise
    ``[T+1, M, n_measured]`` (scaled; zeros without ``sample``), then those of
    :func:`mcpilco.rollout.draw_noise`."""
    opts = {"dtype": like.dtype, "device": like.device}
    nm = len(measurement.measured)
    noise = torch.randn((steps + 1, particles, nm), generator=generator, **opts)
    noise = noise * torch.as_tensor(measurement.noise_std, **opts)
    if not sample:
        noise = torch.zeros_like(noise)
    rest = draw_noise(model, policy, particles, steps, generator, dropout, sample, like)
    return noise, rest


def pms_rollout(
    model: DynamicsModel,
    policy: torch.nn.Module,
    x0: torch.Tensor,
    steps: int,
    generator: torch.Generator,
    measurement: MeasurementModel,
    dropout: float = 0.0,
    sample: bool = True,
    return_estimates: bool = False,
    fused: bool = True,
    noise: tuple[torch.Tensor, Noise] | None = None,
    kernel: str = "auto",
) -> tuple[torch.Tensor, ...]:
    """Propagate M particles with the online measurement chain in the loop.

    This is :func:`mcpilco.rollout.rollout` with the policy seeing the estimate (``observe``),
    each measured component taken ``measurement.delay`` steps back where it arrives late.
    Random numbers are drawn up front from ``generator``, in this order: the measurement noise
    ``[T+1, M, n_measured]`` (standard normal, scaled by ``measurement.noise_std``), the model
    noise ``[T, M, num_outputs]``, then the dropout masks. ``sample=False`` propagates
    the predictive mean and measures without noise.

    Args:
        model: A fitted dynamics model.
        policy: As for :func:`mcpilco.rollout.rollout`.
        x0: ``[M, dx]`` initial particles (true states).
        steps: Horizon T.
        generator: Source of every random number.
        measurement: Which components are measured, their noise, the online filter.
        dropout: Probability of dropping each basis activation.
        sample: ``False``: no model noise and no measurement noise.
        return_estimates: Also return the estimates the policy saw.
        fused: Take policy and model of each time step as one
            :class:`~mcpilco.rollout.FusedStep` node (policy on the estimate) where they
            qualify; same numbers as ``False``, which calls them separately.
        noise: The random numbers of :func:`pms_noise` for these particles (``generator``,
            ``dropout`` and ``sample`` are then not used; see :mod:`mcpilco.parallel`).
        kernel: As for :func:`mcpilco.rollout.rollout`: where the compiled kernel applies,
            it runs the measurement chain too (same numbers up to rounding).

    Returns:
        ``states [T+1, M, dx]`` (true particle states, for the cost), ``inputs [T, M, du]``
        and, with ``return_estimates``, ``estimates [T+1, M, dx]``.
    """
    if noise is None:
        noise = pms_noise(
            model, policy, measurement, x0.shape[0], steps, generator, dropout, sample, x0
        )
    meas_noise, model_noise = noise
    step, compiled = _kernel_step(model, policy, x0, fused, kernel)
    if compiled:  # the kernel runs the measurement chain itself
        assert step is not None
        out = RolloutKernel(step, measurement)(x0, steps, *model_noise, meas_noise)
    else:
        out = _observed_rollout(model, policy, x0, steps, generator, measurement, noise, fused)
    return out if return_estimates else out[:2]


def _observed_rollout(
    model: DynamicsModel,
    policy: torch.nn.Module,
    x0: Tensor,
    steps: int,
    generator: torch.Generator,
    measurement: MeasurementModel,
    noise: tuple[Tensor, Noise],
    fused: bool,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`pms_rollout` on the torch path: states, inputs and the estimates the policy saw,
    the estimator called by :func:`rollout` as its ``observe``."""
    meas_noise, model_noise = noise
    meas = torch.tensor(measurement.measured, device=x0.device)
    est = measurement.estimator()
    xhs: list[Tensor] = []
    history: list[Tensor] = []  # the particles' states so far, for the delays

    def observe(t: int, x: Tensor) -> Tensor:
        history.append(x)
        z = measurement.lagged(history).index_select(-1, meas) + meas_noise[t]
        xhs.append(est.reset(z) if t == 0 else est.update(z))
        return xhs[-1]

    # the noise is given: rollout draws nothing from the generator
    states, inputs = rollout(
        model, policy, x0, steps, generator, fused=fused, observe=observe, noise=model_noise
    )
    return states, inputs, torch.stack(xhs)
