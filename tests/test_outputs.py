"""Outputs other than the run (export, report, animate) are written all or nothing: a failure
(disk full, permission denied) leaves nothing behind, the message names the path, and the
same command works on retry."""

import errno

import pytest

from mcpilco import faults
from mcpilco.cli import main
from test_report import A, make_sweep

EXPORTED = ["policy.npz", "policy.json", "policy.h"]


@pytest.fixture(autouse=True)
def _no_faults():
    yield
    faults.configure(None)


def _left(folder):
    return sorted(p.name for p in folder.rglob("*")) if folder.exists() else []


@pytest.mark.parametrize("spec", ["enospc:1", "enospc:2", "enospc:3", "eacces:2"])
def test_export_fails_whole_and_works_on_retry(tiny_run, tmp_path, capsys, spec):
    out = tmp_path / "export"
    faults.configure(spec)
    assert main(["export", str(tiny_run), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    n = int(spec.split(":")[1])
    assert f"{out / EXPORTED[n - 1]}: cannot be written" in err and err.count("\n") == 1
    assert not out.exists()  # nothing behind, not even the folder
    faults.configure(None)
    assert main(["export", str(tiny_run), "--out", str(out)]) == 0
    assert _left(out) == sorted(EXPORTED)


def test_export_into_an_existing_folder_leaves_it_as_it_was(tiny_run, tmp_path, capsys):
    out = tmp_path / "export"
    out.mkdir()
    faults.configure("enospc:3")
    assert main(["export", str(tiny_run), "--out", str(out)]) == 1
    assert out.is_dir() and _left(out) == []
    faults.configure(None)
    assert main(["export", str(tiny_run), "--out", str(out)]) == 0


@pytest.mark.parametrize("n", [1, 6])
def test_report_fails_whole_and_works_on_retry(tmp_path, capsys, n):
    sweep = make_sweep(tmp_path / "a", A)
    out = tmp_path / "rep"
    faults.configure(f"enospc:{n}")
    assert main(["report", str(sweep), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{out}/" in err and "cannot be written" in err and err.count("\n") == 1
    assert not out.exists()
    faults.configure(None)
    assert main(["report", str(sweep), "--out", str(out)]) == 0
    assert "report.html" in _left(out) and not [p for p in _left(out) if p.endswith(".tmp")]


def test_report_over_an_old_one_keeps_it_whole(tmp_path, capsys):
    sweep = make_sweep(tmp_path / "a", A)
    out = tmp_path / "rep"
    assert main(["report", str(sweep), "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    faults.configure("enospc:4")
    assert main(["report", str(sweep), "--out", str(out)]) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.filterwarnings("ignore:Animation was deleted")
def test_animate_fails_whole_and_works_on_retry(tiny_run, tmp_path, capsys, monkeypatch):
    from matplotlib import animation

    out = tmp_path / "gifs" / "t0.gif"
    out.parent.mkdir()
    real_save = animation.Animation.save

    def full_disk(self, filename, *args, **kwargs):
        with open(filename, "wb") as f:
            f.write(b"GIF89a half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(animation.Animation, "save", full_disk)
    assert main(["animate", str(tiny_run), "--trial", "0", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{out}: cannot be written (No space left on device)" in err
    assert _left(out.parent) == []  # no half GIF, no temporary folder
    monkeypatch.setattr(animation.Animation, "save", real_save)
    assert main(["animate", str(tiny_run), "--trial", "0", "--out", str(out)]) == 0
    assert _left(out.parent) == ["t0.gif"] and out.read_bytes()[:3] == b"GIF"
