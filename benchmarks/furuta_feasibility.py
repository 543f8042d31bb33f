"""Can the Furuta pendulum be swung up and held within the preset's horizon and voltage limit?

    python benchmarks/furuta_feasibility.py                 # dt 0.025 and 0.05, about 10 s
    python benchmarks/furuta_feasibility.py --dt 0.05 --horizon 4

A hand-made controller on the true plant (no learning): a bang-bang energy pump
``u = -U sign(dalpha cos alpha) - k_theta theta - k_dtheta dtheta`` (``U`` 0.6, 0.8 or 1 times
the voltage limit; the arm terms keep the arm from winding up) until the pendulum is within
``catch`` rad of upright, then a discrete LQR on the linearisation about upright. A small grid
over ``U``, ``k_theta``, ``k_dtheta`` and ``catch``; for each sampling time it prints how many
settings end balanced (the ``furuta`` success criterion on the noiseless state) and the fastest
ones: the time from which the pendulum stays within 0.1 rad of upright, the largest arm angle,
arm speed and pendulum speed on the way.
This is what the preset's horizon, cost and policy ranges were checked against.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import scipy.linalg
import torch

from mcpilco.systems.furuta import Furuta, furuta_success


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to ``[-pi, pi)``."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def lqr_gain(plant: Furuta) -> np.ndarray:
    """``[1, 4]`` discrete LQR gain about upright from a finite-difference linearisation."""
    up, u0, eps = np.array([0.0, np.pi, 0.0, 0.0]), np.zeros(1), 1e-6
    f = plant.transition
    a = np.stack([(f(up + eps * e, u0) - f(up - eps * e, u0)) / (2 * eps) for e in np.eye(4)], 1)
    b = ((f(up, u0 + eps) - f(up, u0 - eps)) / (2 * eps))[:, None]
    q, r = np.diag([2.0, 20.0, 0.05, 0.05]), np.array([[0.05]])
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


class HandController(torch.nn.Module):
    """The pump-then-LQR controller of one ``setting = (U, k_theta, k_dtheta, catch)`` on
    states ``[M, 4]`` (torch, so that it also runs as a particle policy through a GP model)."""

    def __init__(self, setting: tuple, gain: np.ndarray, u_max: float) -> None:
        super().__init__()
        self.setting, self.u_max = setting, u_max
        self.gain = torch.as_tensor(gain, dtype=torch.float64)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u_pump, k_th, k_dth, catch = self.setting
        dev_alpha = torch.remainder(x[:, 1], 2 * np.pi) - np.pi
        dev = torch.stack([x[:, 0], dev_alpha, x[:, 2], x[:, 3]], 1)
        lqr = -(dev @ self.gain.to(x).T)
        sign = torch.sign(x[:, 3] * torch.cos(x[:, 1]))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        pump = (-u_pump * sign - k_th * x[:, 0] - k_dth * x[:, 2]).unsqueeze(1)
        u = torch.where(dev_alpha.abs().unsqueeze(1) < catch, lqr, pump)
        return u.clamp(-self.u_max, self.u_max)


def simulate(plant: Furuta, gain: np.ndarray, setting: tuple, steps: int) -> np.ndarray:
    """``[steps+1, 4]`` noiseless states of pump-then-LQR from (almost) hanging at rest."""
    ctrl = HandController(setting, gain, float(plant.u_max[0]))
    x = np.array([1e-3, 1e-3, 0.0, 0.0])
    xs = [x]
    for _ in range(steps):
        u = ctrl(torch.as_tensor(x)[None]).numpy()[0]
        x = plant.transition(x, u)
        xs.append(x)
    return np.array(xs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dt", type=float, action="append", help="sampling time(s), repeatable")
    ap.add_argument("--horizon", type=float, default=4.0, help="seconds per run")
    ap.add_argument("--u-max", type=float, default=5.0)
    ap.add_argument("--show", type=int, default=5, help="fastest settings to print")
    args = ap.parse_args()
    pumps = [round(f * args.u_max, 3) for f in (0.6, 0.8, 1.0)]  # 3, 4, 5 V at 5 V
    grid = list(itertools.product(pumps, [0.0, 1.0, 2.0, 4.0], [0.0, 0.1, 0.3],
                                  [0.3, 0.5, 0.8]))  # fmt: skip
    for dt in args.dt or [0.025, 0.05]:
        plant = Furuta(dt=dt, u_max=args.u_max, noise_std=0.0, x0_std=0.0, substeps=10)
        gain = lqr_gain(plant)
        steps = round(args.horizon / dt)
        rows = []
        for setting in grid:
            x = simulate(plant, gain, setting, steps)
            if not furuta_success(x, dt):
                continue
            up = np.abs(wrap(x[:, 1] - np.pi)) < 0.1
            stays = next(k for k in range(len(up)) if up[k:].all()) * dt
            peak = np.abs(x).max(axis=0)
            rows.append((stays, setting, peak[0], peak[2], peak[3]))
        rows.sort(key=lambda r: r[0])
        print(f"dt {dt}: {len(rows)} of {len(grid)} settings end balanced in {args.horizon} s")
        for stays, (u_pump, k_th, k_dth, catch), th, dth, dal in rows[: args.show]:
            print(
                f"  up from {stays:.2f} s  (U {u_pump}, k_theta {k_th}, k_dtheta {k_dth}, "
                f"catch {catch})  max |theta| {th:.2f} rad, |dtheta| {dth:.1f}, "
                f"|dalpha| {dal:.1f} rad/s"
            )


if __name__ == "__main__":
    main()
