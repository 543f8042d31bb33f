"""Why a Furuta run does not swing up: the optimiser, or the model?

    python benchmarks/furuta_diagnosis.py                  # both parts, 1-2 h of one core
    python benchmarks/furuta_diagnosis.py --part hand      # the model check only, about 1 min
    python benchmarks/furuta_diagnosis.py --variants base lr-0.001
    python benchmarks/furuta_diagnosis.py --part plant-model --variants base \
        --out results/furuta_plant_model.json

Reads one recorded run (default ``results/runs/furuta-10v-probe/seed_000``, the 10 V, 3 s probe)
and one of its learning trials (``--trial``, default 5); runs nothing on it and writes nothing
into it (scratch run directories go to a temporary folder).

* ``reoptimise``: the policy optimisation of that trial again, on that trial's recorded model,
  under variants of the settings (``VARIANTS``: dropout off, a narrower pendulum cost, a cost
  on the pendulum speed too, 4x the particles, a 4 s horizon, a start upright (balancing
  only) or anywhere on the circle, 2.7x the steps, smaller learning rates, a fresh policy, 200
  basis functions, a policy started from an RBF fit to the hand controller below, the
  ``furuta`` cost on raw angles, a larger rig with Quanser SRV02 + ROTPEN figures).
  For each: the predicted cost (lowest and last of the trace), the real cost and success of the
  policy on the plant (the run's execute episode), and how far the pendulum got.
* ``hand``: the hand-made controller of ``furuta_feasibility.py`` (bang-bang energy pump, LQR
  catch near upright) over its grid of settings, scored on the true plant (noiseless) and as a
  particle rollout through the trial's recorded model (100 particles, sampled; and the cost of
  the path of predictive means from one start, no sampling); also through a semi-parametric
  model (``se+features``, ``furuta`` features) fitted on the same data, trial by trial as a run
  would. If controllers that succeed on the plant are predicted to fail
  in the model, the policy search is bounded by the model, not by the optimiser.
* ``plant-model`` (only when asked for): the policy search of the run's settings (under the
  same variants) from a fresh policy with the plant's own equations as the model
  (:class:`PlantModel`: RK4 of ``furuta_dynamics`` on torch tensors, ``--substeps`` steps per
  sample, noiseless), then the policy on the plant. If this does not swing up either, the
  optimiser, cost or policy are the obstacle whatever the model learns. ``--rounds K`` repeats
  the search K times warm-started, as K trials of the loop would (one round is too short a test:
  see ``cartpole_plant_model.py``); rows are keyed by variant and number of rounds.
* ``balance`` (only when asked for): the policy fitted to an LQR about upright, on the plant
  from upright; then optimised from there on the plant's equations and run again (can the
  policy class hold the pendulum up, and does the search keep a policy that does?).

* ``gradients`` (only when asked for): the Monte Carlo policy gradient on the plant's own
  equations over horizons of 10-60 steps, with and without dropout, for a fresh policy (started
  hanging, upright, or upright with a wide spread) and for the LQR fit (started upright):
  expected cost, gradient norm and how well the gradients of independent particle draws agree
  (median cosine).

Writes ``results/furuta_diagnosis.json`` (or ``--out``) after each part and variant, merged with
what the file already holds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from common import commit, copy_run_file, machine
from furuta_feasibility import HandController, lqr_gain, simulate
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.algorithms.mcpilco import phase_seed, torch_generator
from mcpilco.costs import make_cost
from mcpilco.optimize import expected_cost, optimize_policy
from mcpilco.rollout import rollout
from mcpilco.runs import RunDir, atomic_write_bytes, data_file, model_file, policy_file
from mcpilco.systems.base import ODESystem, rk4
from mcpilco.systems.furuta import Furuta, furuta_success

HERE = Path(__file__).resolve().parent
INF = 1e308  # a cost lengthscale that removes the component (JSON has no inf)
UPRIGHT = {"initial": {"mean": [0.0, math.pi, 0.0, 0.0]}}  # the pendulum starts balanced


# A larger rig than the preset's QUBE-like one: Quanser SRV02 + ROTPEN published figures (arm
# 0.257 kg, 0.216 m; pendulum 0.127 kg, 0.337 m; 2.6 Ohm; gear ratio 70 and efficiencies
# 0.9 x 0.69 folded into k_t and k_m; arm and reflected motor inertia 3.1e-3 kg m^2).
ROTPEN = {
    "system": {
        "params": {
            "m_arm": 0.257, "l_arm": 0.2159, "m_pend": 0.127, "l_pend": 0.337,
            "b_arm": 4e-3, "b_pend": 5e-4, "resistance": 2.6, "k_t": 0.334, "k_m": 0.5376,
            "arm_inertia": 3.1e-3,
        }
    }
}  # fmt: skip
FURUTA_COST = {"cost": {"name": "furuta", "params": {}}}  # raw angles, as the cart-pole's cost


def _up(over: dict) -> dict:
    """``over`` with the start upright."""
    return config.merge(UPRIGHT, over)


VARIANTS: dict[str, tuple[dict, bool]] = {  # name: (config overrides, start from a fresh policy)
    "base": ({}, False),
    "no-dropout": ({"optim": {"dropout": 0.0, "dropout_step": 0.0}}, False),
    "pendulum-cost-l1": (
        {"cost": {"params": {"lengthscales": [2.0, 1.0, INF, INF]}}},
        False,
    ),
    "pendulum-speed-cost-l10": (
        {"cost": {"params": {"lengthscales": [2.0, 2.0, INF, 10.0]}}},
        False,
    ),
    "pendulum-speed-cost-l20": (
        {"cost": {"params": {"lengthscales": [2.0, 2.0, INF, 20.0]}}},
        False,
    ),
    "particles-400": ({"optim": {"particles": 400}}, False),
    "horizon-4s": ({"episode_steps": 80}, False),
    "start-upright": (UPRIGHT, False),
    "start-upright-lr-0.05": (_up({"optim": {"lr": 0.05, "lr_min": 0.0125}}), False),
    "start-upright-default-policy": (
        _up({"policy": {"num_basis": 200, "lengthscale_init": [], "centre_range": []}}),
        False,
    ),
    "start-upright-no-dropout": (_up({"optim": {"dropout": 0.0, "dropout_step": 0.0}}), False),
    "start-upright-horizon-1s": (_up({"episode_steps": 20}), False),
    "start-upright-grad-clip": (_up({"optim": {"grad_clip": 1.0}}), False),
    "start-uniform-alpha": (
        {
            "initial": {
                "kind": "uniform",
                "low": [-0.01, -3.141592653589793, -0.01, -0.01],
                "high": [0.01, 3.141592653589793, 0.01, 0.01],
            }
        },
        False,
    ),
    "no-dropout-speed-cost-l10": (
        {
            "optim": {"dropout": 0.0, "dropout_step": 0.0},
            "cost": {"params": {"lengthscales": [2.0, 2.0, INF, 10.0]}},
        },
        False,
    ),
    "start-uniform-alpha-no-dropout": (
        {
            "initial": {
                "kind": "uniform",
                "low": [-0.01, -3.141592653589793, -0.01, -0.01],
                "high": [0.01, 3.141592653589793, 0.01, 0.01],
            },
            "optim": {"dropout": 0.0, "dropout_step": 0.0},
        },
        False,
    ),
    "start-upright-spread": (_up({"initial": {"std": [0.1, 0.2, 0.3, 1.0]}}), False),
    "start-upright-spread-no-dropout": (
        _up(
            {
                "initial": {"std": [0.1, 0.2, 0.3, 1.0]},
                "optim": {"dropout": 0.0, "dropout_step": 0.0},
            }
        ),
        False,
    ),
    "start-upright-dt-0.025": (_up({"system": {"dt": 0.025}, "episode_steps": 80}), False),
    "rotpen": (ROTPEN, False),
    "furuta-cost": (FURUTA_COST, False),
    "rotpen-furuta-cost": (config.merge(ROTPEN, FURUTA_COST), False),
    "rotpen-start-upright": (_up(ROTPEN), False),
    "rotpen-furuta-cost-cartpole-optim": (  # the cart-pole preset's particles and policy
        config.merge(
            config.merge(ROTPEN, FURUTA_COST),
            {
                "optim": {"particles": 400, "max_steps": 2000},
                "policy": {"num_basis": 200, "lengthscale_init": [], "centre_range": []},
            },
        ),
        False,
    ),
    "steps-4000": ({"optim": {"max_steps": 4000}}, False),
    "lr-0.003": ({"optim": {"lr": 0.003, "lr_min": 0.00075}}, False),
    "lr-0.001": ({"optim": {"lr": 0.001, "lr_min": 0.00025}}, False),
    "fresh-lr-0.003": ({"optim": {"lr": 0.003, "lr_min": 0.00075, "max_steps": 3000}}, True),
    "imitate-hand": ({}, False),  # starts from an RBF fit to the hand controller (below)
    "fresh-200-basis": (
        {
            "policy": {"num_basis": 200},
            "optim": {"lr": 0.003, "lr_min": 0.00075, "max_steps": 3000},
        },
        True,
    ),
}


def scratch(cfg, tmp: Path, name: str):
    """An algorithm object on a fresh scratch run directory."""
    rd = RunDir.create(tmp / name, config.to_toml(cfg))
    return make_algorithm(cfg, rd), rd


def load_cfg(run: RunDir, over: dict | None = None):
    base = config.load(run.config_path)
    # keep the run's target and angles and change what is given (unless the cost is another one)
    if over and "cost" in over and "name" not in over["cost"]:
        params = {**base.cost.params, **over["cost"]["params"]}
        over = {**over, "cost": {"params": params}}
    return config.load(run.config_path, over)


def reoptimise(run: RunDir, trial: int, name: str, tmp: Path) -> dict:
    over, fresh = VARIANTS[name]
    cfg = load_cfg(run, over)
    run_cfg = load_cfg(run)
    alg, rd = scratch(cfg, tmp, name)
    alg.model.load_state_dict(run.read_torch(model_file(trial)))
    imitation = None
    if name == "imitate-hand":
        rmse = imitate_hand(alg.policy, cfg)
        alg.policy.eval()
        alg.episode(trial + 1, "execute", lambda x, t: alg.policy.act(x))  # the fit on the plant
        fit = rd.metrics()[-1]
        imitation = {"rmse": rmse, "real_cost": round(fit["cost"], 2), "success": fit["success"]}
        alg.policy.train()
    elif not fresh:
        alg.policy.load_state_dict(run.read_torch(policy_file(trial - 1)))
    g = torch_generator(phase_seed(cfg.seed, trial, "policy"), alg.device)
    oc = cfg.optim
    t0 = time.perf_counter()
    res = optimize_policy(
        alg.model, alg.policy, alg.initial, alg.cost_fn, cfg.episode_steps, oc, oc.max_steps, g,
        rollout_fn=alg.particle_rollout,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    head = {"variant": name, "overrides": over, "fresh_policy": fresh, "imitation": imitation}
    return {**head, **on_plant(alg, rd, trial, res, seconds, run_cfg)}


class PlantModel:
    """The plant's own equations in place of the learned model of a particle rollout: RK4 of
    its ``dynamics`` (:func:`furuta_dynamics` here; any ODE plant whose dynamics take torch
    tensors) over each sample (zero-order hold), ``substeps`` steps, noiseless
    (the particles differ by their initial states only). :func:`mcpilco.rollout.rollout` calls
    ``step``; it also draws model noise of width ``num_outputs``, which is ignored."""

    num_outputs = 2

    def __init__(self, plant: ODESystem, substeps: int) -> None:
        self.dynamics, self.params, self.dt = plant.dynamics, plant.params, plant.dt
        self.substeps = substeps

    def step(self, x: torch.Tensor, u: torch.Tensor, eps=None) -> torch.Tensor:
        return rk4(self.dynamics, x, u, self.params, self.dt, self.substeps)


def plant_model_error(plant: Furuta, model: PlantModel, steps: int) -> float:
    """Largest state error of ``model`` against the plant's integration over ``steps`` steps
    of uniform random inputs from 20 states spread over the state space (one step each)."""
    rng = np.random.default_rng(0)
    x = rng.uniform([-1, -np.pi, -10, -25], [1, np.pi, 10, 25], (20 * steps, 4))
    u = rng.uniform(-plant.u_max, plant.u_max, (20 * steps, 1))
    ref = plant.transition(x, u)
    got = model.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()
    return float(np.abs(got - ref).max())


def search_rounds(alg, rd: RunDir, model, cfg, run_cfg, trials, angle: str = "alpha"):
    """Warm-started policy searches of ``alg``'s policy on ``model``, one per trial in ``trials``
    (seeded as that trial's policy phase, as the trial loop would run them), each followed by the
    policy on the plant; yields ``(trial, on_plant row)``."""
    for k in trials:
        g = torch_generator(phase_seed(cfg.seed, k, "policy"), alg.device)
        alg.policy.train()
        t0 = time.perf_counter()
        res = optimize_policy(
            model, alg.policy, alg.initial, alg.cost_fn, cfg.episode_steps, cfg.optim,
            cfg.optim.max_steps, g,
        )  # fmt: skip
        yield k, on_plant(alg, rd, k, res, time.perf_counter() - t0, run_cfg, angle)


def plant_search(
    run: RunDir, trial: int, name: str, tmp: Path, substeps: int, rounds: int = 1, on_round=None
) -> dict:
    """The policy search of ``trial``'s settings (variant ``name``) from a fresh policy, with
    the plant's equations as the model: can this optimiser, cost and policy swing up at all?

    With ``rounds > 1`` the search is repeated warm-started from its last policy, round ``k``
    seeded as the policy phase of trial ``trial + k - 1``, as the trial loop would run it (with
    nothing new to learn between rounds; round 1 is the one-round search). The row is that of
    the last round, with every round's row under ``"rounds"``; ``on_round(row)`` gets the row
    as it stands after each round (``rounds_asked`` tells a finished row from a partial one)."""
    over, _ = VARIANTS[name]
    cfg, run_cfg = load_cfg(run, over), load_cfg(run)
    alg, rd = scratch(cfg, tmp, f"plant-{name}-{rounds}")
    model = PlantModel(alg.system, substeps)
    head = {
        "variant": name,
        "overrides": over,
        "substeps": substeps,
        "model_error": plant_model_error(alg.system, model, cfg.episode_steps),
        "rounds_asked": rounds,
    }
    rows = []
    for _, row in search_rounds(alg, rd, model, cfg, run_cfg, range(trial, trial + rounds)):
        rows.append(row)
        out = {**head, **row}
        if rounds > 1:
            out["rounds"] = list(rows)
        if on_round is not None:
            on_round(out)
    return out


def balance(run: RunDir, trial: int, tmp: Path, substeps: int, steps: int = 600) -> dict:
    """Can the run's policy class hold the pendulum upright, and does the policy search keep
    such a policy? The policy is fitted by least squares to the discrete LQR about upright
    (``furuta_feasibility.lqr_gain``, clipped at ``u_max``) on 4000 states near upright, run on
    the plant from upright, then optimised for ``steps`` steps from upright on the plant's own
    equations (:class:`PlantModel`) and run on the plant again."""
    over, _ = VARIANTS["start-upright"]
    cfg, run_cfg = load_cfg(run, over), load_cfg(run)
    alg, rd = scratch(cfg, tmp, "balance")
    pol = alg.policy
    rmse = fit_lqr(alg)
    pol.eval()
    alg.episode(trial, "execute", lambda s, t: pol.act(s))
    fitted = rd.metrics()[-1]
    model = PlantModel(alg.system, substeps)
    gen = torch_generator(phase_seed(cfg.seed, trial, "policy"), alg.device)
    t0 = time.perf_counter()
    res = optimize_policy(
        model, pol, alg.initial, alg.cost_fn, cfg.episode_steps, cfg.optim, steps, gen
    )
    return {
        "fit_rmse": round(rmse, 3),
        "fit_real_cost": round(fitted["cost"], 2),
        "fit_success": fitted["success"],
        "optimised_first_cost": round(res.trace[0]["cost"], 2),
        "substeps": substeps,
        "restore_best": cfg.optim.restore_best,
        **on_plant(alg, rd, trial, res, time.perf_counter() - t0, run_cfg),
    }


def fit_lqr(alg) -> float:
    """Fit ``alg``'s policy (in place) by least squares to the discrete LQR about upright
    (clipped at ``u_max``) on 4000 states near upright; returns the RMSE of the inputs."""
    u_max = float(np.max(alg.system.u_max))
    gain = lqr_gain(alg.system)
    g = torch.Generator().manual_seed(0)
    n = 4000
    x = torch.stack(
        [
            0.3 * torch.randn(n, generator=g, dtype=torch.float64),
            np.pi + 0.3 * torch.randn(n, generator=g, dtype=torch.float64),
            2.0 * torch.randn(n, generator=g, dtype=torch.float64),
            3.0 * torch.randn(n, generator=g, dtype=torch.float64),
        ],
        1,
    )
    target = HandController((0.0, 0.0, 0.0, math.inf), gain, u_max)(x)  # LQR everywhere
    return fit_policy(alg.policy, x, target, lr=0.02, iters=3000)


def gradients(run: RunDir, trial: int, tmp: Path, substeps: int, draws: int = 4) -> list[dict]:
    """The Monte Carlo policy gradient on the plant's own equations (:class:`PlantModel`,
    100 particles) over horizons of 10-60 steps, with and without dropout, for a fresh policy
    started hanging, upright or upright with a wide spread, and for the LQR fit started
    upright: the expected cost, the median gradient norm over ``draws`` particle draws and the
    median cosine between the gradients of two draws (near 1: every draw points the same way;
    near 0 or negative: the direction is decided by the draw)."""
    rows = []
    for label, over, lqr in (
        ("fresh policy, hanging", {}, False),
        ("fresh policy, upright", UPRIGHT, False),
        ("fresh policy, upright spread", VARIANTS["start-upright-spread"][0], False),
        ("LQR fit, upright", UPRIGHT, True),
    ):
        cfg = load_cfg(run, over)
        alg, _ = scratch(cfg, tmp, f"grad-{len(rows)}")
        if lqr:
            fit_lqr(alg)
        model, pol = PlantModel(alg.system, substeps), alg.policy
        pol.train()
        for steps in (10, 20, 40, 60):
            for dropout in (0.0, cfg.optim.dropout):
                gs, costs = [], []
                for d in range(draws):
                    g = torch.Generator().manual_seed(d)
                    x0 = alg.initial.sample(cfg.optim.particles, g, dtype=torch.float64)
                    states, _ = rollout(model, pol, x0, steps, g, dropout=dropout)
                    cost = expected_cost(states, alg.cost_fn)
                    pol.zero_grad()
                    cost.backward()
                    gs.append(torch.cat([p.grad.flatten() for p in pol.parameters()]))
                    costs.append(float(cost.detach()))
                grad = torch.stack(gs)
                norm = grad.norm(dim=1)
                cos = [
                    float(grad[i] @ grad[j] / (norm[i] * norm[j]))
                    for i in range(draws)
                    for j in range(i + 1, draws)
                ]
                rows.append(
                    {
                        "policy": label,
                        "steps": steps,
                        "dropout": dropout,
                        "expected_cost": round(float(np.mean(costs)), 2),
                        "grad_norm": float(f"{float(norm.median()):.3g}"),
                        "grad_cosine": round(float(np.median(cos)), 2),
                    }
                )
    return rows


def on_plant(alg, rd: RunDir, trial: int, res, seconds: float, run_cfg, angle="alpha") -> dict:
    """Run ``alg``'s optimised policy on the plant as ``trial``'s execution; the optimisation
    ``res`` and the plant's answer as a row (``max_abs_<angle>``: the largest state component 1,
    the pendulum angle)."""
    alg.policy.eval()
    alg.episode(trial, "execute", lambda x, t: alg.policy.act(x))
    row = rd.metrics()[-1]
    true = rd.read_npz(data_file(trial))["true_states"]
    run_cost = make_cost(run_cfg.cost.name, **run_cfg.cost.params)  # the run's own cost
    costs = [e["cost"] for e in res.trace]
    return {
        "steps": res.steps,
        "restored_best": res.restored_best,
        "stop_reason": res.stop_reason,
        "seconds": round(seconds, 1),
        "predicted_min": round(min(costs), 2),
        "predicted_last": round(costs[-1], 2),
        "real_cost": round(row["cost"], 2),
        "real_cost_under_run_cost": round(
            float(run_cost(torch.as_tensor(true)[:, None, :]).sum()), 2
        ),
        "success": row["success"],
        f"max_abs_{angle}": round(float(np.abs(true[:, 1]).max()), 2),
    }


def imitate_hand(policy, cfg, setting_scale=(0.6, 4.0, 0.1, 0.5), iters: int = 3000) -> float:
    """Fit ``policy`` (in place) to the hand controller on states of its own trajectories on the
    noiseless plant (50 starts near rest, states jittered); returns the RMSE of the inputs."""
    sys = cfg.system
    plant = Furuta(dt=sys.dt, u_max=sys.u_max, noise_std=0.0, x0_std=0.0, substeps=10)
    setting = (setting_scale[0] * sys.u_max, *setting_scale[1:])
    ctrl = HandController(setting, lqr_gain(plant), sys.u_max)
    rng = np.random.default_rng(0)
    states = []
    for _ in range(50):
        x = rng.normal(0.0, 0.05, 4)
        for _ in range(cfg.episode_steps):
            states.append(x)
            u = ctrl(torch.as_tensor(x)[None]).numpy()[0]
            x = plant.transition(x, u)
    xs = torch.as_tensor(np.array(states))
    xs = xs + torch.as_tensor(rng.normal(0.0, 0.02, xs.shape)) * xs.abs().clamp_min(1.0)
    xs = xs.to(policy.centres.dtype)
    target = ctrl(xs.double()).to(xs.dtype)
    return round(fit_policy(policy, xs, target, lr=0.01, iters=iters), 3)


def fit_policy(policy, xs: torch.Tensor, target: torch.Tensor, lr: float, iters: int) -> float:
    """Least-squares fit of ``policy`` (in place) to inputs ``target`` at states ``xs`` by Adam;
    returns the RMSE of the last iteration (taken before its step)."""
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    for _ in range(iters):
        opt.zero_grad()
        loss = (policy(xs) - target).square().mean()
        loss.backward()
        opt.step()
    return float(loss.detach().sqrt())


def hand(run: RunDir, trial: int, tmp: Path, particles: int = 100) -> dict:
    cfg = load_cfg(run)
    models = {}
    alg, _ = scratch(cfg, tmp, "hand-se")
    alg.model.load_state_dict(run.read_torch(model_file(trial)))
    models["se (recorded)"] = alg
    sp_cfg = load_cfg(run, {"model": {"kernel": "se+features", "features": "furuta"}})
    sp, rd = scratch(sp_cfg, tmp, "hand-semiparametric")
    for k in range(trial):
        copy_run_file(run, rd, data_file(k))
    for k in range(1, trial + 1):
        sp._fit_model(k)
    models["se+features (refitted)"] = sp
    sys = cfg.system
    plant = Furuta(dt=sys.dt, u_max=sys.u_max, noise_std=0.0, x0_std=0.0, substeps=10)
    gain = lqr_gain(plant)
    steps = cfg.episode_steps
    pumps = [round(f * sys.u_max, 3) for f in (0.6, 0.8, 1.0)]
    grid = itertools.product(pumps, [0.0, 1.0, 2.0, 4.0], [0.0, 0.1, 0.3], [0.3, 0.5, 0.8])
    rows = []
    for setting in grid:
        x = simulate(plant, gain, setting, steps)
        row = {
            "setting": list(setting),
            "real_cost": round(float(alg.cost_fn(torch.as_tensor(x)[:, None, :]).sum()), 2),
            "success": bool(furuta_success(x, sys.dt)),
        }
        for label, a in models.items():
            g = torch_generator(0, a.device)
            with torch.no_grad():
                x0 = a.initial.sample(particles, g, dtype=a.dtype, device=a.device)
                xs, _ = rollout(a.model, HandController(setting, gain, sys.u_max), x0, steps, g)
                up = torch.abs(torch.remainder(xs[-20:, :, 1], 2 * np.pi) - np.pi) < 0.1
                xm, _ = rollout(a.model, HandController(setting, gain, sys.u_max), x0[:1], steps,
                                g, sample=False)  # fmt: skip
                row[label] = {
                    "predicted_cost": round(float(a.cost_fn(xs).mean(1).sum()), 2),
                    "particles_up_last_second": round(float(up.all(0).double().mean()), 3),
                    "mean_path_cost": round(float(a.cost_fn(xm).sum()), 2),
                }
        rows.append(row)
    ok = sorted((r for r in rows if r["success"]), key=lambda r: r["real_cost"])
    return {"settings": len(rows), "succeeding_on_plant": len(ok), "best": ok[:8]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="results/runs/furuta-10v-probe/seed_000")
    ap.add_argument("--trial", type=int, default=5)
    ap.add_argument(
        "--part",
        choices=["all", "reoptimise", "hand", "plant-model", "balance", "gradients"],
        default="all",
    )
    ap.add_argument("--substeps", type=int, default=2, help="RK4 steps per sample (plant-model)")
    ap.add_argument(
        "--rounds", type=int, default=1, help="warm-started searches one after the other"
    )
    ap.add_argument("--variants", nargs="*", choices=list(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--out", default=str(HERE / "results/furuta_diagnosis.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = RunDir.open(Path(args.run) if Path(args.run).is_absolute() else HERE / args.run)
    out = Path(args.out)
    result = json.loads(out.read_text()) if out.exists() else {}
    result.update(
        {
            "benchmark": "furuta_diagnosis",
            "machine": machine(),
            "commit": commit(),
            "threads": 1,
            "dtype": "float64",
            "run": args.run,
            "trial": args.trial,
        }
    )

    def save() -> None:
        atomic_write_bytes(out, (json.dumps(result, indent=1) + "\n").encode())

    with tempfile.TemporaryDirectory() as tmp:
        if args.part in ("all", "hand"):
            result["hand"] = hand(run, args.trial, Path(tmp))
            save()
            for r in result["hand"]["best"][:3]:
                print("hand", r)
        if args.part in ("all", "reoptimise"):
            done = {r["variant"]: r for r in result.get("reoptimise", [])}
            for name in args.variants:
                done[name] = reoptimise(run, args.trial, name, Path(tmp))
                result["reoptimise"] = list(done.values())
                save()
                print(json.dumps(done[name]), flush=True)
        if args.part == "balance":  # keyed by optim.restore_best (the code's default)
            row = balance(run, args.trial, Path(tmp), args.substeps)
            result.setdefault("balance", {})[str(row["restore_best"])] = row
            save()
            print(json.dumps(row), flush=True)
        if args.part == "gradients":
            result["gradients"] = gradients(run, args.trial, Path(tmp), args.substeps)
            save()
            for r in result["gradients"]:
                print(json.dumps(r), flush=True)
        if args.part == "plant-model":

            def key(r: dict) -> tuple:
                return r["variant"], r.get("rounds_asked", len(r.get("rounds", [r])))

            done = {key(r): r for r in result.get("plant_model", [])}

            def keep(row: dict) -> None:  # after every round, so a long search is not lost
                done[key(row)] = row
                result["plant_model"] = list(done.values())
                save()
                print(json.dumps(row), flush=True)

            for name in args.variants:
                plant_search(run, args.trial, name, Path(tmp), args.substeps, args.rounds, keep)


if __name__ == "__main__":
    main()
