"""GIF of the real (noiseless) trajectory of one trial, with matplotlib: cart-pole, pendulum,
Furuta pendulum (an oblique view of arm and pendulum) or ball and plate (a top view).

Reads ``RUN_DIR/config.toml`` (system and its parameters) and ``trial_KKK/data.npz``
(``true_states``, ``inputs``, ``times``); writes one frame per time step with
``matplotlib.animation.PillowWriter`` at the real frame rate (1 / ``system.dt``).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from mcpilco import config as config_mod
from mcpilco.runs import DATA, RunDir, data_file, trial_dir
from mcpilco.systems import SYSTEM_PARAMS


def _params(cfg: config_mod.ExperimentConfig):
    cls = SYSTEM_PARAMS[cfg.system.name]
    init = {f.name for f in dataclasses.fields(cls) if f.init}
    return cls(**{k: v for k, v in cfg.system.params.items() if k in init})


def _inputs_per_frame(inputs: np.ndarray | None, n: int, du: int = 1) -> np.ndarray:
    """``[n, du]`` inputs, one per frame (the last input held on the final state's frame)."""
    u = np.zeros((n, du))
    if inputs is not None and len(inputs):
        u[: len(inputs)] = np.asarray(inputs, dtype=float).reshape(len(inputs), -1)[:, :du]
        u[len(inputs) :] = u[len(inputs) - 1]
    return u


def _pivot_and_angle(system: str, true_states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[n]`` pivot positions (the cart's; zero for the pendulum) and ``[n]`` pole angles of
    a cart-pole or pendulum trajectory.

    Raises:
        ValueError: any other system (the message names the functions that animate them).
    """
    x = np.asarray(true_states, dtype=float)
    n = x.shape[0]
    if system == "cartpole":
        p, th = x[:, 0], x[:, 1]
    elif system == "pendulum":
        p, th = np.zeros(n), x[:, 0]
    else:
        raise ValueError(
            f"cannot animate system {system!r} here; known: cartpole, pendulum (furuta and "
            "ball-plate: make_furuta_animation, make_ball_plate_animation)"
        )
    return p, th


def _frame_pole_axes(
    ax, system: str, p: np.ndarray, tip_x: np.ndarray, length: float, title: str
) -> None:
    """Limits, aspect, labels and title of a cart-pole or pendulum axes: the cart-pole's x range
    follows the cart and the tip (at least 4 pole lengths wide, with the track drawn), the
    pendulum's is fixed around its pivot."""
    pad = 1.3 * length
    if system == "cartpole":
        lo, hi = min(p.min(), tip_x.min()) - pad / 2, max(p.max(), tip_x.max()) + pad / 2
        half = max(hi - lo, 4 * length) / 2
        mid = (hi + lo) / 2
        ax.set_xlim(mid - half, mid + half)
        ax.axhline(0, color="0.6", lw=1)
    else:
        ax.set_xlim(-pad, pad)
    ax.set_ylim(-pad, pad)
    ax.set_aspect("equal")
    ax.set_xlabel("position (m)")
    ax.set_title(title, fontsize=9)


def make_animation(
    system: str,
    true_states: np.ndarray,
    inputs: np.ndarray,
    dt: float,
    length: float,
    u_max: float,
    title: str = "",
):
    """Build the animation (returns ``(figure, FuncAnimation)``).

    Args:
        system: ``cartpole`` (state ``p, theta, dp, dtheta``) or ``pendulum`` (``theta, dtheta``);
            theta = 0 hangs down, pi is upright.
        true_states: T+1 x dx noiseless states.
        inputs: T x du inputs (drawn as an arrow scaled by ``u_max``).
        dt: Sampling time (s).
        length: Pole or rod length (m).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation
    from matplotlib.patches import Rectangle

    p, th = _pivot_and_angle(system, true_states)
    n = p.shape[0]
    u = _inputs_per_frame(inputs, n)[:, 0]
    tip_x, tip_y = p + length * np.sin(th), -length * np.cos(th)

    fig, ax = plt.subplots(figsize=(5, 4) if system == "cartpole" else (4, 4))
    _frame_pole_axes(ax, system, p, tip_x, length, title)
    cart_w, cart_h = 0.3 * length * 2, 0.15 * length * 2
    cart = Rectangle((0, 0), cart_w, cart_h, color="tab:blue", visible=system == "cartpole")
    ax.add_patch(cart)
    (pole,) = ax.plot([], [], lw=4, color="tab:orange", solid_capstyle="round")
    (pivot,) = ax.plot([], [], "ko", ms=5)
    (bob,) = ax.plot([], [], "o", color="tab:red", ms=10 if system == "pendulum" else 0)
    (trace,) = ax.plot([], [], color="tab:red", lw=0.8, alpha=0.4)
    (force,) = ax.plot([], [], color="tab:green", lw=2)
    text = ax.text(0.02, 0.95, "", transform=ax.transAxes, va="top", fontsize=9)
    arrow_scale = 0.5 * length / max(float(np.max(u_max)), 1e-9)

    def draw(i: int):
        cart.set_xy((p[i] - cart_w / 2, -cart_h / 2))
        pole.set_data([p[i], tip_x[i]], [0, tip_y[i]])
        pivot.set_data([p[i]], [0])
        bob.set_data([tip_x[i]], [tip_y[i]])
        trace.set_data(tip_x[: i + 1], tip_y[: i + 1])
        if system == "cartpole":
            force.set_data([p[i], p[i] + arrow_scale * u[i] * 2], [-cart_h, -cart_h])
        else:
            a = np.linspace(0, arrow_scale * u[i] * 2, 12) / (0.3 * length) + np.pi / 2
            force.set_data(0.3 * length * np.cos(a), 0.3 * length * np.sin(a))
        text.set_text(f"t = {i * dt:.2f} s   u = {u[i]:+.2f}")
        return cart, pole, pivot, bob, trace, force, text

    anim = FuncAnimation(fig, draw, frames=n, interval=1000 * dt, blit=False)
    return fig, anim


def _project_oblique(px, py, pz):
    """Orthographic view of 3-D points (x, y horizontal, z up): turned by 35 degrees about the
    vertical, tilted by 25 degrees; returns the 2-D ``(x, y)`` on the figure."""
    az, el = np.deg2rad(35.0), np.deg2rad(25.0)
    return px * np.cos(az) - py * np.sin(az), pz * np.cos(el) + (
        px * np.sin(az) + py * np.cos(az)
    ) * np.sin(el)


def _furuta_arm_and_tip(th: np.ndarray, al: np.ndarray, l_arm: float, l_pend: float):
    """The projected ``(x, y)`` of the arm's tip and of the pendulum's tip, each a pair of
    ``[n]`` arrays, for ``[n]`` arm angles ``th`` and pendulum angles ``al``."""
    n = th.shape[0]
    arm = np.stack([l_arm * np.cos(th), l_arm * np.sin(th), np.zeros(n)])  # arm tip
    tangent = np.stack([-np.sin(th), np.cos(th), np.zeros(n)])
    tip = arm + l_pend * (np.sin(al) * tangent + np.stack([0 * al, 0 * al, -np.cos(al)]))
    return _project_oblique(*arm), _project_oblique(*tip)


def make_furuta_animation(
    true_states: np.ndarray,
    inputs: np.ndarray,
    dt: float,
    l_arm: float,
    l_pend: float,
    u_max: float,
    title: str = "",
):
    """Build the animation of a Furuta trajectory (state ``theta, alpha, dtheta, dalpha``; alpha
    = 0 hangs down), seen obliquely from above: the arm turns in the horizontal plane about the
    motor axis, the pendulum swings in the vertical plane across the arm's tip. Returns
    ``(figure, FuncAnimation)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    x = np.asarray(true_states, dtype=float)
    n = x.shape[0]
    th, al = x[:, 0], x[:, 1]
    u = _inputs_per_frame(inputs, n)[:, 0]
    u_max = float(np.max(u_max))  # a system's u_max is an array, a config's a number
    (ax_, ay_), (tx, ty) = _furuta_arm_and_tip(th, al, l_arm, l_pend)
    ring = np.linspace(0, 2 * np.pi, 60)
    rx, ry = _project_oblique(l_arm * np.cos(ring), l_arm * np.sin(ring), 0 * ring)

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    pad = 1.15 * (l_arm + l_pend)
    ax.set_xlim(-pad, pad)
    ax.set_ylim(-pad, pad)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)
    ax.plot(rx, ry, color="0.8", lw=1)
    motor_axis = _project_oblique(np.zeros(2), np.zeros(2), np.array([0.0, -0.6 * l_pend]))
    ax.plot(*motor_axis, color="0.5", lw=6)
    (arm_line,) = ax.plot([], [], lw=4, color="tab:blue", solid_capstyle="round")
    (pend,) = ax.plot([], [], lw=3, color="tab:orange", solid_capstyle="round")
    (bob,) = ax.plot([], [], "o", color="tab:red", ms=7)
    (trace,) = ax.plot([], [], color="tab:red", lw=0.8, alpha=0.4)
    text = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=9)

    def draw(i: int):
        arm_line.set_data([0, ax_[i]], [0, ay_[i]])
        pend.set_data([ax_[i], tx[i]], [ay_[i], ty[i]])
        bob.set_data([tx[i]], [ty[i]])
        trace.set_data(tx[: i + 1], ty[: i + 1])
        text.set_text(
            f"t = {i * dt:.2f} s   u = {u[i]:+.2f} of {u_max:g}\n"
            f"arm {th[i]:+.2f} rad   pendulum {al[i]:+.2f} rad"
        )
        return arm_line, pend, bob, trace, text

    anim = FuncAnimation(fig, draw, frames=n, interval=1000 * dt, blit=False)
    return fig, anim


def make_ball_plate_animation(
    true_states: np.ndarray, inputs: np.ndarray, dt: float, half_width: float, title: str = ""
):
    """Build the animation of a ball-and-plate trajectory (state ``x, y, a, b, ...``) seen from
    above: the plate, its centre (the target), the ball and its path; the tilts as text. Returns
    ``(figure, FuncAnimation)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation
    from matplotlib.patches import Rectangle

    x = np.asarray(true_states, dtype=float)
    n = x.shape[0]
    u = _inputs_per_frame(inputs, n, 2)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    pad = 1.1 * half_width
    ax.set_xlim(-pad, pad)
    ax.set_ylim(-pad, pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.add_patch(
        Rectangle((-half_width, -half_width), 2 * half_width, 2 * half_width, color="0.92")
    )
    ax.plot([0], [0], "+", color="0.4", ms=12)
    (trace,) = ax.plot([], [], color="tab:red", lw=0.8, alpha=0.5)
    (ball,) = ax.plot([], [], "o", color="tab:red", ms=10)
    text = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=8)

    def draw(i: int):
        ball.set_data([x[i, 0]], [x[i, 1]])
        trace.set_data(x[: i + 1, 0], x[: i + 1, 1])
        text.set_text(
            f"t = {i * dt:.2f} s   tilts {x[i, 2]:+.3f}, {x[i, 3]:+.3f} rad\n"
            f"rates {u[i, 0]:+.2f}, {u[i, 1]:+.2f} rad/s"
        )
        return ball, trace, text

    anim = FuncAnimation(fig, draw, frames=n, interval=1000 * dt, blit=False)
    return fig, anim


def _trial_data(run: RunDir, trial: int):
    """The arrays of ``trial``'s ``data.npz``.

    Raises:
        FileNotFoundError: the trial has no data (the message lists the trials that have).
    """
    rel = data_file(trial)
    if not (run.path / rel).is_file():
        have = run.trials_with(DATA)
        raise FileNotFoundError(
            f"{run.path}: trial {trial} has no data ({rel}); trials with data: "
            f"{', '.join(map(str, have)) or 'none'}"
        )
    return run.read_npz(rel)


def _system_animation(
    cfg: config_mod.ExperimentConfig, states: np.ndarray, inputs: np.ndarray, title: str
):
    """``(figure, FuncAnimation)`` of a trajectory of the configured matplotlib-drawn system
    (Furuta, ball and plate, or else cart-pole / pendulum)."""
    dt, u_max = cfg.system.dt, cfg.system.u_max
    params = _params(cfg)
    if cfg.system.name == "furuta":
        return make_furuta_animation(states, inputs, dt, params.l_arm, params.l_pend, u_max, title)
    if cfg.system.name == "ball-plate":
        return make_ball_plate_animation(states, inputs, dt, params.half_width, title)
    return make_animation(cfg.system.name, states, inputs, dt, params.length, u_max, title=title)


def animate_run(run_dir: Path, trial: int, out: Path | None = None) -> Path:
    """Write the GIF of ``trial``'s real trajectory (default ``RUN_DIR/figures/trial_KKK.gif``).

    Raises:
        FileNotFoundError: no run directory or no data for that trial (the message lists the
            trials that have data).
    """
    import matplotlib.pyplot as plt
    from matplotlib.animation import PillowWriter

    run = RunDir.open(Path(run_dir))
    cfg = config_mod.load(run.config_path)
    data = _trial_data(run, trial)
    out = Path(out) if out else run.figures_dir / f"{trial_dir(trial)}.gif"
    out.parent.mkdir(parents=True, exist_ok=True)
    from mcpilco.experiments.render import RENDERED_SYSTEMS, render_run_trial

    if cfg.system.name in RENDERED_SYSTEMS:  # MuJoCo scenes, rendered offscreen
        return render_run_trial(cfg, data["true_states"], out)
    title = f"{run.path.name}: trial {trial}"
    fig, anim = _system_animation(cfg, data["true_states"], data["inputs"], title)
    # Rendered inside a temporary folder next to the target (``.NAME.XXXX.tmp``; the GIF
    # writer needs the .gif name), then renamed into place: all or nothing.
    import shutil
    import tempfile

    from mcpilco.errors import WriteError
    from mcpilco.runs import TEMP_SUFFIX

    tmpdir = None
    try:
        tmpdir = tempfile.mkdtemp(prefix=f".{out.name}.", suffix=TEMP_SUFFIX, dir=out.parent)
        tmp = Path(tmpdir) / out.name
        anim.save(tmp, writer=PillowWriter(fps=max(1, round(1 / cfg.system.dt))))
        os.replace(tmp, out)
    except OSError as e:
        raise WriteError(
            e.errno,
            f"{out}: cannot be written ({e.strerror or e}); nothing was written, the same "
            "command can be run again",
        ) from e
    finally:
        plt.close(fig)
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
    return out
