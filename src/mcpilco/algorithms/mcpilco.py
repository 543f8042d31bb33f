"""The MC-PILCO trial loop: explore, then (fit model, optimise policy, execute) per trial.

Every phase writes its files atomically into the run directory and then records one line in
``metrics.jsonl``; :meth:`MCPILCO.run` skips the phases already recorded, so the same call both
starts and resumes a run. Each phase draws its randomness from a generator seeded by
``(seed, trial, phase)``, which makes a resumed run reach the same result as an uninterrupted one.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from mcpilco.costs import Cost, cost_from_config, trajectory_costs
from mcpilco.distributions import InitialDistribution
from mcpilco.errors import (
    ConfigError,
    GPNumericalError,
    MeasurementError,
    ModelFitError,
    OptimisationError,
    RunFailure,
)
from mcpilco.faults import with_faults
from mcpilco.gp.features import model_feature_map
from mcpilco.measurement import measured_system
from mcpilco.models.dynamics import MODELS, DynamicsModel, make_kernel_factory
from mcpilco.optimize import OptimResult, expected_cost, optimize_policy, success_fraction
from mcpilco.policies import controller, make_policy
from mcpilco.policies.exploration import make_exploration
from mcpilco.policies.rbf import RBFPolicy
from mcpilco.recovery import counting, note
from mcpilco.rollout import RolloutFn, rollout
from mcpilco.runs import (
    RunDir,
    checkpoint_file,
    code_version,
    data_file,
    host_description,
    model_file,
    particles_file,
    policy_file,
    trace_file,
)
from mcpilco.settings import ExperimentConfig, trial_optim
from mcpilco.systems import success_fn, system_from_config
from mcpilco.systems.base import Controller, System, Trajectory

log = logging.getLogger(__name__)

PHASE_IDS = {"explore": 0, "model": 1, "policy": 2, "execute": 3, "init": 4}
Events = Callable[[str, dict[str, Any]], None]


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable``), or None (unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_trial_data(path: Any, data: dict[str, np.ndarray], dx: int, du: int) -> None:
    """Check the arrays of a trial's ``data.npz``: ``states [T+1, dx]`` and ``inputs [T, du]``,
    real-valued and finite.

    Raises:
        ValueError: naming the file, the array and the first offending index.
    """
    for key in ("states", "inputs"):
        if key not in data:
            raise ValueError(f"{path}: no array {key!r} (has {sorted(data)})")
    s, u = data["states"], data["inputs"]
    for key, a, w in (("states", s, dx), ("inputs", u, du)):
        if a.ndim != 2 or a.shape[1] != w or not np.issubdtype(a.dtype, np.number):
            raise ValueError(
                f"{path}: {key} has shape {a.shape} dtype {a.dtype}, expected (T, {w}) numbers"
            )
        if np.iscomplexobj(a) or not np.isfinite(a).all():
            r, c = np.argwhere(~np.isfinite(a))[0] if not np.iscomplexobj(a) else (0, 0)
            raise ValueError(f"{path}: {key}[{r}, {c}] is {a[r, c]}, not a finite real number")
    if s.shape[0] != u.shape[0] + 1 or u.shape[0] == 0:
        raise ValueError(
            f"{path}: {s.shape[0]} states need {s.shape[0] - 1} inputs (at least 1), got "
            f"{u.shape[0]}"
        )


def phase_seed(seed: int, trial: int, phase: str) -> int:
    return int(np.random.SeedSequence([seed, trial, PHASE_IDS[phase]]).generate_state(1)[0])


def torch_generator(seed: int, device: torch.device) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    return g


def _dtype(name: str) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64}[name]


PROGRESS_EVERY_S = 10.0
"""Seconds between rewrites of ``RUN_DIR/.progress.json`` within a phase."""

CHECKPOINT_EVERY_S = 60.0
"""Seconds between checkpoints of a policy optimisation (``trial_KKK/optim_state.pt``)."""


class _Progress:
    """A trial-loop observer that passes every event on and records in the run directory where
    the current phase stands (:meth:`mcpilco.runs.RunDir.write_progress`): at each phase start,
    then at most every :data:`PROGRESS_EVERY_S` seconds of model fitting or policy optimisation
    (iteration, loss or cost). Read by :mod:`mcpilco.experiments.status`."""

    def __init__(self, run: RunDir, events: Events) -> None:
        self.run, self.events, self.last = run, events, -math.inf
        self.phase: dict[str, Any] = {}
        self.step: dict[str, Any] = {}  # the last step recorded in this phase

    def __call__(self, kind: str, info: dict[str, Any]) -> None:
        self.events(kind, info)
        now = time.time()
        if kind == "phase_start":
            self.phase = {"trial": info["trial"], "phase": info["phase"], "started": now}
            self.step = {}
            self.run.write_progress({**self.phase, "updated": now})
            self.last = now
        elif kind in ("checkpoint", "optim_resume"):  # steps a resume would not redo
            self.phase["checkpoint"] = info["step"]
            self.run.write_progress({**self.phase, **self.step, "updated": now})
        elif kind in ("fit_step", "optim_step") and now - self.last >= PROGRESS_EVERY_S:
            keys = ("step", "loss") if kind == "fit_step" else ("step", "cost", "lr", "dropout")
            self.step = {k: info[k] for k in keys if k in info}
            self.run.write_progress({**self.phase, **self.step, "updated": now})
            self.last = now


@dataclass
class PolicySearch:
    """What a policy optimiser hands back to the policy phase (the policy itself it leaves
    in ``loop.policy``).

    Attributes:
        trace: One entry per evaluation or step (written with ``optim.save_trace``).
        row: The optimiser's fields of the phase's metrics row (``steps``, ``cost``,
            ``stop_reason`` and what else it reports).
        arrays: Further arrays for ``particles.npz`` (PILCO's moments).
        seconds_before: Time spent before the checkpoint a resumed search went on from.
    """

    trace: list[dict[str, Any]]
    row: dict[str, Any]
    arrays: dict[str, torch.Tensor] = field(default_factory=dict)
    seconds_before: float = 0.0


class PolicyOptimiser(Protocol):
    """The policy phase's search, one part of an algorithm: built with the trial loop
    (``optimiser(loop)``), it improves ``loop.policy`` on ``loop.model``."""

    def search(self, trial: int, generator: torch.Generator) -> PolicySearch:
        """Optimise ``loop.policy`` in ``trial``, drawing randomness from ``generator``."""
        ...


class MonteCarloAdam:
    """MC-PILCO's policy search: Adam on the Monte Carlo cost of particle rollouts with
    dropout and the learning-rate schedule (:func:`mcpilco.optimize.optimize_policy`),
    checkpointed so that an interrupted phase goes on where it stopped."""

    def __init__(self, loop: MCPILCO) -> None:
        self.loop = loop

    def search(self, trial: int, generator: torch.Generator) -> PolicySearch:
        loop = self.loop
        oc = trial_optim(loop.cfg.optim, trial - loop.cfg.exploration_trials + 1)
        first = trial == loop.cfg.exploration_trials
        ckpt = checkpoint_file(trial)
        resume = loop.checkpoint(ckpt)
        if resume is not None:
            loop.events("optim_resume", {"trial": trial, "step": len(resume["trace"])})
        pool = loop.particle_pool(oc.particles)
        try:
            res: OptimResult = optimize_policy(
                loop.model,
                loop.policy,
                loop.initial,
                loop.cost_fn,
                loop.cfg.episode_steps,
                oc,
                oc.max_steps_first if first else oc.max_steps,
                generator,
                callback=lambda e: loop.events("optim_step", {"trial": trial, **e}),
                rollout_fn=loop.particle_rollout,
                checkpoint=lambda state: loop.save_checkpoint(trial, ckpt, state),
                checkpoint_every_s=CHECKPOINT_EVERY_S,
                resume=resume,
                particle_cost=None if pool is None else pool.cost,
                success=loop.particle_success(),
            )
        finally:
            if pool is not None:
                pool.close()
        if res.stop_reason.startswith("non-finite"):
            raise OptimisationError(
                f"trial {trial}: policy optimisation: {res.stop_reason} ({res.nan_resamples} "
                f"particle resamples, {res.reinitialisations} re-initialisations); nothing of "
                "this phase was written"
            )
        last = res.trace[-1]["cost"] if res.trace else None
        if res.kept_check is not None and res.kept_check < res.steps:
            last = res.trace[res.kept_check]["cost"]  # the next step's estimate, of that policy
        row = {
            "steps": res.steps,
            "particles": oc.particles,
            "cost": res.restored_cost if res.restored_best is not None else last,
            "stop_reason": res.stop_reason,
            "nan_resamples": res.nan_resamples,
            "reinitialisations": res.reinitialisations,
            "grad_clips": res.grad_clips,
            "restored_best": res.restored_best,
            **({"solved_checks": res.solved_checks} if oc.solved_stop > 0 else {}),
            **({"kept_check": res.kept_check} if oc.keep_best_check > 0 else {}),
            **({"optimism": oc.optimism} if oc.optimism > 0 else {}),
            **({"starts": res.starts, "start": res.start} if res.starts else {}),
            **({} if resume is None else {"resumed_at_step": len(resume["trace"])}),
        }
        before = 0.0 if resume is None else float(resume["seconds"])  # up to the checkpoint
        return PolicySearch(res.trace, row, seconds_before=before)


class Task(Protocol):
    """What the loop learns to do, one part of an algorithm: built with the trial loop once its
    system is (``task(loop)``), it makes the cost, the policy and the exploration controllers;
    :class:`ConfiguredTask` takes the config's, tracking's
    (:class:`mcpilco.algorithms.tracking.ReferenceTracking`) bind them to the system's
    reference trajectory."""

    def cost(self) -> Cost:
        """The cost of a state (and input), as :func:`mcpilco.costs.cost_from_config` makes."""
        ...

    def policy(self) -> torch.nn.Module:
        """A fresh policy, initialised from the run's ``init`` seed."""
        ...

    def exploration(self, trial: int) -> Controller:
        """The exploration controller of ``trial``."""
        ...


class ConfiguredTask:
    """The default task (:class:`Task`): the config's cost, policy (the RBF network or one by
    reference, :func:`mcpilco.policies.make_policy`) and exploration."""

    def __init__(self, loop: MCPILCO) -> None:
        self.loop = loop

    def cost(self) -> Cost:
        lp = self.loop
        return cost_from_config(lp.cfg.cost.name, lp.cfg.cost.params, lp.spec)

    def policy(self, rbf: Callable[..., Any] = RBFPolicy, **extra: Any) -> Any:
        """The configured policy (``rbf``: an RBF variant taking the same arguments plus
        ``extra``), initialised from the run's ``init`` seed."""
        lp = self.loop
        g = torch_generator(phase_seed(lp.cfg.seed, 0, "init"), lp.device)
        policy = make_policy(
            lp.cfg.policy, lp.spec, lp.system.input_dim, lp.system.u_max, g, lp.dtype,
            rbf=rbf, **extra,
        )  # fmt: skip
        return policy.to(lp.device)

    def exploration(self, trial: int) -> Controller:
        """``cfg.exploration``, seeded by the trial's ``init`` seed."""
        lp = self.loop
        rng = np.random.default_rng(phase_seed(lp.cfg.seed, trial, "init"))
        sys, cfg = lp.system, lp.cfg
        return make_exploration(cfg.exploration, sys.u_max, sys.dt, rng, cfg.exploration_params)


class EpisodeSource(Protocol):
    """Where the trials' data come from, one part of an algorithm: built with the trial loop
    (``episodes(loop)``); :class:`Simulated` runs the config's system, a rig serves them
    through a run's inbox (:class:`mcpilco.serve.Rig`)."""

    def episode(self, trial: int, phase: str, act: Callable[[np.ndarray, int], np.ndarray]) -> None:
        """One episode of the controller ``act(x, t)`` as ``trial``'s ``phase`` (``explore`` or
        ``execute``): its ``data.npz`` written, then the phase finished (``loop.finish``)."""
        ...


class Simulated:
    """The default episode source (:class:`EpisodeSource`): the config's system, simulated or
    behind its measurement model; ``data.npz`` keeps the measured and the true states."""

    def __init__(self, loop: MCPILCO) -> None:
        self.loop = loop

    def episode(self, trial: int, phase: str, act: Callable[[np.ndarray, int], np.ndarray]) -> None:
        lp = self.loop
        t0 = lp.begin(trial, phase)
        rng = np.random.default_rng(phase_seed(lp.cfg.seed, trial, phase))
        x0 = lp.initial.sample_np(rng)
        steps = lp.cfg.episode_steps
        sys = lp.system
        states = np.full((steps + 1, lp.spec.dim), np.nan)
        true = np.full((steps + 1, lp.spec.dim), np.nan)
        inputs = np.full((steps, sys.input_dim), np.nan)
        states[0] = sys.reset(x0, rng)
        true[0] = sys.state
        bad_step = None
        for t in range(steps):
            u = np.clip(
                np.asarray(act(states[t], t), dtype=float).reshape(-1), -sys.u_max, sys.u_max
            )
            inputs[t] = u
            states[t + 1] = sys.step(u, rng)
            true[t + 1] = sys.state
            if not np.isfinite(states[t + 1]).all():
                bad_step = t + 1
                break
        traj = Trajectory(
            states=states, true_states=true, inputs=inputs, times=np.arange(steps + 1) * sys.dt
        )
        rel = data_file(trial)
        lp.run_dir.write_npz(rel, **traj.to_dict())
        if bad_step is None:
            bad = np.argwhere(~np.isfinite(states))
            bad_step = int(bad[0, 0]) if bad.size else None
        if bad_step is not None:
            raise MeasurementError(
                f"trial {trial}: measured state is not finite at time step {bad_step}; "
                f"the trial's data are kept in {lp.run_dir.path / rel}"
            )
        cost, ok = lp.score(true, inputs)
        lp.finish(
            {
                "trial": trial,
                "phase": phase,
                "seconds": time.perf_counter() - t0,
                "cost": cost,
                "success": ok,
            }
        )


class MeasurementChain(Protocol):
    """What lies between the system and the model and policy, one part of an algorithm: built
    with the trial loop (``chain(loop)``), it turns a trial's measured data into the model's
    and simulates, in every particle, what the policy sees."""

    def process(
        self, trial: int, states: np.ndarray, inputs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The model's (states, inputs) of one trial's measured ``states [T+1, dx]`` and
        ``inputs [T, du]``."""
        ...

    rollout: RolloutFn
    """The particle rollout (:data:`mcpilco.rollout.RolloutFn`)."""

    def pool_options(self) -> dict[str, Any] | None:
        """Extra arguments of :class:`mcpilco.parallel.ParticlePool` that make its rollout
        this chain's, or None when it cannot be split over processes."""
        ...


class DirectMeasurement:
    """The default chain (:class:`MeasurementChain`): the model learns from the measured
    states as they are and the policy sees the particle's state
    (:func:`mcpilco.rollout.rollout`, with ``optim.kernel``)."""

    def __init__(self, loop: MCPILCO) -> None:
        self.loop = loop
        self.rollout = functools.partial(rollout, kernel=loop.cfg.optim.kernel)

    def process(
        self, trial: int, states: np.ndarray, inputs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        return states, inputs

    def pool_options(self) -> dict[str, Any] | None:
        return {}


class MCPILCO:
    """The trial loop bound to a run directory: MC-PILCO with its default parts, and every
    algorithm composed from it (PILCO and Black-DROPS are this loop with another ``optimiser``).

    Args:
        cfg: The validated experiment config.
        run: Its run directory (created or opened by the caller).
        events: Optional observer ``events(kind, info)``; kinds are ``phase_start``,
            ``fit_step``, ``optim_step``, ``checkpoint`` (a policy optimisation's state written,
            ``step``: steps it holds), ``optim_resume`` (an optimisation continued from its
            checkpoint at ``step``) and ``phase_end``. The CLI draws progress bars from them.
        optimiser: The policy phase's search, built with the loop (:class:`PolicyOptimiser`;
            default :class:`MonteCarloAdam`).
        episodes: The source of the trials' data, built with the loop
            (:class:`EpisodeSource`; default :class:`Simulated`).
        chain: What lies between the system and the model and policy, built with the loop
            (:class:`MeasurementChain`; default :class:`DirectMeasurement`; MC-PILCO4PMS's is
            :class:`mcpilco.algorithms.pms.FilteredMeasurement`).
        task: The cost, policy and exploration, built with the loop once its system is
            (:class:`Task`; default :class:`ConfiguredTask`; tracking's is
            :class:`mcpilco.algorithms.tracking.ReferenceTracking`).
    """

    def __init__(
        self,
        cfg: ExperimentConfig,
        run: RunDir,
        events: Events | None = None,
        optimiser: Callable[[MCPILCO], PolicyOptimiser] = MonteCarloAdam,
        episodes: Callable[[MCPILCO], EpisodeSource] = Simulated,
        chain: Callable[[MCPILCO], MeasurementChain] = DirectMeasurement,
        task: Callable[[MCPILCO], Task] = ConfiguredTask,
    ) -> None:
        self.cfg = cfg
        self.run_dir = run
        self.events = with_faults(_Progress(run, events or (lambda kind, info: None)))
        self.device = torch.device(cfg.device)
        self.dtype = _dtype(cfg.dtype)
        sc = cfg.system
        self.system: System = system_from_config(sc)
        # Partial measurements: reset/step then return the online estimate the policy acts on.
        self.system = measured_system(self.system, cfg.measurement)
        self.spec = self.system.spec
        self.initial = InitialDistribution.from_config(cfg.initial, self.spec.dim)
        self.task = task(self)
        self.cost_fn = self.task.cost()
        # Keyword arguments of the criterion named like system parameters follow the config.
        self.success = success_fn(
            cfg.success, getattr(self.system, "params", None), cfg.success_params, self.spec
        )
        self._check_cost_and_success()
        self.model = self._new_model()
        self.policy = self.task.policy()
        self.chain = chain(self)
        self.optimiser = optimiser(self)
        self.episodes = episodes(self)

    def _check_cost_and_success(self) -> None:
        """Evaluate the cost and the success criterion once on a zero trajectory of the
        configured length, so that bad parameters are refused before any work starts."""
        zeros = np.zeros((self.cfg.episode_steps + 1, self.spec.dim))
        x = torch.tensor(zeros, dtype=torch.float64)[:, None, :].requires_grad_(True)
        u = torch.zeros(
            (self.cfg.episode_steps, 1, self.system.input_dim), dtype=torch.float64
        ).requires_grad_(True)
        try:
            c = trajectory_costs(self.cost_fn, x, u)
            ok = tuple(c.shape) == (zeros.shape[0], 1) and bool(torch.isfinite(c).all())
            if ok and c.requires_grad:
                grads = torch.autograd.grad(c.sum(), (x, u), allow_unused=True)
                ok = all(g is None or bool(torch.isfinite(g).all()) for g in grads)
        except (TypeError, ValueError, RuntimeError, IndexError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ConfigError(f"cost.params: cost {self.cfg.cost.name!r} fails: {msg}") from None
        if not ok:
            raise ConfigError(
                f"cost.params: cost {self.cfg.cost.name!r} or its gradient is not finite (or "
                f"the shape {tuple(c.shape)} is wrong) on a zero state"
            )
        if self.success is not None:
            try:
                self.success(zeros, self.system.dt)
            except ValueError as e:
                raise ConfigError(
                    f"episode_steps: {self.cfg.episode_steps} steps do not suit success "
                    f"criterion {self.cfg.success!r}: {e}"
                ) from None

    # -- construction ---------------------------------------------------------------------
    def _new_model(self) -> DynamicsModel:
        m = self.cfg.model
        return MODELS[m.kind](
            self.spec,
            self.system.input_dim,
            self.system.dt,
            make_kernel_factory(
                m.kernel,
                m.poly_degree,
                model_feature_map(m.kernel, m.features, self.spec, self.system.input_dim),
            ),
            m,
            dtype=self.dtype,
            device=self.device,
        )

    # -- trials ---------------------------------------------------------------------------
    @property
    def learning_trials(self) -> range:
        e = self.cfg.exploration_trials
        return range(e, e + self.cfg.trials)

    def run(self) -> list[dict[str, Any]]:
        """Run (or resume) every phase not yet finished; returns all metrics rows.

        Raises:
            RunInUseError: another process is writing the same run directory.
        """
        with self.run_dir.lock():
            return self._run()

    def memory_estimate(self) -> int:
        """A lower bound (bytes) of the memory one policy optimisation step needs: the
        autograd graph keeps, for every particle and time step, the state, the input and the
        GP prediction of each output against at least one episode of kept data points."""
        oc = self.cfg.optim
        steps, particles = self.cfg.episode_steps, max(oc.particles, oc.early_particles)
        width = self.spec.dim + self.system.input_dim
        points = steps  # the data of one episode: the least the first model keeps
        per_step = particles * (4 * width + 2 * points * self.spec.dim)
        return 8 * steps * per_step

    def check_memory(self) -> None:
        """Refuse, before any work, sizes whose :meth:`memory_estimate` exceeds the memory
        available (CPU: ``MemAvailable`` of ``/proc/meminfo``; elsewhere not checked).

        Raises:
            ConfigError: naming ``optim.particles`` and ``episode_steps`` and both sizes.
        """
        need = self.memory_estimate()
        have = available_memory() if self.cfg.device == "cpu" else None
        if have is not None and need > have:
            raise ConfigError(
                f"optim.particles = {self.cfg.optim.particles} and episode_steps = "
                f"{self.cfg.episode_steps}: the particle rollouts need at least "
                f"{need / 2**30:.1f} GiB, {have / 2**30:.1f} GiB of memory are available; "
                "lower optim.particles or episode_steps"
            )

    def _out_of_memory(self, trial: int, phase: str) -> RunFailure:
        return RunFailure(
            f"trial {trial}: out of memory in the {phase} phase (optim.particles = "
            f"{self.cfg.optim.particles}, episode_steps = {self.cfg.episode_steps}, at least "
            f"{self.memory_estimate() / 2**30:.2f} GiB estimated); lower them with "
            "--set and resume in a new run"
        )

    def _run(self) -> list[dict[str, Any]]:
        self.check_memory()
        try:
            return self._run_phases()
        except (MemoryError, torch.OutOfMemoryError) as e:
            trial, phase = getattr(self, "_current", (-1, "?"))
            raise self._out_of_memory(trial, phase) from e

    def _run_phases(self) -> list[dict[str, Any]]:
        torch.set_num_threads(self.cfg.threads)
        for p in self.run_dir.remove_temporaries():
            log.info("removed %s, left by an interrupted write", p)
        if self.run_dir.complete_creation():
            log.info("recorded the checksum of config.toml (creation was interrupted)")
        done = self.run_dir.finished()
        for trial in range(self.cfg.exploration_trials):
            if (trial, "explore") not in done:
                self._current = (trial, "explore")
                self._explore(trial)
        for trial in self.learning_trials:
            self._current = (trial, "model")
            if (trial, "model") in done:
                self.load_model(trial)
            else:
                self._fit_model(trial)
            self._current = (trial, "policy")
            if (trial, "policy") in done:
                self.run_dir.remove(checkpoint_file(trial))  # left by a crash
                self.load_policy(trial)
            else:
                self._optimise(trial)
            if (trial, "execute") not in done:
                self._current = (trial, "execute")
                self._execute(trial)
        self.run_dir.clear_progress()
        return self.run_dir.metrics()

    def _write_policy_files(
        self, trial: int, trace: list[dict[str, Any]], **particles: torch.Tensor
    ) -> None:
        """The files of a finished policy phase but its metrics line: the saved particles
        (``particles.npz``, float32: what the plots and reports need), the trace (only with
        ``optim.save_trace``) and ``policy.pt``."""
        arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in particles.items()}
        self.run_dir.write_npz(particles_file(trial), **arrays)
        if self.cfg.optim.save_trace:
            self.run_dir.write_jsonl(trace_file(trial), trace)
        self.run_dir.write_torch(policy_file(trial), self.policy.state_dict())

    def begin(self, trial: int, phase: str) -> float:
        """Announce the start of ``trial``'s ``phase``; returns its start time."""
        self.events("phase_start", {"trial": trial, "phase": phase})
        log.info("trial %d: %s", trial, phase)
        return time.perf_counter()

    def finish(self, row: dict[str, Any]) -> None:
        """Record the finished phase's metrics row (with host and code version)."""
        row = {**row, "host": host_description(), "code": code_version()}
        self.run_dir.finish_phase(row)
        self.events("phase_end", row)

    def trajectories(self, upto: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The model's (states, inputs) of trials ``0 .. upto-1``: the measured data, checked,
        as the measurement chain hands them to the model (:meth:`MeasurementChain.process`)."""
        out = []
        for k in range(upto):
            rel = data_file(k)
            d = self.run_dir.read_npz(rel)
            check_trial_data(self.run_dir.path / rel, d, self.spec.dim, self.system.input_dim)
            out.append(self.chain.process(k, d["states"], d["inputs"]))
        return out

    def episode(self, trial: int, phase: str, act: Callable[[np.ndarray, int], np.ndarray]):
        """Trial ``trial``'s ``phase`` (``explore`` or ``execute``): one episode of the
        controller ``act(x, t)`` from the episode source, its data written and the phase
        finished."""
        self.episodes.episode(trial, phase, act)

    def score(
        self, true_states: np.ndarray, inputs: np.ndarray | None = None
    ) -> tuple[float, bool | None]:
        """Real cumulative cost (:meth:`real_cost`) and success flag (None without a criterion)
        of a noiseless trajectory ``[T+1, dx]`` and its applied inputs ``[T, du]``."""
        cost = self.real_cost(true_states, inputs)
        ok = bool(self.success(true_states, self.system.dt)) if self.success else None
        return cost, ok

    def real_cost(self, states: np.ndarray, inputs: np.ndarray | None = None) -> float:
        """Cumulative cost of a trajectory ``[T+1, dx]`` with its applied inputs ``[T, du]``
        (needed by a cost with an input term)."""
        with torch.no_grad():
            c = trajectory_costs(
                self.cost_fn,
                torch.as_tensor(states, dtype=torch.float64)[:, None, :],
                None if inputs is None else torch.as_tensor(inputs, dtype=torch.float64)[:, None],
            )
        return float(c.sum())

    def _explore(self, trial: int) -> None:
        self.episode(trial, "explore", self.task.exploration(trial))

    def _fit_model(self, trial: int) -> None:
        t0 = self.begin(trial, "model")
        if trial > self.cfg.exploration_trials:
            # Warm start from the previous trial's hyper-parameters, as an uninterrupted run does.
            self.load_model(trial - 1)
        data = self.trajectories(trial)
        with counting() as recovered:
            trace = self._fit_or_restart(trial, data)
        self.run_dir.write_torch(model_file(trial), self.model.state_dict())
        self.finish(
            {
                "trial": trial,
                "phase": "model",
                "seconds": time.perf_counter() - t0,
                "transitions": int(sum(len(u) for _, u in data)),
                "kept_points": self.model.num_points,
                "fit_points": self.model.fit_points,
                "loss": trace[-1] if trace else None,
                "jitter_retries": recovered["jitter_retries"],
                "fit_restarts": recovered["fit_restarts"],
                **({} if self.model.rounding is None else {"rounding": self.model.rounding}),
            }
        )

    def _fit_or_restart(self, trial: int, data: list[tuple[np.ndarray, np.ndarray]]) -> list[float]:
        """Fit the model; a warm-started fit that fails numerically is redone once from the
        initial hyper-parameters (counted as ``fit_restarts``)."""

        def callback(i: int, loss: float) -> None:
            self.events("fit_step", {"trial": trial, "step": i, "loss": loss})

        warm = self.model.gp is not None
        try:
            return self.model.fit(data, callback=callback)
        except GPNumericalError as e:
            if not warm:
                raise ModelFitError(f"trial {trial}: GP model fit failed: {e}") from e
            log.warning("trial %d: warm-started model fit failed (%s); restarting cold", trial, e)
        note("fit_restarts")
        self.model = self._new_model()
        try:
            return self.model.fit(data, callback=callback)
        except GPNumericalError as e:
            raise ModelFitError(
                f"trial {trial}: GP model fit failed, also from the initial hyper-parameters: {e}"
            ) from e

    def _load_state(self, rel: str, target: Any, what: str) -> None:
        """``target.load_state_dict`` from the run file ``rel``; a file that does not fit is
        a ValueError naming it."""
        state = self.run_dir.read_torch(rel)
        try:
            target.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            where = self.run_dir.path / rel
            raise ValueError(f"{where}: not a {what} of this run ({msg})") from None

    def save_checkpoint(self, trial: int, rel: str, state: dict[str, Any]) -> None:
        self.run_dir.write_torch(rel, state)
        self.events("checkpoint", {"trial": trial, "step": len(state["trace"])})

    def checkpoint(self, rel: str) -> dict[str, Any] | None:
        """The checkpoint of an interrupted policy optimisation, or None (none, or damaged:
        the phase then starts over, with the same result)."""
        if not (self.run_dir.path / rel).is_file():
            return None
        try:
            state = self.run_dir.read_torch(rel)
        except ValueError as e:
            log.warning("%s; starting the policy optimisation over", e)
            return None
        log.info("resuming the policy optimisation at step %d (%s)", len(state["trace"]), rel)
        return state

    def load_model(self, trial: int) -> None:
        self._load_state(model_file(trial), self.model, "model")

    def load_policy(self, trial: int) -> None:
        self._load_state(policy_file(trial), self.policy, "policy")

    @property
    def particle_rollout(self) -> RolloutFn:
        """The particle rollout of policy optimisation: the measurement chain's
        (:attr:`MeasurementChain.rollout`)."""
        return self.chain.rollout

    def particle_pool(self, particles: int | None = None) -> Any:
        """The processes of ``cfg.processes > 1`` (:class:`mcpilco.parallel.ParticlePool`),
        forked now with the fitted model, splitting ``particles`` (default
        ``cfg.optim.particles``), or None for one process."""
        if self.cfg.processes <= 1:
            return None
        options = self.chain.pool_options()
        if options is None:
            raise ConfigError(
                f"processes: algorithm {self.cfg.algorithm!r} rolls particles out its own way; "
                "it runs on one process (processes = 1)"
            )
        from mcpilco.parallel import ParticlePool

        return ParticlePool(
            self.cfg.processes,
            self.model,
            self.policy,
            self.initial,
            self.cost_fn,
            self.cfg.episode_steps,
            particles or self.cfg.optim.particles,
            kernel=self.cfg.optim.kernel,
            **options,
        )

    def particle_success(self) -> Callable[[np.ndarray], bool] | None:
        """The success criterion on one particle's predicted states (``optim.solved_stop``),
        or None without a criterion."""
        if self.success is None:
            return None
        crit, dt = self.success, self.system.dt
        return lambda states: bool(crit(states, dt))

    def _predicted(self, states: torch.Tensor, inputs: torch.Tensor) -> dict[str, float]:
        """What the model predicts for the policy on the saved particles ``states [T+1, M, dx]``
        and ``inputs [T, M, du]`` (rolled out without dropout): ``predicted_cost``, their mean
        cumulative cost (the real cost's counterpart), and with a success criterion
        ``predicted_success``, the fraction of them that meets it."""
        with torch.no_grad():
            out = {"predicted_cost": float(expected_cost(states, self.cost_fn, inputs))}
        crit = self.particle_success()
        if crit is not None:
            x = states.detach().cpu().double().numpy()
            out["predicted_success"] = success_fraction(x, crit)
        return out

    def _optimise(self, trial: int) -> None:
        """The policy phase: the optimiser searches from the previous trial's policy (a fresh
        one in the first trial); the particles saved and the metrics row are the same for
        every optimiser."""
        t0 = self.begin(trial, "policy")
        if trial != self.cfg.exploration_trials:
            self.load_policy(trial - 1)
        g = torch_generator(phase_seed(self.cfg.seed, trial, "policy"), self.device)
        found = self.optimiser.search(trial, g)
        with torch.no_grad():
            x0 = self.initial.sample(
                self.cfg.optim.particles_saved, g, dtype=self.dtype, device=self.device
            )
            states, inputs = self.particle_rollout(
                self.model, self.policy, x0, self.cfg.episode_steps, g
            )
        self._write_policy_files(trial, found.trace, states=states, inputs=inputs, **found.arrays)
        self.finish(
            {
                "trial": trial,
                "phase": "policy",
                "seconds": found.seconds_before + time.perf_counter() - t0,
                **found.row,
                "beyond_bound": self.model.beyond_bounds(states, inputs),
                **self._predicted(states, inputs),
            }
        )
        self.run_dir.remove(checkpoint_file(trial))

    def _execute(self, trial: int) -> None:
        self.policy.eval()
        self.episode(trial, "execute", controller(self.policy))
