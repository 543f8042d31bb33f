import hashlib
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY_PMS, tiny_config
from mcpilco import config
from mcpilco.cli import main, status_lines
from mcpilco.deploy import DeployedPolicy, load_policy, write_exports
from mcpilco.deploy_c import c_header
from mcpilco.experiments.status import run_status
from mcpilco.runs import RunDir
from mcpilco.serve import DataError, make_served, read_trial_file

# A simulated rig in its own process: it reads requests from RUN_DIR/outbox, runs the cart-pole
# (positions measured with noise, the policy fed by the online estimator it was sent), and writes
# each trial to RUN_DIR/inbox as CSV under a temporary name, then renames it. With "bad" it first
# sends trial 1 with a NaN row and waits for the refusal before sending the good file.
RIG = textwrap.dedent(
    """
    import json, os, sys, time
    from pathlib import Path
    import numpy as np
    from mcpilco.deploy import load_policy
    from mcpilco.measurement import measurement_from_dict
    from mcpilco.systems import CARTPOLE_SPEC, make_system

    run, mode = Path(sys.argv[1]), sys.argv[2]
    rng = np.random.default_rng(123)
    trial, deadline = 0, time.time() + 120
    while time.time() < deadline:
        if (run / "outbox" / "done.json").exists():
            sys.exit(0)
        req_path = run / "outbox" / f"trial_{trial:03d}.json"
        if not req_path.exists():
            time.sleep(0.02)
            continue
        req = json.loads(req_path.read_text())
        plant = make_system("cartpole", dt=req["dt"], noise_std=0.0)
        meas = measurement_from_dict(req["estimator"], CARTPOLE_SPEC)
        est = meas.estimator()
        policy = load_policy(run / req["policy"]) if req["kind"] == "policy" else None
        x = np.zeros(4)
        rows = []
        for t in range(req["steps"] + 1):
            y = x[:2] + 3e-3 * rng.standard_normal(2)
            xh = est.reset(y) if t == 0 else est.update(y)
            if t == req["steps"]:
                u = np.zeros(1)
            elif policy is None:
                u = np.asarray(req["inputs"][t])
            else:
                u = policy(xh)
            rows.append([t * req["dt"], *y, *u])
            if t < req["steps"]:
                x = plant.transition(x, plant.clip_input(u))
        target = run / req["data_file"]
        def send(rows):
            tmp = target.with_name("." + target.name + ".tmp")
            body = "\\n".join(",".join(repr(float(v)) for v in r) for r in rows)
            tmp.write_text(",".join(req["columns"]) + "\\n" + body + "\\n")
            os.replace(tmp, target)
        if mode == "bad" and trial == 1:
            bad = [list(r) for r in rows]
            bad[7][1] = float("nan")
            send(bad)
            reason = target.with_name(target.name + ".rejected.txt")
            while not reason.exists():
                time.sleep(0.02)
        send(rows)
        trial += 1
    sys.exit(2)
    """
)


def start_rig(tmp_path: Path, run_dir: Path, mode: str) -> subprocess.Popen:
    script = tmp_path / "rig.py"
    script.write_text(RIG)
    return subprocess.Popen([sys.executable, str(script), str(run_dir), mode])


def tiny_cfg(**over):
    return config.load("cartpole-pms", config.merge(TINY_PMS, over))


def test_serve_loop_with_a_simulated_rig_in_another_process(tmp_path):
    torch.set_num_threads(1)
    cfg = tiny_cfg()
    run = RunDir.create(tmp_path / "run", config.to_toml(cfg))
    rig = start_rig(tmp_path, run.path, "bad")
    seen = []
    try:
        algo = make_served(cfg, run, lambda k, i: seen.append((k, i)), poll_s=0.02, timeout_s=90)
        rows = algo.run()
        assert rig.wait(timeout=30) == 0
    finally:
        if rig.poll() is None:
            rig.kill()
    assert [(r["trial"], r["phase"]) for r in rows] == [
        (0, "explore"),
        (1, "model"),
        (1, "policy"),
        (1, "execute"),
    ]
    # The refused file: moved aside, with the file, row and reason.
    inbox = run.path / "inbox"
    reason = (inbox / "trial_001.csv.rejected.txt").read_text()
    assert "trial_001.csv: row 8: non-finite value in column 'p'" in reason
    assert [i["reason"] for k, i in seen if k == "rejected"] == [reason.strip()]
    # Stored data: the estimate the rig's policy saw, re-computed from the measured positions.
    d = run.read_npz("trial_001/data.npz")
    csv = np.loadtxt(inbox / "trial_001.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(d["states"][:, :2], csv[:, 1:3])
    np.testing.assert_allclose(
        d["states"], algo.loop.chain.measurement.estimator().run(csv[:, 1:3])
    )
    np.testing.assert_allclose(d["inputs"][:, 0], csv[:-1, 3])
    assert np.isnan(d["true_states"]).all()
    # The exported policy is the one optimised in trial 1, and it produced the inputs.
    pol = load_policy(run.path / "outbox" / "policy_001.npz")
    algo.loop.policy.load_state_dict(run.read_torch("trial_001/policy.pt"))
    np.testing.assert_allclose(pol(d["states"][:-1]), algo.loop.policy.act(d["states"][:-1]), 1e-12)
    np.testing.assert_allclose(d["inputs"], pol(d["states"][:-1]), rtol=1e-12)
    # Exploration request: the sinusoids, open loop.
    req = json.loads((run.path / "outbox" / "trial_000.json").read_text())
    assert req["kind"] == "explore" and len(req["inputs"]) == 30
    assert req["columns"] == ["time", "p", "theta", "u"]
    assert (run.path / "outbox" / "done.json").is_file()


def test_cli_serve_times_out_then_resumes(tmp_path):
    out = tmp_path / "run"
    args = ["serve", "cartpole-pms", "--out", str(out), "--poll", "0.02", "-q"]
    over = [
        "--set",
        "trials=1",
        "--set",
        "episode_steps=30",
        "--set",
        "model.fit_iterations=20",
        "--set",
        "policy.num_basis=8",
        "--set",
        "optim.particles=6",
        "--set",
        "optim.max_steps_first=4",
        "--set",
        "optim.min_steps=2",
        "--set",
        "optim.n_s=2",
        "--set",
        "optim.particles_saved=2",
    ]
    assert main([*args, *over, "--timeout", "0.1"]) == 3
    assert (out / "outbox" / "trial_000.json").is_file()
    assert RunDir.open(out).metrics() == []
    st = run_status(out)
    assert (st.state, st.next_phase, st.waiting_for) == (
        "stopped",
        (0, "explore"),
        "inbox/trial_000.csv",
    )
    assert st.refused is None
    assert main([*args, "--timeout", "1"]) == 2  # a preset with an existing run is refused
    _write_csv(out / "inbox" / "trial_000.csv", ["0.0,0.0,nan,0.0", *_good_rows()[1:]])
    assert main(["serve", "--out", str(out), "--poll", "0.02", "--timeout", "0.1", "-q"]) == 3
    assert "row 1" in run_status(out).refused
    assert any("refused: " in line for line in status_lines([out]))
    rig = start_rig(tmp_path, out, "good")
    try:
        assert main(["serve", "--out", str(out), "--poll", "0.02", "--timeout", "90", "-q"]) == 0
        assert rig.wait(timeout=30) == 0
    finally:
        if rig.poll() is None:
            rig.kill()
    phases = [(r["trial"], r["phase"]) for r in RunDir.open(out).metrics()]
    assert phases == [(0, "explore"), (1, "model"), (1, "policy"), (1, "execute")]


def _write_csv(path, rows, header="time,p,theta,u"):
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


def _good_rows(n=31, dt=1 / 30):
    return [f"{t * dt!r},{0.01 * t},{0.02 * t},0.5" for t in range(n)]


def _read(path, steps=30):
    return read_trial_file(path, ["p", "theta"], 1, steps, 1 / 30)


def test_read_good_csv_and_npz(tmp_path):
    t, y, u = _read(_write_csv(tmp_path / "a.csv", _good_rows()))
    assert t.shape == (31,) and y.shape == (31, 2) and u.shape == (30, 1)
    rows = _good_rows()
    rows[-1] = rows[-1].rsplit(",", 1)[0] + ","  # the last input may be empty
    assert _read(_write_csv(tmp_path / "b.csv", rows))[2].shape == (30, 1)
    t, y, u = _read(_write_csv(tmp_path / "c.csv", _good_rows(40)))  # extra samples dropped
    assert t.shape == (31,) and u.shape == (30, 1)
    np.savez(tmp_path / "d.npz", times=t, measurements=y, inputs=u)
    _, y2, _ = _read(tmp_path / "d.npz")
    np.testing.assert_array_equal(y2, y)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda r: r.__setitem__(4, r[4] + ",1.0"), r"row 5: 5 columns, expected 4"),
        (lambda r: r.__setitem__(9, "0.1,0.0,0.0"), r"row 10: 3 columns, expected 4"),
        (lambda r: r.__setitem__(3, "0.0,0.0,0.0,0.0"), r"row 4: time stamp 0 does not increase"),
        (lambda r: r.__setitem__(12, "0.4,nan,0.0,1.0"), r"row 13: non-finite value in .*'p'"),
        (lambda r: r.__setitem__(12, "0.4,0.0,0.0,inf"), r"row 13: non-finite value in .*'u'"),
        (lambda r: r.__setitem__(2, "0.06,abc,0.0,1.0"), r"row 3: column 'p': not a number"),
        (lambda r: r.__setitem__(5, "0.1666,,0.0,1.0"), r"row 6: column 'p': not a number"),
        (lambda r: r.__delitem__(slice(10, None)), r"row 10: trial ends after 9 steps; expe"),
    ],
)
def test_bad_csv_refused_with_file_row_and_reason(tmp_path, edit, match):
    rows = _good_rows()
    edit(rows)
    path = _write_csv(tmp_path / "trial_001.csv", rows)
    with pytest.raises(DataError, match=match) as e:
        _read(path)
    assert str(path) in str(e.value)


def test_bad_header_sampling_time_and_npz_refused(tmp_path):
    with pytest.raises(DataError, match="header"):
        _read(_write_csv(tmp_path / "h.csv", _good_rows(), header="time,theta,p,u"))
    with pytest.raises(DataError, match="median sampling interval"):
        _read(_write_csv(tmp_path / "s.csv", _good_rows(dt=0.05)))
    np.savez(tmp_path / "n.npz", times=np.arange(31) / 30, measurements=np.zeros((31, 3)))
    with pytest.raises(DataError, match="missing arrays"):
        _read(tmp_path / "n.npz")
    y = np.zeros((31, 2))
    y[20, 1] = np.nan
    np.savez(tmp_path / "m.npz", times=np.arange(31) / 30, measurements=y, inputs=np.zeros(30))
    with pytest.raises(DataError, match=r"row 21: non-finite value in column 'theta'"):
        _read(tmp_path / "m.npz")
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(DataError, match="unknown file type"):
        _read(tmp_path / "x.txt")


def _snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_refused_file_touches_nothing_stored(tmp_path):
    cfg = tiny_cfg()
    run = RunDir.create(tmp_path / "run", config.to_toml(cfg))
    algo = make_served(cfg, run, timeout_s=0)
    good = _write_csv(tmp_path / "good.csv", _good_rows())
    algo.ingest(0, "explore", good)
    before = _snapshot(run.path)
    rows = _good_rows()
    rows[3] = "0.0,0.0,0.0,0.0"
    bad = _write_csv(tmp_path / "trial_000.csv", rows)
    with pytest.raises(DataError, match="row 4"):
        algo.ingest(0, "explore", bad)
    assert _snapshot(run.path) == before
    assert [r["phase"] for r in run.metrics()] == ["explore"]


# Serve writes the C header through the export code path.
def test_serve_outbox_has_the_c_header(tmp_path):
    from mcpilco.serve import make_served

    cfg = tiny_config("cartpole-pms", success="none", dtype="float64", optim={"solved_stop": 0.0})
    run = RunDir.create(tmp_path / "run", config.to_toml(cfg))
    algo = make_served(cfg, run, poll_s=0.01, timeout_s=0.0)
    algo.outbox.mkdir()
    with pytest.raises(TimeoutError):
        algo.loop._execute(1)  # writes the policy and the request, then gives up waiting
    req = json.loads((algo.outbox / "trial_001.json").read_text())
    assert req.get("policy_header") == "outbox/policy_001.h"
    header = (run.path / req["policy_header"]).read_text()
    assert header == c_header(DeployedPolicy(algo.loop.policy.export()))
    export = tmp_path / "export"
    export.mkdir()
    names = [p.name for p in write_exports(export, algo.loop.policy.export())]
    assert names == ["policy.npz", "policy.json", "policy.h"]
    assert (export / "policy.h").read_text() == header
    got = load_policy(run.path / req["policy"])(np.array([0.1, 3.0, -0.2, 0.5]))
    np.testing.assert_allclose(got, algo.loop.policy.act(np.array([0.1, 3.0, -0.2, 0.5])), 1e-12)
