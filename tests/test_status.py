import json
import shutil

import pytest

from mcpilco import config
from mcpilco.algorithms.mcpilco import MCPILCO
from mcpilco.cli import _clock, _sweep_line, main, status_lines
from mcpilco.experiments import sweep as sweep_mod
from mcpilco.experiments.status import PROC_LOCKS, lock_holder, run_status, statuses
from mcpilco.runs import RunDir, read_jsonl
from test_sweep import TINY


class Stop(Exception):
    pass


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    """A sweep with a finished seed 0, seed 1 stopped after its trial-1 model phase and seed 2
    failed (an error.txt)."""
    out = tmp_path_factory.mktemp("status") / "sw"
    sweep_mod.sweep("pendulum", 1, out, TINY)
    cfg = config.load("pendulum", {**TINY, "seed": 1})

    def crash(kind, info):
        if kind == "phase_end" and info["phase"] == "model":
            raise Stop

    with pytest.raises(Stop):
        MCPILCO(cfg, RunDir.create(out / "seed_001", config.to_toml(cfg)), crash).run()
    shutil.copytree(out / "seed_001", out / "seed_002")
    text = (out / "seed_002" / "config.toml").read_text().replace("seed = 1", "seed = 2")
    RunDir(out / "seed_002").rewrite_bytes("config.toml", text.encode())  # checksum recorded
    (out / "seed_002" / "error.txt").write_text("Traceback ...\nRuntimeError: boom on seed 2\n")
    return out


def test_states_costs_and_next_phase(sweep_dir):
    done, stopped, failed = statuses(sweep_dir)
    rows = read_jsonl(sweep_dir / "seed_000" / "metrics.jsonl")
    real = [r for r in rows if r["phase"] in ("explore", "execute")]
    assert done.state == "done" and done.next_phase is None and done.seed == 0
    assert done.name == "pendulum" and done.planned == 2
    assert done.cost == [r["cost"] for r in real]
    assert done.success == [bool(r["success"]) for r in real]
    assert done.seconds == pytest.approx(sum(r["seconds"] for r in rows))
    assert done.solved_by == next((r["trial"] for r in real if r["success"]), None)
    assert stopped.state == "stopped" and stopped.seed == 1
    assert stopped.next_phase == (1, "policy") and len(stopped.cost) == 1
    assert stopped.error is None and stopped.writer is None
    assert failed.state == "failed" and failed.error == "RuntimeError: boom on seed 2"
    # a run directory given directly is the one run; a folder of sweeps gives all their runs
    assert [s.path for s in statuses(sweep_dir / "seed_001")] == [stopped.path]
    assert [s.path for s in statuses(sweep_dir.parent)] == [done.path, stopped.path, failed.path]


@pytest.mark.skipif(not PROC_LOCKS.exists(), reason="needs /proc/locks (Linux)")
def test_a_run_whose_lock_is_held_is_running(sweep_dir):
    import os

    run = RunDir.open(sweep_dir / "seed_002")
    with run.lock():
        st = run_status(run.path)
        assert st.state == "running" and st.writer == os.getpid() and st.error is None
    assert run_status(run.path).state == "failed"  # released: the recorded error shows again
    assert lock_holder(sweep_dir / "seed_000") is None


def test_without_proc_locks_an_unfinished_run_is_unfinished(sweep_dir, tmp_path):
    st = run_status(sweep_dir / "seed_001", locks=tmp_path / "no-such-file")
    assert st.state == "unfinished" and st.writer is None
    assert run_status(sweep_dir / "seed_000", locks=tmp_path / "no-such-file").state == "done"


def test_cli_table_and_json(sweep_dir, capsys):
    lines = status_lines([sweep_dir])
    assert lines[0].split()[:3] == ["run", "state", "trials"]
    assert lines[1].startswith("sw/seed_000") and " done " in lines[1]
    assert "trial 1 policy" in lines[2] and "stopped" in lines[2]
    assert "failed" in lines[3] and "error: RuntimeError: boom on seed 2" in lines[4]
    assert lines[-1].startswith(f"{sweep_dir}: 3 runs, 1 done (")
    took = run_status(sweep_dir / "seed_000").seconds  # the one done run
    # what the two others lack of the median, in time of one worker
    rest = sum(max(took - run_status(sweep_dir / s).seconds, 0) for s in ("seed_001", "seed_002"))
    # tiny runs: a stopped one can take as long as the done one, and then no estimate is shown
    estimate = f", so the rest needs about {_clock(rest)} of one worker" if rest > 0 else ""
    assert lines[-1].endswith(
        f"0 running, 1 stopped, 1 failed or unfinished; a done run took {_clock(took)} (median)"
        + estimate
    )
    assert main(["status", str(sweep_dir), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert [g["state"] for g in got] == ["done", "stopped", "failed"]
    assert got[1]["next_phase"] == [1, "policy"]


def test_bad_folders_are_named(tmp_path, capsys):
    assert main(["status", str(tmp_path / "missing")]) == 2
    assert "missing: no such run or sweep directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["status", str(tmp_path / "empty")]) == 2
    assert "empty: holds no runs" in capsys.readouterr().err


def test_progress_of_a_running_phase(tmp_path, monkeypatch):
    import mcpilco.algorithms.mcpilco as algo_mod

    monkeypatch.setattr(algo_mod, "PROGRESS_EVERY_S", 0.0)  # a record at every step
    monkeypatch.setattr(algo_mod, "CHECKPOINT_EVERY_S", 0.0)  # and a checkpoint after it
    cfg = config.load("pendulum", {**TINY, "seed": 0})
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    seen = []

    def events(kind, info):
        if kind == "optim_step" and info["step"] == 3:  # the record of step 2 is on disk
            seen.extend([run_status(run.path), status_lines([run.path])])

    MCPILCO(cfg, run, events).run()
    st, lines = seen
    assert st.state in ("running", "unfinished") and st.next_phase == (1, "policy")
    # the checkpoint's rewrite of the record keeps the step and cost
    assert st.progress["step"] == 2 and "checkpoint" in st.progress and st.max_steps == 10
    assert "trial 1 policy (step 3/10, cost " in lines[1] and ", checkpoint " in lines[1]
    done = run_status(run.path)
    assert done.state == "done" and done.progress is None
    assert not (run.path / ".progress.json").exists()  # removed when the run finished
    assert ".progress.json" not in RunDir.open(run.path).checksums()


def test_sweep_line_estimates_the_rest_from_the_median_done_run(sweep_dir):
    import dataclasses

    done, stopped, failed = statuses(sweep_dir)
    sts = [
        dataclasses.replace(done, seconds=600.0),
        dataclasses.replace(stopped, seconds=100.0),
        dataclasses.replace(failed, seconds=700.0),  # past the median: lacks nothing
    ]
    line = _sweep_line(sweep_dir, sts)
    assert line.endswith(
        "a done run took 0:10:00 (median), so the rest needs about 0:08:20 of one worker"
    )
    sts[1] = dataclasses.replace(stopped, seconds=650.0)
    assert _sweep_line(sweep_dir, sts).endswith("a done run took 0:10:00 (median)")
