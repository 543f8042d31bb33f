"""One policy-optimisation step on several processes: the particles split over forked workers.

The particles of a Monte Carlo step are independent given the policy, so their rollouts can be
computed apart and the cost ``J`` and its gradient summed. :class:`ParticlePool` forks
``processes - 1`` workers (``os.fork``, one torch thread each) that hold a copy of the fitted
model; for every step the main process

1. draws all the step's random numbers exactly as the single-process loop does (the initial
   particles, then the model noise and the dropout masks, :func:`mcpilco.rollout.draw_noise`)
   and writes them, with the policy's current parameters, into memory shared with the workers;
2. rolls out its own slice of the particles while each worker rolls out another slice and
   computes the gradient of that slice's share of ``J``;
3. sums the costs and gradients, which :func:`mcpilco.optimize.optimize_policy` then uses for
   its one Adam step.

The optimisation is therefore the single-process one up to floating-point rounding (the sum
over particles is taken in another order), checkpoints and resumes included. A worker that
dies or fails is reported in the main process as a :class:`WorkerError`; workers end with the
main process (``PR_SET_PDEATHSIG`` on Linux, and a check of the parent's pid every second).

The rollout split is :func:`mcpilco.rollout.rollout` (algorithms ``mcpilco`` and
``mcpilco-tracking``) or, given a measurement model, MC-PILCO4PMS's
:func:`mcpilco.rollout.pms_rollout` (``mcpilco4pms``), on the CPU (``processes`` in the
config, ``--processes`` on the command line; :mod:`mcpilco.config` refuses the others).
"""

from __future__ import annotations

import ctypes
import itertools
import logging
import math
import mmap
import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from mcpilco.costs import trajectory_costs
from mcpilco.distributions import InitialDistribution
from mcpilco.errors import WorkerError
from mcpilco.measurement import MeasurementModel
from mcpilco.models.dynamics import DynamicsModel
from mcpilco.rollout import draw_noise, pms_noise, pms_rollout, rollout

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1
"""``prctl`` option: the signal a process receives when its parent thread ends (Linux)."""


def slices(particles: int, processes: int) -> list[tuple[int, int]]:
    """``processes`` contiguous ``(start, stop)`` ranges covering ``range(particles)``, sizes
    differing by at most one."""
    cut = [round(k * particles / processes) for k in range(processes + 1)]
    return list(itertools.pairwise(cut))


def _shared(shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """A zeroed tensor in anonymous shared memory (``MAP_SHARED``): after a fork, parent and
    child see the same numbers."""
    n = math.prod(shape)
    size = torch.empty((), dtype=dtype).element_size()
    buf = mmap.mmap(-1, max(n * size, 1))
    if n == 0:
        return torch.empty(shape, dtype=dtype)
    return torch.frombuffer(buf, dtype=dtype, count=n).view(shape)


def _die_with_parent(parent: int) -> None:
    """End this (forked) process when ``parent`` ends: ask the kernel for SIGKILL then (Linux),
    and exit now if the parent is already gone."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the pid check of the worker loop remains
        pass
    if os.getppid() != parent:
        os._exit(1)


class _Worker:
    """A forked worker process: ``os.fork`` rather than ``multiprocessing.Process``, so that a
    pool also works inside a daemonic process (a seed of ``mcpilco sweep --workers``)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.exitcode: int | None = None

    def is_alive(self) -> bool:
        if self.exitcode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:
                self.exitcode = -1
                return False
            if pid:
                self.exitcode = os.waitstatus_to_exitcode(status)
        return self.exitcode is None

    def join(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while self.is_alive() and time.monotonic() < end:
            time.sleep(0.01)

    def signal(self, sig: int) -> None:
        if self.is_alive():
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass


class _Summed(torch.autograd.Function):
    """``J`` as a node of the policy's parameters whose backward gives the summed gradients
    computed by the processes (so the optimisation loop calls ``J.backward()`` as usual)."""

    @staticmethod
    def forward(ctx, value, grads, *params):  # type: ignore[override]
        ctx.grads = grads
        return value.clone()

    @staticmethod
    def backward(ctx, g):  # type: ignore[override]
        return (None, None, *[g * gi for gi in ctx.grads])


class ParticlePool:
    """``processes`` processes computing one optimisation step's cost and gradient together.

    Create it after the model is fitted (the workers are forked with a copy of it) and close it
    (or use it as a context manager) when the optimisation ends; pass :meth:`cost` to
    :func:`mcpilco.optimize.optimize_policy` as ``particle_cost``.

    Args:
        processes: Processes in all, the calling one included (at least 1, at most
            ``particles``).
        model: The fitted dynamics model (not changed while the pool lives).
        policy: The policy being optimised; its parameters are sent at every step.
        initial: p(x0) of the particles.
        cost_fn: ``[T+1, M, dx] -> [T+1, M]`` (with the inputs when it takes them, see
            :func:`mcpilco.costs.trajectory_costs`).
        horizon: Steps per rollout T.
        particles: Particles per step M.
        timeout_s: Seconds a step may wait for a worker before :class:`WorkerError`.
        measurement: Roll out with the online measurement chain of MC-PILCO4PMS
            (:func:`mcpilco.rollout.pms_rollout` with this measurement model) instead
            of :func:`mcpilco.rollout.rollout`.
        kernel: ``kernel`` of :func:`mcpilco.rollout.rollout` (``optim.kernel``).

    Raises:
        ValueError: for fewer than 1 or more than ``particles`` processes, or a policy or
            model that is not on the CPU.
    """

    def __init__(
        self,
        processes: int,
        model: DynamicsModel,
        policy: torch.nn.Module,
        initial: InitialDistribution,
        cost_fn: Callable[..., Tensor],
        horizon: int,
        particles: int,
        timeout_s: float = 3600.0,
        measurement: MeasurementModel | None = None,
        kernel: str = "auto",
    ) -> None:
        if not 1 <= processes <= particles:
            raise ValueError(
                f"processes: {processes} processes for {particles} particles; must be between "
                "1 and the number of particles"
            )
        params = list(policy.parameters())
        if any(p.device.type != "cpu" for p in params) or model.device.type != "cpu":
            raise ValueError("processes: more than one process needs device 'cpu'")
        self.processes, self.model, self.policy = processes, model, policy
        self.initial, self.cost_fn = initial, cost_fn
        self.horizon, self.particles, self.timeout_s = horizon, particles, timeout_s
        self.measurement = measurement
        self.kernel = kernel
        self.dtype = params[0].dtype
        self.bounds = slices(particles, processes)
        self.sizes = [p.numel() for p in params]
        n = sum(self.sizes)
        t, m = horizon, particles
        self.params = _shared((n,), self.dtype)
        self.x0 = _shared((m, initial.dim), self.dtype)
        self.eps = _shared((t, m, model.num_outputs), self.dtype)
        nm = 0 if measurement is None else len(measurement.measured)
        self.meas = _shared((t + 1, m, nm), self.dtype) if measurement is not None else None
        nb = getattr(policy, "num_basis", None)
        self.keep = _shared((t, m, nb), torch.uint8) if nb else None
        self.grads = _shared((processes, n), self.dtype)
        self.costs = _shared((processes,), self.dtype)
        self.cpu_s = _shared((processes,), torch.float64)
        """CPU seconds of each worker's last step (index 0 unused), for benchmarks."""
        self._dummy = torch.Generator()  # rollout's generator argument, unused with noise=
        self.workers: list[tuple[_Worker, Any]] = []
        self._fork_workers()
        log.debug("particle pool: %d processes, slices %s", processes, self.bounds)

    def _fork_workers(self) -> None:
        """Fork workers 1 .. ``processes - 1``, each appended to :attr:`workers` with the main
        side of its pipe; if any start fails, close the pool (ending those already forked) and
        re-raise."""
        me = os.getpid()
        try:
            for k in range(1, self.processes):
                here, there = mp.Pipe()
                pid = os.fork()
                if pid == 0:  # the worker: serve, then leave without the parent's clean-up
                    code = 1
                    try:
                        here.close()
                        for _, conn in self.workers:
                            conn.close()
                        self._serve(k, there, me)
                        code = 0
                    finally:
                        os._exit(code)
                there.close()
                self.workers.append((_Worker(pid), here))
        except BaseException:
            self.close()
            raise

    # -- both sides ------------------------------------------------------------------------
    def _slice(self, k: int, scale: float | None) -> Tensor:
        """``J``'s share of slice ``k`` (its particles' summed cost over ``M``), differentiable
        in the policy's parameters, from the shared random numbers."""
        a, b = self.bounds[k]
        x0 = self.x0[a:b].clone()
        eps = self.eps[:, a:b].contiguous()
        masks = None
        if scale is not None:
            assert self.keep is not None
            masks = (self.keep[:, a:b].contiguous().view(torch.bool), scale)
        if self.measurement is None:
            states, inputs = rollout(
                self.model, self.policy, x0, self.horizon, self._dummy, noise=(eps, masks),
                kernel=self.kernel,
            )  # fmt: skip
        else:
            assert self.meas is not None
            noise = (self.meas[:, a:b].contiguous(), (eps, masks))
            states, inputs = pms_rollout(
                self.model, self.policy, x0, self.horizon, self._dummy, self.measurement,
                noise=noise, kernel=self.kernel,
            )  # fmt: skip
        return trajectory_costs(self.cost_fn, states, inputs).sum() / self.particles

    # -- worker side -----------------------------------------------------------------------
    def _serve(self, k: int, conn: Any, parent: int) -> None:
        _die_with_parent(parent)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C
        torch.set_num_threads(1)
        self.policy.train()
        params = list(self.policy.parameters())
        while True:
            if not conn.poll(1.0):
                if os.getppid() != parent:
                    os._exit(1)
                continue
            try:
                msg = conn.recv()
            except EOFError:
                break
            if msg == "stop":
                break
            c0 = time.process_time()
            try:
                with torch.no_grad():
                    for p, v in zip(params, self.params.split(self.sizes)):
                        p.copy_(v.view_as(p))
                j = self._slice(k, msg[1])
                gs = torch.autograd.grad(j, params, allow_unused=True)
                self.costs[k] = j.detach()
                flat = self.grads[k]
                for g, v, p in zip(gs, flat.split(self.sizes), params):
                    v.copy_((torch.zeros_like(p) if g is None else g).reshape(-1))
                self.cpu_s[k] = time.process_time() - c0
                conn.send(("ok", ""))
            except Exception:
                conn.send(("error", traceback.format_exc()))
        conn.close()

    # -- main side -------------------------------------------------------------------------
    def cost(self, generator: torch.Generator, dropout: float) -> Tensor:
        """The Monte Carlo cost ``J`` of one step (0-dim, differentiable in the policy's
        parameters: its backward gives the gradient summed over the processes), drawing from
        ``generator`` what :func:`mcpilco.optimize.optimize_policy` draws for one step.

        Raises:
            WorkerError: a worker died, failed or did not answer within ``timeout_s``.
        """
        m = self.particles
        params = list(self.policy.parameters())
        x0 = self.initial.sample(m, generator, dtype=self.dtype)
        if self.measurement is not None:  # pms_rollout draws the measurement noise first
            meas, (eps, masks) = pms_noise(
                self.model, self.policy, self.measurement, m, self.horizon, generator, dropout,
                True, x0,
            )  # fmt: skip
            assert self.meas is not None
            self.meas.copy_(meas)
        else:
            eps, masks = draw_noise(
                self.model, self.policy, m, self.horizon, generator, dropout, True, x0
            )
        assert eps is not None
        self.x0.copy_(x0)
        self.eps.copy_(eps)
        scale = None
        if masks is not None:
            assert self.keep is not None
            self.keep.copy_(masks[0].view(torch.uint8))
            scale = masks[1]
        with torch.no_grad():
            torch.cat([p.detach().reshape(-1) for p in params], out=self.params)
        for k, (proc, conn) in enumerate(self.workers, 1):
            try:
                conn.send(("step", scale))
            except (BrokenPipeError, ConnectionResetError, OSError):
                raise self._dead(k, proc) from None
        j0 = self._slice(0, scale)
        g0 = torch.autograd.grad(j0, params, allow_unused=True)
        self._collect()
        total = j0.detach() + self.costs[1:].sum()
        rest = self.grads[1:].sum(0).split(self.sizes)
        grads = [
            (torch.zeros_like(p) if g is None else g) + v.view_as(p)
            for g, v, p in zip(g0, rest, params)
        ]
        return _Summed.apply(total, grads, *params)

    def _dead(self, k: int, proc: _Worker) -> WorkerError:
        proc.join(0.5)
        return WorkerError(
            f"processes: worker process {k} of {self.processes} (pid {proc.pid}) died with "
            f"exit code {proc.exitcode} during a policy optimisation step"
        )

    def _collect(self) -> None:
        start = time.monotonic()
        for k, (proc, conn) in enumerate(self.workers, 1):
            while not conn.poll(0.05):
                if not proc.is_alive():
                    raise self._dead(k, proc)
                if time.monotonic() - start > self.timeout_s:
                    raise WorkerError(
                        f"processes: worker process {k} of {self.processes} (pid {proc.pid}) "
                        f"did not answer within {self.timeout_s:g} s"
                    )
            try:
                status, info = conn.recv()
            except (EOFError, OSError):
                raise self._dead(k, proc) from None
            if status != "ok":
                last = info.strip().splitlines()[-1] if info.strip() else "unknown error"
                log.error("worker process %d failed:\n%s", k, info)
                raise WorkerError(f"processes: worker process {k} failed: {last}")

    def close(self) -> None:
        """Stop the workers (asked to, then terminated after a second)."""
        for _, conn in self.workers:
            try:
                conn.send("stop")
            except (BrokenPipeError, ConnectionResetError, OSError):
                pass
        for proc, conn in self.workers:
            proc.join(1.0)
            if proc.is_alive():
                proc.signal(signal.SIGTERM)
                proc.join(1.0)
            if proc.is_alive():
                proc.signal(signal.SIGKILL)
                proc.join(5.0)
            conn.close()
        self.workers = []

    def __enter__(self) -> ParticlePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
