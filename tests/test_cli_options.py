"""Every input, not only config fields: command-line options get the range checks of their
fields with the option's name; combinations that cannot both be meant are refused; a preset
name is never a stray file; sizes that cannot fit in memory are refused before the work."""

import pytest

from conftest import TINY
from mcpilco import config
from mcpilco.algorithms import MCPILCO
from mcpilco.cli import main as _main
from mcpilco.config import ConfigError
from mcpilco.runs import RunDir


def main(argv):
    try:
        return _main(argv)
    except SystemExit as e:
        return e.code


# (argv, option named in the message); RUN is replaced by a finished run directory.
BAD_OPTIONS = [
    (["eval", "RUN", "--seed", "-5"], "--seed"),
    (["eval", "RUN", "--episodes", "1e9"], "--episodes"),
    (["eval", "RUN", "--episodes", "10001"], "--episodes"),
    (["eval", "RUN", "--episodes", "0"], "--episodes"),
    (["eval", "RUN", "--trial", "-1"], "--trial"),
    (["export", "RUN", "--trial", "-3"], "--trial"),
    (["animate", "RUN", "--trial", "x"], "--trial"),
    (["resume", "RUN", "--trials", "1001"], "--trials"),
    (["resume", "RUN", "--workers", "0"], "--workers"),
    (["run", "pendulum", "--seed", "-1"], "--seed"),
    (["run", "pendulum", "--trials", "5000"], "--trials"),
    (["run", "pendulum", "--particles", "0"], "--particles"),
    (["run", "pendulum", "--threads", "0"], "--threads"),
    (["run", "pendulum", "--threads", "2000"], "--threads"),
    (["run", "pendulum", "--processes", "0"], "--processes"),
    (["sweep", "pendulum", "--processes", "2000"], "--processes"),
    (["sweep", "pendulum", "--seeds", "0"], "--seeds"),
    (["sweep", "pendulum", "--first-seed", "-2"], "--first-seed"),
    (["sweep", "pendulum", "--workers", "-1"], "--workers"),
    (["serve", "pendulum", "--out", "X", "--poll", "0"], "--poll"),
    (["serve", "pendulum", "--out", "X", "--timeout", "nan"], "--timeout"),
    (["serve", "pendulum", "--out", "X", "--replace", "-1"], "--replace"),
]


@pytest.mark.parametrize(("argv", "option"), BAD_OPTIONS)
def test_bad_option_is_refused_naming_it(tiny_run, tmp_path, capsys, argv, option, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [str(tiny_run) if a == "RUN" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err
    assert not (tmp_path / "X").exists() and not (tmp_path / "runs").exists()


def test_eval_episodes_show_progress(tiny_run, capsys):
    assert main(["eval", str(tiny_run), "--episodes", "3"]) == 0
    out = capsys.readouterr()
    assert "3 episodes" in out.out and "episodes" in out.err  # the bar on stderr


@pytest.mark.parametrize(
    ("sets", "match"),
    [
        (["optim.lr=0.01", "optim={ lr = 0.02 }"], "'optim' is already set field by field"),
        (["optim={ lr = 0.02 }", "optim.lr=0.01"], "'optim' is already set as a whole table"),
        (["optim={ lr = 0.02 }", "optim.dropout=0.1"], "'optim' is already set as a whole"),
        (["seed=1", "seed=2"], "'seed' is already set"),
        (["optim.particles=5"], "'optim.particles' is already set"),  # and --particles 4
    ],
)
def test_a_field_given_twice_is_refused(tmp_path, capsys, sets, match):
    argv = ["run", "pendulum", "--particles", "4", "--out", str(tmp_path / "r")]
    for s in sets:
        argv += ["--set", s]
    if "particles" not in sets[0]:
        argv.remove("--particles")
        argv.remove("4")
    assert main(argv) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_preset_and_config_together_are_refused(tmp_path, capsys, tiny_config_file):
    for verb in ("run", "sweep", "serve"):
        out = tmp_path / f"o-{verb}"
        argv = [verb, "cartpole", "--config", str(tiny_config_file), "--out", str(out)]
        assert main(argv) == 2
        assert "give one of them, not both" in capsys.readouterr().err
        assert not out.exists()


def test_a_preset_name_never_resolves_to_a_stray_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    stray = config.to_toml(config.load("pendulum")).replace(
        'name = "pendulum"', 'name = "stray"', 1
    )
    assert 'name = "stray"' in stray
    (tmp_path / "pendulum").write_text(stray)
    (tmp_path / "nosuchpreset").write_text(stray)
    assert config.load("pendulum").name == "pendulum"
    with pytest.raises(ConfigError, match="unknown preset 'nosuchpreset'"):
        config.load("nosuchpreset")
    assert config.load("./pendulum").name == "stray"  # a path is a path
    assert main(["run", "nosuchpreset", "--out", str(tmp_path / "r")]) == 2
    assert "unknown preset 'nosuchpreset'" in capsys.readouterr().err


def test_memory_estimate_is_checked_before_the_work(tmp_path, capsys):
    out = tmp_path / "huge"
    argv = ["run", "pendulum", "--particles", "10000000", "--set", "episode_steps=100000"]
    assert main([*argv, "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "optim.particles = 10000000 and episode_steps = 100000" in err
    assert "GiB" in err and err.count("\n") == 1
    assert not out.exists()  # refused before the work: no run directory


def test_out_of_memory_during_work_is_one_line_and_keeps_finished_phases(
    tmp_path, capsys, monkeypatch
):
    cfg = config.load("pendulum", TINY)
    path = tmp_path / "oom"
    (tmp_path / "c.toml").write_text(config.to_toml(cfg))

    def boom(self, trial):
        raise MemoryError

    monkeypatch.setattr(MCPILCO, "_optimise", boom)
    assert main(["run", "--config", str(tmp_path / "c.toml"), "--out", str(path), "-q"]) == 1
    err = capsys.readouterr().err
    assert "trial 1: out of memory in the policy phase" in err
    assert "optim.particles = 4, episode_steps = 10" in err and err.count("\n") == 1
    assert (1, "model") in RunDir.open(path).finished()


def test_options_that_do_not_apply_are_refused(tiny_run, tmp_path, capsys):
    before = sorted(p.name for p in tiny_run.rglob("*"))
    assert main(["resume", str(tiny_run), "--workers", "2", "-q"]) == 2
    err = capsys.readouterr().err
    assert "--workers 2: " in err and "is a run, not a sweep directory" in err
    assert sorted(p.name for p in tiny_run.rglob("*")) == before
    out = tmp_path / "sw"
    assert main(["sweep", "pendulum", "--seeds", "2", "--set", "seed=3", "--out", str(out)]) == 2
    assert "--set seed: a sweep sets the seed of each run" in capsys.readouterr().err
    assert not out.exists()
