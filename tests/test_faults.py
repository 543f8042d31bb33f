"""Fault injection: SIGKILL at many points of a run, then `mcpilco resume`.

Every kill happens in a real child process (``os.fork`` of the test process, so torch is
imported once) that runs ``mcpilco run`` through :func:`mcpilco.cli.main`; the deterministic
points come from :mod:`mcpilco.faults` (``MCPILCO_FAULT``), the random ones from a SIGKILL sent
by the test after a random delay. After each kill ``mcpilco resume`` (again
:func:`mcpilco.cli.main`, in a child) must finish the run, and then

* every file of the run directory has a checksum in ``checksums.json`` that matches, and no
  temporary file is left,
* the files of every phase finished before the kill are byte-identical after the resume,
* every result (metrics, data, model, policy, particles, optimisation trace) equals that of the
  uninterrupted run with the same seed.

The default selection covers 55 kill points (each atomic write once, stages rotating, plus model
fitting, policy optimisation and random times); ``-m slow`` adds every write at every stage.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY
from mcpilco import config, faults
from mcpilco.runs import NOT_RECORDED, RunDir, is_temporary, trial_file

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")

FIT_ITERS = TINY["model"]["fit_iterations"]
OPTIM_STEPS = TINY["optim"]["max_steps"]
PHASE_FILES = {
    "explore": ("data.npz",),
    "execute": ("data.npz",),
    "model": ("model.pt",),
    "policy": ("particles.npz", "policy.pt"),  # optim.jsonl only with optim.save_trace
}


def _child(argv: list[str], spec: str | None) -> int:
    """Run ``mcpilco ARGV`` in a forked child with fault points ``spec``; returns its pid."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover - child
        rc = 99
        try:
            from mcpilco.cli import main

            faults.configure(spec)
            rc = main(argv)
        except BaseException:
            import traceback

            traceback.print_exc()
        finally:
            os._exit(rc)
    return pid


def _wait(pid: int) -> int:
    """Exit code, or minus the signal number that ended the child."""
    _, status = os.waitpid(pid, 0)
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


def _cli(argv: list[str], spec: str | None = None) -> int:
    return _wait(_child(argv, spec))


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("faults")
    cfg_file = base / "tiny.toml"
    cfg_file.write_text(config.to_toml(config.load("pendulum", TINY)))
    ref = base / "ref"
    from mcpilco.cli import main

    # In this process, so that the forked children start with torch and matplotlib warmed up.
    assert main(["run", "--config", str(cfg_file), "--out", str(base / "warm"), "-q"]) == 0
    t0 = time.perf_counter()
    assert _cli(["run", "--config", str(cfg_file), "--out", str(ref), "-q"]) == 0
    seconds = time.perf_counter() - t0
    return base, cfg_file, ref, seconds


def finished_files(run: Path) -> dict[str, str]:
    """SHA-256 of the files of every finished phase (and config.toml)."""
    out = {}
    if (run / "config.toml").is_file():
        out["config.toml"] = _sha(run / "config.toml")
    if not (run / "metrics.jsonl").is_file():
        return out
    for row in RunDir(run).metrics():
        for name in PHASE_FILES[row["phase"]]:
            rel = trial_file(row["trial"], name)
            out[rel] = _sha(run / rel)
    return out


def assert_valid(run: Path) -> None:
    sums = RunDir(run).checksums()
    files = {
        p.relative_to(run).as_posix()
        for p in run.rglob("*")
        if p.is_file() and p.relative_to(run).parts[0] != "figures" and p.name not in NOT_RECORDED
    }
    assert not [f for f in files if is_temporary(Path(f))], files
    # metrics.jsonl is the commit record (rewritten atomically per phase): it must parse, with
    # one line per phase; every other file has a checksum recorded when it was written.
    rows = RunDir(run).metrics()
    assert len({(r["trial"], r["phase"]) for r in rows}) == len(rows)
    assert files - {"checksums.json", "metrics.jsonl"} == set(sums), "every file has a checksum"
    for rel, want in sums.items():
        assert _sha(run / rel) == want, rel
    for png in (run / "figures").glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png


def _same(a, b, where: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    elif torch.is_tensor(a):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b, equal_nan=True), where
    else:
        assert a == b, where


def assert_same_result(run: Path, ref: Path) -> None:
    a, b = RunDir(run), RunDir(ref)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]  # noqa: E731
    assert strip(a.metrics()) == strip(b.metrics())
    assert (run / "config.toml").read_bytes() == (ref / "config.toml").read_bytes()
    assert set(a.checksums()) == set(b.checksums())
    for rel in b.checksums():
        if rel.endswith(".npz"):
            _same(a.read_npz(rel), b.read_npz(rel), rel)
        elif rel.endswith(".pt"):
            _same(a.read_torch(rel), b.read_torch(rel), rel)
        elif rel.endswith(".jsonl") and rel != "metrics.jsonl":
            assert (run / rel).read_bytes() == (ref / rel).read_bytes(), rel


def kill_and_resume(setup, name: str, spec: str) -> None:
    """``mcpilco run`` killed at ``spec``, then ``mcpilco resume`` (or a fresh ``run`` when the
    kill came before config.toml existed), then every check."""
    base, cfg_file, ref, _ = setup
    run = base / name
    rc = _cli(["run", "--config", str(cfg_file), "--out", str(run), "-q"], spec)
    assert rc == -signal.SIGKILL, f"{spec}: the fault point was not reached (exit {rc})"
    before = finished_files(run)
    if (run / "config.toml").is_file():
        rc = _cli(["resume", str(run), "-q"])
    else:  # killed while creating the run: nothing to resume, the same command starts it
        rc = _cli(["run", "--config", str(cfg_file), "--out", str(run), "-q"])
    assert rc == 0, spec
    assert_valid(run)
    after = finished_files(run)
    assert {k: after[k] for k in before} == before, f"{spec}: finished phases changed"
    assert_same_result(run, ref)


def count_writes(setup) -> int:
    ref = setup[2]
    # One write per file, one per checksum record, one per metrics line (config.toml first),
    # then the figures the CLI draws at the end.
    rows = len(RunDir(ref).metrics())
    files = len(RunDir(ref).checksums())
    figures = len(list((ref / "figures").glob("*.png")))
    return files * 2 + rows + figures


def write_points(setup, all_stages: bool) -> list[str]:
    n = count_writes(setup)
    stages = faults.WRITE_STAGES
    if all_stages:
        return [f"write:{k}:{s}" for k in range(1, n + 1) for s in stages]
    return [f"write:{k}:{stages[k % 3]}" for k in range(1, n + 1)]


FIT_POINTS = [f"fit:{k}" for k in (1, FIT_ITERS // 2, FIT_ITERS + 1, 2 * FIT_ITERS)]
OPTIM_POINTS = [f"optim:{k}" for k in (1, OPTIM_STEPS, OPTIM_STEPS + 2, 2 * OPTIM_STEPS)]
N_RANDOM = 12


def test_reference_run_is_valid_and_write_count_matches(setup):
    _, _, ref, _ = setup
    assert_valid(ref)
    n = count_writes(setup)
    assert n == 30  # 10 files, 10 checksum records, 7 metrics lines, 3 figures (no trace)
    # The last write exists, one more does not.
    base, cfg_file, _, _ = setup
    rc = _cli(
        ["run", "--config", str(cfg_file), "--out", str(base / "count"), "-q"],
        f"write:{n + 1}:before",
    )
    assert rc == 0
    assert_same_result(base / "count", ref)


def test_kill_points_then_resume(setup):
    """55 kill points: every write once, model fitting, policy optimisation, random times."""
    points = write_points(setup, all_stages=False) + FIT_POINTS + OPTIM_POINTS
    for i, spec in enumerate(points):
        kill_and_resume(setup, f"k{i:03d}", spec)
    kills = random_kills(setup, N_RANDOM)
    assert kills >= N_RANDOM
    assert len(points) + kills >= 50


def random_kills(setup, n: int, seed: int = 0) -> int:
    """SIGKILL from outside at a random time, resume (killed again at random until it finishes
    by itself), check; as many runs as it takes to kill ``n`` processes. Returns the kills."""
    base, cfg_file, ref, seconds = setup
    rng = random.Random(seed)
    kills = 0
    for i in range(4 * n):
        if kills >= n:
            break
        run = base / f"rand{i:03d}"
        argv = ["run", "--config", str(cfg_file), "--out", str(run), "-q"]
        for _attempt in range(20):
            pid = _child(argv, None)
            time.sleep(rng.uniform(0.05, 1.0) * seconds)
            os.kill(pid, signal.SIGKILL)
            rc = _wait(pid)
            if rc == 0:  # finished before the signal came
                break
            assert rc == -signal.SIGKILL
            kills += 1
            if (run / "config.toml").is_file():
                argv = ["resume", str(run), "-q"]
        else:
            rc = _cli(argv)
        assert rc == 0
        assert_valid(run)
        assert_same_result(run, ref)
    return kills


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("MCPILCO_EXHAUSTIVE") != "1", reason="exhaustive: set MCPILCO_EXHAUSTIVE=1"
)
def test_every_write_at_every_stage(setup):
    """Every write at every stage, every fitting iteration, every optimisation step (131)."""
    points = write_points(setup, all_stages=True)
    points += [f"fit:{k}" for k in range(1, 2 * FIT_ITERS + 1)]
    points += [f"optim:{k}" for k in range(1, 2 * OPTIM_STEPS + 1)]
    for i, spec in enumerate(points):
        kill_and_resume(setup, f"x{i:03d}", spec)


def test_fault_spec_is_validated():
    assert faults.parse("write:3:after, fit:2") == [
        faults.FaultPoint("write", 3, "after"),
        faults.FaultPoint("fit", 2),
    ]
    for bad in ("write:3", "write:x:after", "fit:0", "nope:1", "fit:1:after"):
        with pytest.raises(ValueError, match="MCPILCO_FAULT"):
            faults.parse(bad)


def test_metrics_rows_name_their_files(setup):
    # Sanity of the bookkeeping the checks above rely on: every finished phase's files exist.
    _, _, ref, _ = setup
    rows = RunDir(ref).metrics()
    assert {r["phase"] for r in rows} == set(PHASE_FILES)
    assert json.loads((ref / "checksums.json").read_text()).keys() >= finished_files(ref).keys()
