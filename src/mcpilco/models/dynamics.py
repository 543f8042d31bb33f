"""GP dynamics models: delta-state and speed-integration.

Both models feed the GPs with ``[spec.features(x), u]`` (angles as sin/cos) and differ in what
the GPs predict:

* :class:`DeltaStateModel`: one GP per state component, predicting ``x[t+1] - x[t]``.
* :class:`SpeedIntegrationModel`: one GP per velocity, predicting its change
  ``d = dq[t+1] - dq[t]``; then ``dq[t+1] = dq[t] + d`` and
  ``q[t+1] = q[t] + Ts*dq[t] + Ts/2*d``.

A model is fitted on any number of trajectories; :meth:`DynamicsModel.step` then propagates
M particles through a reparameterised sample of the GP predictive distribution.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from mcpilco.gp.exact import ExactGP, Posterior
from mcpilco.gp.kernels import Kernel, LinearFeatureKernel, PolynomialKernel, SEKernel
from mcpilco.gp.sod import select_subset
from mcpilco.settings import CHOICES, FEATURE_KERNEL, ModelConfig
from mcpilco.spec import StateSpec, take

log = logging.getLogger(__name__)

KernelFactory = Callable[[int, int, torch.Tensor], Kernel]
"""``(input_dim, num_outputs, training_inputs [N, D]) -> Kernel``."""


def make_kernel_factory(
    name: str, poly_degree: int = 2, features: Callable[[torch.Tensor], torch.Tensor] | None = None
) -> KernelFactory:
    """Kernel by name: ``se``, ``poly``, ``se+poly`` or ``se+features``; SE lengthscales start at
    the data std.

    ``se+features`` adds a linear kernel on ``features`` (a callable on GP inputs with a
    ``num_features`` attribute, e.g. :class:`mcpilco.gp.features.FeatureMap`): a semi-parametric
    model. Its weights start at ``1 / (F * mean(phi^2))`` per feature (within 1e-5 .. 1e5), so
    that every feature contributes about ``1 / F`` of the (standardised) target variance.
    """
    allowed = CHOICES["model.kernel"]
    if name not in allowed:
        raise ValueError(f"kernel {name!r} is not known; choose one of {allowed}")
    if (name == FEATURE_KERNEL) != (features is not None):
        raise ValueError(f"kernel {name!r}: a feature map is needed exactly for {FEATURE_KERNEL!r}")

    def factory(input_dim: int, num_outputs: int, X: torch.Tensor) -> Kernel:
        parts: list[Kernel] = []
        if "se" in name:
            ls = X.std(dim=0).clamp_min(1e-2).expand(num_outputs, input_dim).clone()
            parts.append(SEKernel(input_dim, num_outputs=num_outputs, lengthscale=ls))
        if "poly" in name:
            parts.append(PolynomialKernel(input_dim, degree=poly_degree, num_outputs=num_outputs))
        if features is not None:
            nf = int(features.num_features)  # type: ignore[attr-defined]
            w = (1.0 / (nf * features(X).square().mean(0).clamp_min(1e-12))).clamp(1e-5, 1e5)
            lin = LinearFeatureKernel(features, nf, num_outputs, weight=w, input_dim=input_dim)
            parts.append(lin)
        k = parts[0]
        for p in parts[1:]:
            k = k + p
        return k.to(dtype=X.dtype, device=X.device)

    return factory


def _check_array(name: str, a: np.ndarray, width: int, trial: int) -> None:
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(
            f"trajectory {trial}: {name} has shape {tuple(a.shape)}, expected (T, {width})"
        )
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        r, c = bad[0]
        raise ValueError(
            f"trajectory {trial}: {name} has a non-finite value {a[r, c]} at time step {r}, "
            f"column {c}"
        )


ROUNDING_WARN = 0.05
"""Above this :func:`rounding_to_noise`, a lower-precision model warns. Measured in float32 on
saved float64 models: the ``cartpole`` default's up to 0.0014, ``cartpole-pms``'s 0.017; the
full-state ``furuta`` rig's 0.03-0.09 in trial 2 and up to 0.76 by trial 10, where float32
rollouts learned neither of two seeds that float64 solved (docs/performance.md, "float32 and
the model's noise")."""

ROUNDING_QUANTILE = 0.9
"""The quantile over the kept points that :func:`rounding_to_noise` reports: a few points that
round badly (the largest difference on a ``cartpole-pms`` model was 12 times its 90th
percentile) say less about the particles than how broadly the rounding reaches."""


def rounding_to_noise(exact: Posterior, low: Posterior) -> list[float]:
    """Per output, the :data:`ROUNDING_QUANTILE` quantile over the first GP's kept points of the
    difference between the predictive means of ``exact`` and of ``low`` (the same posterior in a
    lower precision), over the output's noise std: how far the rounding alone moves one step's
    prediction, in units of the noise the model itself adds."""
    xq = exact.train_x[0, : exact.num_points[0]]
    with torch.no_grad():
        hi, _ = exact.predict(xq)
        lo, _ = low.predict(xq.to(low.dtype))
    err = (lo.to(hi.dtype) - hi).abs() / (exact.noise_var.sqrt() * exact.y_std)
    return torch.quantile(err, ROUNDING_QUANTILE, dim=0).tolist()


class DynamicsModel:
    """Base class: GP inputs and data handling shared by both model kinds.

    Args:
        spec: State description.
        input_dim: Number of inputs ``du``.
        dt: Sampling time (used by speed integration).
        kernel_factory: Builds the kernel for ``num_outputs`` GPs from the training inputs.
        settings: Hyper-parameter fitting and subset-of-data settings (the ``fit_*``, ``noise_*``
            and ``sod*`` fields of :class:`~mcpilco.config.ModelConfig`; ``kind`` and ``kernel``
            are chosen by the class and ``kernel_factory``).
        dtype: Of the particles the model propagates. GPs are always fitted in float64 (the
            Cholesky factorisations need it); with ``float32`` the prediction cache is
            converted once per fit, so rollouts run in single precision.
        device: Of every tensor the model creates.
    """

    kind = "base"

    def __init__(
        self,
        spec: StateSpec,
        input_dim: int,
        dt: float,
        kernel_factory: KernelFactory,
        settings: ModelConfig | None = None,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> None:
        self.spec = spec
        self.input_dim = int(input_dim)
        self.dt = float(dt)
        self.kernel_factory = kernel_factory
        self.settings = settings or ModelConfig()
        self.dtype = dtype
        self.fit_dtype = torch.float64
        self.device = torch.device(device)
        self.gp: ExactGP | None = None
        self.posterior: Posterior | None = None
        self.indices: list[torch.Tensor] | None = None
        self.X: torch.Tensor | None = None
        self.Y: torch.Tensor | None = None
        self.fit_points = 0  # transitions the last fit's marginal likelihood used
        self.output_bounds: tuple[torch.Tensor, torch.Tensor] | None = None
        self.rounding: list[float] | None = None  # of a lower-precision prediction cache

    # -- what the GPs predict -------------------------------------------------------------
    @property
    def num_outputs(self) -> int:
        raise NotImplementedError

    @property
    def gp_input_dim(self) -> int:
        return self.spec.feature_dim + self.input_dim

    def gp_inputs(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[..., dx]``, ``[..., du]`` -> ``[..., feature_dim + du]``."""
        return torch.cat([self.spec.features(x), u], dim=-1)

    def targets(self, states: torch.Tensor) -> torch.Tensor:
        """``[T+1, dx]`` -> ``[T, num_outputs]`` GP targets of consecutive states."""
        raise NotImplementedError

    def integrate(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """Next state from the current state ``[M, dx]`` and GP outputs ``[M, num_outputs]``."""
        raise NotImplementedError

    def integration_matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``A [dx, dx]``, ``B [dx, num_outputs]`` with ``integrate(x, d) = x A^T + d B^T``."""
        raise NotImplementedError

    # -- data and fitting -----------------------------------------------------------------
    def dataset(
        self, trajectories: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Stack ``(states [T+1, dx], inputs [T, du])`` pairs into ``X [N, D]``, ``Y [N, B]``."""
        if len(trajectories) == 0:
            raise ValueError("trajectories: no data to fit the model on")
        xs, ys = [], []
        for i, (states, inputs) in enumerate(trajectories):
            states = np.asarray(states, dtype=float)
            inputs = np.asarray(inputs, dtype=float)
            _check_array("states", states, self.spec.dim, i)
            _check_array("inputs", inputs, self.input_dim, i)
            if states.shape[0] != inputs.shape[0] + 1:
                raise ValueError(
                    f"trajectory {i}: {states.shape[0]} states need {states.shape[0] - 1} "
                    f"inputs, got {inputs.shape[0]}"
                )
            s = torch.as_tensor(states, dtype=self.fit_dtype, device=self.device)
            u = torch.as_tensor(inputs, dtype=self.fit_dtype, device=self.device)
            xs.append(self.gp_inputs(s[:-1], u))
            ys.append(self.targets(s))
        X, Y = torch.cat(xs), torch.cat(ys)
        if X.shape[0] == 0:
            raise ValueError("trajectories: every trajectory is empty")
        return X, Y

    def fit(
        self,
        trajectories: Sequence[tuple[np.ndarray, np.ndarray]],
        callback: Callable[[int, float], None] | None = None,
    ) -> list[float]:
        """Fit the GPs on all trajectories, select the subset of data, build the posterior.

        Hyper-parameters start from the previous fit when there was one (warm start).
        ``callback(iteration, loss)`` is called after every fitting iteration.

        Returns:
            The trace of the negative log marginal likelihood.
        """
        X, Y = self.dataset(trajectories)
        st = self.settings
        warm = self.gp is not None
        if not warm:
            kernel = self.kernel_factory(self.gp_input_dim, self.num_outputs, X)
            self.gp = ExactGP(
                kernel, noise_std=st.noise_std_init, noise_std_min=st.noise_std_min
            ).to(dtype=self.fit_dtype, device=self.device)
        self.gp.set_data(X, Y)
        self.X, self.Y = X, Y
        rows = None
        if warm and st.sod and st.sod_fit:
            with torch.no_grad():
                kept = select_subset(self.gp, threshold=st.sod_threshold, relative=st.sod_relative)
            rows = torch.unique(torch.cat(kept))
        self.fit_points = X.shape[0] if rows is None else int(rows.numel())
        trace = self.gp.fit(
            optimizer=st.fit_optimizer,
            iterations=st.fit_iterations,
            lr=st.fit_lr,
            callback=callback,
            rows=rows,
        )
        self._build_posterior()
        log.info(
            "model fitted on %d of %d transitions, kept %s points, final loss %.4f",
            self.fit_points,
            X.shape[0],
            self.num_points,
            trace[-1] if trace else float("nan"),
        )
        return trace

    def _build_posterior(self) -> None:
        st = self.settings
        assert self.gp is not None
        with torch.no_grad():
            self.indices = (
                select_subset(self.gp, threshold=st.sod_threshold, relative=st.sod_relative)
                if st.sod
                else None
            )
        self.posterior = self._prediction_cache()
        self.output_bounds = self._bounds()

    def _bounds(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(lo, hi) [num_outputs]``: the training targets' range widened by
        ``settings.output_bound`` times its width on each side (``None`` when that is 0; an
        output whose targets are all equal is left unbounded)."""
        m = self.settings.output_bound
        if m <= 0 or self.Y is None:
            return None
        lo, hi = self.Y.amin(0), self.Y.amax(0)
        w = torch.where(hi > lo, (hi - lo) * m, torch.inf)
        return (lo - w).to(self.dtype), (hi + w).to(self.dtype)

    def beyond_bounds(self, states: torch.Tensor, inputs: torch.Tensor) -> int:
        """How many particle-steps of a rollout (``states [T+1, M, dx]``, ``inputs [T, M, du]``)
        have a predictive mean outside :attr:`output_bounds` (where the samples are clipped)."""
        if self.output_bounds is None:
            return 0
        lo, hi = self.output_bounds
        with torch.no_grad():
            mean, _ = self.predict(states[:-1].flatten(0, 1), inputs.flatten(0, 1))
        return int(((mean < lo) | (mean > hi)).any(-1).sum())

    def _prediction_cache(self) -> Posterior:
        """The posterior in the rollouts' dtype; converted to a lower precision, its rounding
        is measured (:attr:`rounding`) and a warning given where it is large."""
        assert self.gp is not None
        post = self.gp.posterior(self.indices)
        if self.dtype == self.fit_dtype:
            self.rounding = None
            return post
        low = post.to(dtype=self.dtype)
        self.rounding = rounding_to_noise(post, low)
        if max(self.rounding) > ROUNDING_WARN:
            log.warning(
                "%s rollouts: the rounding of the GP means reaches %s of the model's noise std "
                "at %.0f %% of the kept points (outputs in order); above %g the particles follow "
                'the rounding more than the model, and dtype = "float64" avoids it',
                str(self.dtype).removeprefix("torch."),
                ", ".join(f"{r:.3g}" for r in self.rounding),
                100 * (1 - ROUNDING_QUANTILE),
                ROUNDING_WARN,
            )
        return low

    @property
    def num_points(self) -> list[int]:
        return [] if self.posterior is None else list(self.posterior.num_points)

    # -- prediction -----------------------------------------------------------------------
    def predict(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive mean and variance of the GP outputs for particles ``[M, dx]``, ``[M, du]``.

        Returns:
            ``mean [M, num_outputs]``, ``var [M, num_outputs]`` (latent function plus noise).
        """
        if self.posterior is None:
            raise RuntimeError("the model has not been fitted")
        if x.shape[-1] != self.spec.dim:
            raise ValueError(f"x: width {x.shape[-1]}, expected {self.spec.dim}")
        if u.shape[-1] != self.input_dim:
            raise ValueError(f"u: width {u.shape[-1]}, expected {self.input_dim}")
        return self.posterior.predict(self.gp_inputs(x, u), include_noise=True)

    def step(self, x: torch.Tensor, u: torch.Tensor, eps: torch.Tensor | None) -> torch.Tensor:
        """One reparameterised sample of the next state.

        Args:
            x: ``[M, dx]`` particles.
            u: ``[M, du]`` inputs.
            eps: ``[M, num_outputs]`` standard-normal noise; ``None`` gives the mean.

        Returns:
            ``[M, dx]`` next states, differentiable with respect to ``x`` and ``u``; the
            sampled outputs are clipped to :attr:`output_bounds` (see
            :class:`~mcpilco.config.ModelConfig`, ``output_bound``).
        """
        mean, var = self.predict(x, u)
        d = mean if eps is None else mean + var.sqrt() * eps
        if self.output_bounds is not None:
            d = torch.clamp(d, *self.output_bounds)
        return self.integrate(x, d)

    # -- persistence ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        assert self.gp is not None
        return {
            "kind": self.kind,
            "gp": self.gp.state_dict(),
            "X": self.X.detach().cpu(),
            "Y": self.Y.detach().cpu(),
            "indices": None if self.indices is None else [i.cpu() for i in self.indices],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["kind"] != self.kind:
            raise ValueError(f"model file holds a {state['kind']!r} model, not {self.kind!r}")
        X = state["X"].to(self.fit_dtype).to(self.device)
        Y = state["Y"].to(self.fit_dtype).to(self.device)
        kernel = self.kernel_factory(self.gp_input_dim, self.num_outputs, X)
        self.gp = ExactGP(
            kernel,
            noise_std=self.settings.noise_std_init,
            noise_std_min=self.settings.noise_std_min,
        ).to(dtype=self.fit_dtype, device=self.device)
        self.gp.set_data(X, Y)
        self.X, self.Y = X, Y
        self.gp.load_state_dict(state["gp"])
        self.indices = (
            None if state["indices"] is None else [i.to(self.device) for i in state["indices"]]
        )
        self.posterior = self._prediction_cache()
        self.output_bounds = self._bounds()


class DeltaStateModel(DynamicsModel):
    """One GP per state component predicting ``x[t+1] - x[t]``."""

    kind = "delta"

    @property
    def num_outputs(self) -> int:
        return self.spec.dim

    def targets(self, states: torch.Tensor) -> torch.Tensor:
        return states[1:] - states[:-1]

    def integrate(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return x + d

    def integration_matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        eye = torch.eye(self.spec.dim, dtype=self.dtype, device=self.device)
        return eye, eye.clone()


class SpeedIntegrationModel(DynamicsModel):
    """One GP per velocity predicting its change; positions integrated from the velocities."""

    kind = "speed"

    def __init__(self, spec: StateSpec, *args: Any, **kwargs: Any) -> None:
        if not spec.is_mechanical:
            raise ValueError(
                "speed-integration model: the state must consist of positions and their "
                f"velocities; StateSpec has positions {spec.positions}, velocities "
                f"{spec.velocities} for {spec.dim} components"
            )
        super().__init__(spec, *args, **kwargs)
        self._q = list(spec.positions)
        self._dq = list(spec.velocities)
        # Scatter q and dq back to state order.
        order = self._q + self._dq
        self._inverse = [order.index(i) for i in range(spec.dim)]
        self._ordered = self._inverse == list(range(spec.dim))

    @property
    def num_outputs(self) -> int:
        return len(self._dq)

    def targets(self, states: torch.Tensor) -> torch.Tensor:
        dq = states[:, self._dq]
        return dq[1:] - dq[:-1]

    def integrate(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        q, dq = take(x, tuple(self._q)), take(x, tuple(self._dq))
        dq_next = dq + d
        q_next = torch.add(q, dq + 0.5 * d, alpha=self.dt)
        out = torch.cat([q_next, dq_next], dim=-1)
        return out if self._ordered else out[..., self._inverse]

    def integration_matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        dx = self.spec.dim
        a = torch.eye(dx, dtype=self.dtype, device=self.device)
        b = torch.zeros(dx, len(self._dq), dtype=self.dtype, device=self.device)
        for j, (q, dq) in enumerate(zip(self._q, self._dq)):
            a[q, dq] = self.dt
            b[q, j] = 0.5 * self.dt
            b[dq, j] = 1.0
        return a, b


MODELS: dict[str, type[DynamicsModel]] = {
    "delta": DeltaStateModel,
    "speed": SpeedIntegrationModel,
}
