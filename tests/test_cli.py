import json
import re

import pytest
import torch

from conftest import tiny_config
from mcpilco import config
from mcpilco.algorithms import MCPILCO
from mcpilco.cli import _phase_line, build_parser, format_table, main, summary_rows
from mcpilco.runs import RunDir


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU error")
def test_cuda_without_gpu_is_refused_before_work(tmp_path, capsys):
    assert main(["run", "pendulum", "--device", "cuda", "--out", str(tmp_path / "r")]) == 2
    assert "device: 'cuda' requested but no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_resume_of_missing_dir(tmp_path, capsys):
    assert main(["resume", str(tmp_path / "none")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_every_verb_has_help():
    parser = build_parser()
    for verb in ("run", "resume", "eval", "export"):
        with pytest.raises(SystemExit) as e:
            parser.parse_args([verb, "--help"])
        assert e.value.code == 0


def test_table_of_trials():
    metrics = [
        {"trial": 0, "phase": "explore", "seconds": 0.1, "cost": 39.0, "success": False},
        {"trial": 1, "phase": "model", "seconds": 2.0},
        {"trial": 1, "phase": "policy", "seconds": 30.0, "steps": 800},
        {"trial": 1, "phase": "execute", "seconds": 0.1, "cost": 12.5, "success": True},
    ]
    rows = summary_rows(metrics)
    assert rows[1] == {
        "trial": 1,
        "model_s": 2.0,
        "policy_s": 30.0,
        "steps": 800,
        "execute_s": 0.1,
        "cost": 12.5,
        "success": True,
    }
    text = format_table(rows)
    assert "12.50" in text and "yes" in text and "800" in text


def test_model_phase_line_says_how_many_points_the_fit_used():
    row = {"trial": 4, "phase": "model", "seconds": 2.0, "transitions": 300}
    full = _phase_line({**row, "kept_points": [216, 231], "fit_points": 300})
    assert full == "trial 4 model: 2.0 s, 300 transitions, kept [216, 231]"
    sub = _phase_line({**row, "kept_points": [216, 231], "fit_points": 232})
    assert sub == full + ", fitted on 232"
    assert _phase_line({**row, "kept_points": [60, 60]}) == full.replace("[216, 231]", "[60, 60]")


def test_run_prints_a_phase_that_took_no_step(tmp_path, capsys):
    # a criterion every trajectory meets: the solved check passes on the starting policy
    toml = tmp_path / "solved.toml"
    toml.write_text(
        'extends = "pendulum"\ntrials = 1\nepisode_steps = 10\nsuccess = "state"\n'
        "[success_params]\ntolerances = { theta = 1e9 }\nwindow = 0.0\n"
        "[model]\nfit_iterations = 8\n[policy]\nnum_basis = 4\n"
        "[optim]\nparticles = 4\nmax_steps_first = 5\nmin_steps = 2\nn_s = 2\n"
        "particles_saved = 2\nsolved_stop = 0.5\n"
    )
    assert main(["run", "--config", str(toml), "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr()
    assert re.search(r"trial 1 policy: [\d.]+ s, 0 steps \(solved\), predicted cost \d", out.out)


def test_policy_phase_line_when_the_starting_policy_already_passes_the_solved_check():
    # optim.solved_stop: no step taken, so no step's cost; the CLI crashed on this row
    row = {"trial": 4, "phase": "policy", "seconds": 0.02, "steps": 0, "cost": None}
    row |= {"stop_reason": "solved", "predicted_cost": 15.8048, "predicted_success": 1.0}
    want = "trial 4 policy: 0.0 s, 0 steps (solved), predicted cost 15.80"
    assert _phase_line(row) == want
    assert _phase_line({**row, "predicted_cost": None}) == want.replace("15.80", "-")
    assert _phase_line({**row, "steps": 7, "cost": 9.0}).endswith(
        "7 steps (solved), predicted cost 9.00"
    )


# Eval without a success criterion.
def test_eval_without_success_criterion_reports_none(tmp_path, capsys):
    cfg = tiny_config("pendulum", success="none")
    run = RunDir.create(tmp_path / "run", config.to_toml(cfg))
    MCPILCO(cfg, run).run()
    assert main(["eval", str(run.path), "--episodes", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["success_rate"] is None and res["episodes"] == 2
    assert main(["eval", str(run.path), "--episodes", "1"]) == 0
    text = capsys.readouterr().out
    assert "no success criterion defined" in text and "success rate" not in text
