import json

import numpy as np
import pytest

from mcpilco import runs
from mcpilco.runs import TRACE, RunDir, RunExistsError, atomic_write_bytes, particles_file


def test_run_paths_spell_the_documented_layout(tmp_path):
    """Every run path comes from mcpilco.runs; these are the names docs/runs.md documents."""
    assert runs.trial_dir(7) == "trial_007" and runs.trial_dir(1234) == "trial_1234"
    assert runs.trial_number("trial_007") == 7 and runs.trial_number("trial_1234") == 1234
    assert runs.trial_number("trial_x") is None and runs.trial_number("figures") is None
    want = {
        runs.data_file: "data.npz",
        runs.model_file: "model.pt",
        runs.policy_file: "policy.pt",
        runs.trace_file: "optim.jsonl",
        runs.particles_file: "particles.npz",
        runs.checkpoint_file: "optim_state.pt",
    }
    for fn, name in want.items():
        assert fn(3) == f"trial_003/{name}" == runs.trial_file(3, name)
    assert runs.inbox_file(2, ".csv") == "inbox/trial_002.csv"
    assert runs.outbox_file(2) == "outbox/trial_002.json"
    run = RunDir.create(tmp_path / "r", "a = 1\n")
    assert runs.is_run(run.path) and not runs.is_run(tmp_path)
    assert run.config_path == run.path / "config.toml"
    assert run.metrics_path == run.path / "metrics.jsonl"
    assert run.figures_dir == run.path / "figures"
    assert run.trial_path(4) == run.path / "trial_004"
    assert run.trial_path(4, "model.pt") == run.path / "trial_004" / "model.pt"
    for k in (2, 0, 11):
        run.write_npz(runs.data_file(k), x=np.zeros(1))
    run.write_torch(runs.model_file(1), {})
    assert run.trials_with(runs.DATA) == [0, 2, 11] and run.trials_with(runs.MODEL) == [1]


def test_create_refuses_existing_run(tmp_path):
    RunDir.create(tmp_path / "r", "a = 1\n")
    with pytest.raises(RunExistsError, match="never overwritten"):
        RunDir.create(tmp_path / "r", "a = 2\n")
    assert (tmp_path / "r" / "config.toml").read_text() == "a = 1\n"


def test_create_accepts_empty_dir(tmp_path):
    (tmp_path / "r").mkdir()
    RunDir.create(tmp_path / "r", "a = 1\n")


def test_atomic_write_leaves_no_temporary(tmp_path):
    p = tmp_path / "f.bin"
    atomic_write_bytes(p, b"hello")
    atomic_write_bytes(p, b"world")
    assert p.read_bytes() == b"world"
    assert [q.name for q in tmp_path.iterdir()] == ["f.bin"]


def test_checksums_detect_alteration(tmp_path):
    run = RunDir.create(tmp_path / "r", "")
    run.write_npz("trial_000/data.npz", states=np.ones((3, 2)))
    assert run.read_npz("trial_000/data.npz")["states"].shape == (3, 2)
    sums = json.loads((tmp_path / "r" / "checksums.json").read_text())
    assert "trial_000/data.npz" in sums
    run.write_bytes("x.txt", b"1")
    (tmp_path / "r" / "x.txt").write_bytes(b"2")
    with pytest.raises(ValueError, match="does not match the checksum"):
        run.verify("x.txt")


def test_phases_and_nan_in_metrics(tmp_path):
    run = RunDir.create(tmp_path / "r", "")
    run.finish_phase({"trial": 0, "phase": "explore", "cost": float("nan")})
    run.finish_phase({"trial": 1, "phase": "model"})
    assert run.finished() == {(0, "explore"), (1, "model")}
    assert run.metrics()[0]["cost"] is None


def test_open_requires_config(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        RunDir.open(tmp_path)


def test_a_second_writer_is_refused_and_a_killed_writer_frees_the_run(tmp_path):
    import signal
    import subprocess
    import sys

    from mcpilco.runs import RunInUseError

    run = RunDir.create(tmp_path / "run", "seed = 1\n")
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from mcpilco.runs import RunDir\n"
            "with RunDir.open(sys.argv[1]).lock():\n"
            "    print('locked', flush=True); time.sleep(60)",
            str(run.path),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunInUseError, match=f"pid {holder.pid}"):
            with run.lock():
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with run.lock():  # the kernel released the dead writer's lock
        pass
    with run.lock():  # and the lock is free again after a with block
        pass


@pytest.mark.parametrize("save_trace", [False, True])
def test_lean_run_directory(tmp_path, save_trace):
    """A finished run keeps what resume, eval, export, report and animate read: the trace only
    on request, the saved particles in float32, every npz compressed."""
    from conftest import TINY
    from mcpilco import config
    from mcpilco.algorithms.mcpilco import MCPILCO

    cfg = config.load("pendulum", config.merge(TINY, {"optim": {"save_trace": save_trace}}))
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    MCPILCO(cfg, run).run()
    for k in (1, 2):
        assert run.trial_path(k, TRACE).is_file() == save_trace
        p = run.read_npz(particles_file(k))
        assert p["states"].dtype == np.float32 and p["inputs"].dtype == np.float32
        assert p["states"].shape[1] == TINY["optim"]["particles_saved"]
    with np.load(run.path / "trial_001/data.npz") as z:
        assert z.zip.infolist()[0].compress_type != 0  # deflated
    rows = [m for m in run.metrics() if m["phase"] == "policy"]
    assert all(m["steps"] > 0 and m["code"].startswith("mcpilco ") for m in rows)
