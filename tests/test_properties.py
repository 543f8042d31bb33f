"""Property-based tests (hypothesis): bad configs and data files are either accepted and
validated or refused with an error naming the field, file or index; never a traceback."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import shutil
import tomllib
import typing
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcpilco import config
from mcpilco.cli import _load_config, build_parser, main
from mcpilco.config import CHOICES, RANGES, ConfigError, ExperimentConfig
from mcpilco.deploy import DeployedPolicy, load_policy
from mcpilco.runs import RunDir, trial_file

SETTINGS = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def field_paths(cls: type = ExperimentConfig, prefix: str = "") -> dict[str, typing.Any]:
    """Every leaf field of the config: dotted path -> annotation."""
    out: dict[str, typing.Any] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out.update(field_paths(tp, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = tp
    return out


PATHS = field_paths()
NAMES = sorted(PATHS)

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.integers(-3, 5),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-320, 1e308, -1e308, 0.5, 1.5, 10.0]),
    st.text(max_size=6),
    st.sampled_from(sorted({c for cs in CHOICES.values() for c in cs})),
)
values = st.one_of(
    scalars,
    st.lists(scalars, max_size=4),
    st.dictionaries(st.text(max_size=4), scalars, max_size=3),
)


@st.composite
def partial_configs(draw) -> dict:
    """A nested dict of some real fields (random or plausible values) and some unknown ones."""
    data: dict = {}
    for path in draw(st.lists(st.sampled_from(NAMES), max_size=5, unique=True)):
        lo_hi = RANGES.get(path)
        if lo_hi is not None and draw(st.booleans()):
            lo, hi, _ = lo_hi
            edges = [x for x in (lo, hi, (lo or 0) - 1, (hi or 1e9) + 1) if x is not None]
            v = draw(st.sampled_from(edges))
        else:
            v = draw(values)
        d = data
        *head, leaf = path.split(".")
        for h in head:
            d = d.setdefault(h, {})
        d[leaf] = v
    if draw(st.booleans()):
        data.setdefault(draw(st.text(min_size=1, max_size=6)), draw(values))
    if draw(st.booleans()) and isinstance(data.get("optim"), dict):
        data["optim"][draw(st.text(min_size=1, max_size=5))] = draw(values)
    return data


def check_refusal(e: ConfigError, data) -> None:
    msg = str(e)
    assert "\n" not in msg, msg
    if not isinstance(data, dict):
        return
    starts = [(f"{k}:", f"{k}.", f"{k}[", f"{k!r}:") for k in data]
    assert any(msg.startswith(s) for s in starts), (msg, data)


def check_accepted(cfg: ExperimentConfig) -> None:
    flat = config.flatten(cfg.to_dict())
    for path, allowed in CHOICES.items():
        assert flat[path] in allowed
    for path, (lo, hi, incl) in RANGES.items():
        v = flat[path]
        assert isinstance(v, int | float) and math.isfinite(v)
        assert (v >= lo if incl else v > lo) if lo is not None else True
        assert v <= hi if hi is not None else True
    # What a run directory records must load back to the same config (resume depends on it).
    text = config.to_toml(cfg)
    assert config.from_dict(tomllib.loads(text)) == cfg


@SETTINGS
@given(partial_configs())
def test_from_dict_accepts_and_validates_or_names_the_field(data):
    try:
        cfg = config.from_dict(data)
    except ConfigError as e:
        check_refusal(e, data)
    else:
        check_accepted(cfg)


@SETTINGS
@given(st.one_of(st.none(), st.integers(), st.text(), st.lists(st.integers())))
def test_from_dict_refuses_non_tables(data):
    with pytest.raises(ConfigError, match="must be a table"):
        config.from_dict(data)


@SETTINGS
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_load_of_arbitrary_toml_bytes(tmp_path, blob):
    p = tmp_path / "c.toml"
    p.write_bytes(blob)
    try:
        config.load(p)
    except ConfigError as e:
        assert str(e).startswith(("c.toml:", str(p))), str(e)
        assert "\n" not in str(e)


set_keys = st.one_of(st.sampled_from(NAMES), st.text(max_size=12))
set_values = st.one_of(
    st.text(max_size=12),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "[1, 2]", "{a = 1}", "true", "1979-05-27"]),
    st.integers(-(2**65), 2**65).map(str),
    st.floats(allow_nan=True).map(repr),
)


@SETTINGS
@given(st.lists(st.tuples(set_keys, set_values), min_size=1, max_size=3))
def test_cli_set_accepts_or_exits_2_with_one_line(tmp_path, capsys, items):
    argv = ["run", "pendulum", *[f"--set={k}={v}" for k, v in items]]
    try:
        _load_config(build_parser().parse_args(argv))
    except ConfigError:
        out = tmp_path / "out"
        assert main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("mcpilco: config error: ") and err.count("\n") == 1, err
        assert not out.exists()


def test_component_refusals_leave_no_run_directory(tmp_path, capsys):
    cases = {
        "initial.mean=[1.0, 2.0, 3.0]": "initial.mean",
        "cost.params={l_theta = 0.0}": "cost.params",
        'cost.params={l_theta = "x"}': "cost.params",
        "cost.params={nope = 1}": "nope",
        "episode_steps=5": "episode_steps",
        'system.params={m = "heavy"}': "system.params.m",
        "system.params={mass_typo = 1.0}": "system.params.mass_typo",
    }
    for i, (item, field) in enumerate(cases.items()):
        out = tmp_path / f"r{i}"
        assert main(["run", "pendulum", f"--set={item}", "--out", str(out)]) == 2, item
        err = capsys.readouterr().err
        assert field in err and err.count("\n") == 1, (item, err)
        assert not out.exists(), item


# -- data files -------------------------------------------------------------------------------
TINY = {
    "trials": 1,
    "episode_steps": 10,
    "success": "none",
    "model": {"fit_iterations": 5},
    "policy": {"num_basis": 3},
    "optim": {"particles": 3, "max_steps_first": 3, "min_steps": 1, "n_s": 1},
}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("props") / "run"
    cfg = config.load("pendulum", TINY)
    cfg_file = write_cfg(path.parent, cfg)
    assert main(["run", "--config", str(cfg_file), "--out", str(path), "-q"]) == 0
    return path


def write_cfg(folder: Path, cfg) -> Path:
    p = folder / "tiny.toml"
    p.write_text(config.to_toml(cfg))
    return p


arrays = st.one_of(
    st.builds(np.zeros, st.tuples(st.integers(0, 12), st.integers(0, 4))),
    st.builds(np.zeros, st.tuples(st.integers(0, 12))),
    st.builds(np.zeros, st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 3))),
    st.just(np.array("text")),
    st.just(np.array([["a", "b"]] * 11)),
    st.just(np.zeros((11, 2), dtype=complex)),
    st.just(np.ones((11, 2), dtype=bool)),
)


@st.composite
def damaged_data(draw, states: np.ndarray, inputs: np.ndarray) -> dict:
    d = {"states": states.copy(), "inputs": inputs.copy()}
    what = draw(st.sampled_from(["nan", "inf", "shape", "drop", "extra", "dtype"]))
    key = draw(st.sampled_from(["states", "inputs"]))
    if what in ("nan", "inf"):
        a = d[key].astype(float)
        idx = (draw(st.integers(0, a.shape[0] - 1)), draw(st.integers(0, a.shape[1] - 1)))
        a[idx] = np.nan if what == "nan" else -np.inf
        d[key] = a
    elif what in ("shape", "dtype"):
        d[key] = draw(arrays)
    elif what == "drop":
        del d[key]
    else:
        d["extra"] = draw(arrays)
    return d


def _valid(arrays: dict, s_shape: tuple, u_shape: tuple) -> bool:
    """What resume must accept: both arrays, right shapes, finite real numbers."""
    for key, shape in (("states", s_shape), ("inputs", u_shape)):
        a = arrays.get(key)
        if a is None or a.shape != shape or a.dtype.kind not in "iuf":
            return False
        if not np.isfinite(a).all():
            return False
    return True


def _npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data(), record=st.booleans())
def test_resume_with_damaged_trial_data(finished_run, tmp_path_factory, capsys, data, record):
    """A data.npz replaced by damaged arrays: with a stale checksum the run refuses it as
    altered; with its checksum recorded (data imported from elsewhere) resume validates it."""
    run_path = tmp_path_factory.mktemp("d") / "run"
    shutil.copytree(finished_run, run_path)
    run = RunDir(run_path)
    # Keep only the exploration phase, so that resume must read trial 0's data.
    (run_path / "metrics.jsonl").write_text(json.dumps(run.metrics()[0]) + "\n")
    orig = run.read_npz("trial_000/data.npz")
    arrays = data.draw(damaged_data(orig["states"], orig["inputs"]))
    blob = _npz(arrays)
    if record:
        run.write_bytes("trial_000/data.npz", blob)
    else:
        (run_path / "trial_000" / "data.npz").write_bytes(blob)
    rc = main(["resume", str(run_path), "-q"])
    err = capsys.readouterr().err
    valid = _valid(arrays, orig["states"].shape, orig["inputs"].shape)
    if valid and record:
        assert rc == 0, err
        return
    assert rc == 2, err
    assert err.count("\n") == 1 and "trial_000/data.npz" in err, err
    if not record:
        assert "does not match the checksum" in err


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(blob=st.binary(max_size=300), name=st.sampled_from(["policy.pt", "model.pt", "data.npz"]))
def test_eval_and_resume_with_garbage_files(finished_run, tmp_path_factory, capsys, blob, name):
    run_path = tmp_path_factory.mktemp("g") / "run"
    shutil.copytree(finished_run, run_path)
    run = RunDir(run_path)
    if name == "data.npz":
        (run_path / "metrics.jsonl").write_text(json.dumps(run.metrics()[0]) + "\n")
    rel = trial_file(0 if name == "data.npz" else 1, name)
    run.write_bytes(rel, blob)  # checksum recorded: only the content is wrong
    argv = ["eval", str(run_path), "--episodes", "1"] if name == "policy.pt" else ["resume"]
    if argv == ["resume"]:
        argv = ["resume", str(run_path), "-q"]
        if name == "model.pt":
            (run_path / "metrics.jsonl").write_text(
                "".join(json.dumps(r) + "\n" for r in run.metrics()[:2])
            )
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and rel in err, err


def test_policy_with_wrong_shapes_is_refused(finished_run, tmp_path, capsys):
    run_path = tmp_path / "run"
    shutil.copytree(finished_run, run_path)
    run = RunDir(run_path)
    state = run.read_torch("trial_001/policy.pt")
    state = {k: torch.zeros(7, 1, dtype=torch.float64) for k in state}
    run.write_torch("trial_001/policy.pt", state)
    assert main(["eval", str(run_path), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "trial_001/policy.pt: not a policy of this run" in err and err.count("\n") == 1


def test_checksums_file_damaged(finished_run, tmp_path, capsys):
    for i, text in enumerate(["{not json", "[1, 2]", '{"a": 3}']):
        run_path = tmp_path / f"run{i}"
        shutil.copytree(finished_run, run_path)
        (run_path / "checksums.json").write_text(text)
        assert main(["eval", str(run_path), "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert "checksums.json" in err and err.count("\n") == 1, err


# -- deployment files -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(finished_run):
    from mcpilco.evaluate import load_run

    algo, _ = load_run(finished_run)
    return algo.policy.export()


entries = ["kind", "spec", "u_max", "centres", "lengthscales", "weights", "format_version"]
bad_values = st.one_of(
    values,
    arrays,
    st.sampled_from([np.full((3, 3), np.nan), np.array([-1.0]), np.array([0.0, 1.0, 1.0])]),
    st.fixed_dictionaries({"names": values}),
    st.fixed_dictionaries({"names": st.just(["a", "b"]), "angles": values}),
)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data(), as_json=st.booleans())
def test_load_policy_accepts_or_names_the_entry(exported, tmp_path_factory, data, as_json):
    d = dict(exported)
    for key in data.draw(st.lists(st.sampled_from(entries), min_size=1, max_size=3, unique=True)):
        if data.draw(st.booleans()):
            d.pop(key, None)
        else:
            d[key] = data.draw(bad_values)
    folder = tmp_path_factory.mktemp("p")
    try:
        if as_json:
            path = folder / "policy.json"
            path.write_text(json.dumps({k: _listed(v) for k, v in d.items()}))
        else:
            path = folder / "policy.npz"
            names = ("u_max", "centres", "lengthscales", "weights")
            arrs = {k: np.asarray(d[k]) for k in names if k in d}
            meta = {k: _listed(v) for k, v in d.items() if k not in arrs}
            np.savez(path, metadata=np.array(json.dumps(meta)), **arrs)
    except (TypeError, ValueError):
        return  # not representable in that file format at all
    try:
        policy = load_policy(path)
    except ValueError as e:
        msg = str(e)
        assert msg.startswith(str(path)) and "\n" not in msg, msg
        return
    assert isinstance(policy, DeployedPolicy)
    u = policy(np.zeros(policy.state_dim))
    assert u.shape == (policy.input_dim,) and np.isfinite(u).all()
    assert (np.abs(u) <= policy.u_max).all()


def _listed(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {str(k): _listed(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@SETTINGS
@given(blob=st.binary(max_size=400), suffix=st.sampled_from([".npz", ".json"]))
def test_load_policy_of_garbage_bytes(tmp_path_factory, blob, suffix):
    path = tmp_path_factory.mktemp("b") / f"policy{suffix}"
    path.write_bytes(blob)
    with pytest.raises(ValueError) as e:
        load_policy(path)
    assert str(e.value).startswith(str(path))


metrics_lines = st.one_of(
    st.text(max_size=20),
    st.builds(json.dumps, values),
    st.builds(json.dumps, st.fixed_dictionaries({"trial": values, "phase": values})),
)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(lines=st.lists(metrics_lines, min_size=1, max_size=3))
def test_resume_with_damaged_metrics(finished_run, tmp_path_factory, capsys, lines):
    text = "\n".join(lines) + "\n"
    parsed = [json.loads(x) if _is_json(x) else None for x in text.splitlines() if x.strip()]
    if parsed and all(
        isinstance(r, dict)
        and isinstance(r.get("trial"), int)
        and not isinstance(r.get("trial"), bool)
        and isinstance(r.get("phase"), str)
        for r in parsed
    ):
        return  # well-formed records (a forged history): not what this test is about
    run_path = tmp_path_factory.mktemp("m") / "run"
    shutil.copytree(finished_run, run_path)
    (run_path / "metrics.jsonl").write_text(text)
    rc = main(["resume", str(run_path), "-q"])
    err = capsys.readouterr().err
    if not parsed:
        assert rc == 0, err  # an empty history: the run is redone
        return
    assert rc == 2, err
    assert err.count("\n") == 1 and "metrics.jsonl: line" in err, err


def _is_json(x: str) -> bool:
    try:
        json.loads(x)
    except ValueError:
        return False
    return True
