"""Concurrency: nothing touches a run's files before its lock is held; of two simultaneous
creations one wins and the other says that another process created the run."""

import os
import subprocess
import sys
import textwrap

import pytest

from mcpilco.cli import main
from mcpilco.runs import RunDir, RunExistsError

# Holds the lock of a run directory (as a writer does) until its stdin closes.
HOLDER = textwrap.dedent(
    """
    import sys
    from mcpilco.runs import RunDir
    run = RunDir(sys.argv[1])
    with run.lock():
        print("held", flush=True)
        sys.stdin.read()
    """
)


def _hold(path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    p = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert p.stdout.readline().strip() == "held"
    return p


def _files(path):
    return sorted(p.name for p in path.iterdir())


def test_refused_run_leaves_the_writers_temporaries_alone(tiny_run, tiny_config_file, capsys):
    tmp = tiny_run / "trial_002" / ".model.pt.abc123.tmp"
    tmp.write_bytes(b"half")
    top = tiny_run / ".checksums.json.x1.tmp"
    top.write_bytes(b"half")
    holder = _hold(tiny_run)
    try:
        before = _files(tiny_run)
        assert main(["run", "--config", str(tiny_config_file), "--out", str(tiny_run), "-q"]) == 2
        err = capsys.readouterr().err
        assert f"another process (pid {holder.pid}) created this run" in err
        assert _files(tiny_run) == before and tmp.exists() and top.exists()
        assert holder.poll() is None  # the writer lives on
    finally:
        holder.stdin.close()
        holder.wait(10)


def test_creation_in_progress_elsewhere_is_refused_untouched(tmp_path):
    out = tmp_path / "new"
    out.mkdir()
    holder = _hold(out)  # another process creating the run: lock held, only temporaries
    try:
        tmp = out / ".config.toml.k9.tmp"
        tmp.write_bytes(b"half")
        with pytest.raises(RunExistsError, match="another process created this run"):
            RunDir.create(out, "seed = 0\n")
        assert tmp.exists() and not (out / "config.toml").exists()
    finally:
        holder.stdin.close()
        holder.wait(10)
    # once that process is gone (killed mid-creation), the folder counts as empty
    RunDir.create(out, "seed = 0\n")
    assert not tmp.exists() and (out / "config.toml").is_file()


def test_a_folder_with_other_files_is_refused_without_a_lock_file(tmp_path):
    out = tmp_path / "notes"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    with pytest.raises(RunExistsError, match="already exists and is not empty"):
        RunDir.create(out, "seed = 0\n")
    assert _files(out) == ["mine.txt"]


def test_two_simultaneous_runs_one_wins(tmp_path, tiny_config_file):
    out = tmp_path / "race"
    cfg_file = tmp_path / "explore-only.toml"  # exploration only: the race is about creation
    cfg_file.write_text(tiny_config_file.read_text().replace("trials = 2", "trials = 0", 1))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [
        sys.executable,
        "-m",
        "mcpilco.cli",
        "run",
        "--config",
        str(cfg_file),
        "--out",
        str(out),
        "-q",
    ]
    procs = [
        subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    results = [(p.wait(300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    (loser,) = [err for rc, err in results if rc == 2]
    assert "another process" in loser or "already exists" in loser
    assert "created this run" in loser or "already exists and is not empty" in loser
    RunDir.open(out)  # the winner's run verifies
