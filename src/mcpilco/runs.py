"""Run directory: layout, atomic writes, phase bookkeeping for resume.

Layout::

    RUN_DIR/
      config.toml          the full resolved config
      trial_000/           exploration; trial_001/ ... one per trial
        data.npz           measured and noiseless states, inputs, times
        model.pt           GP hyper-parameters, data and kept points (trials >= 1)
        policy.pt          policy parameters used to collect this trial's data
        policy.npz         the same policy in the numpy deployment form
        optim.jsonl        optimisation trace (step, cost, lr, dropout, signal)
        particles.npz      a subsample of predicted particle trajectories
      metrics.jsonl        one line per finished phase
      checksums.json       SHA-256 of every file written, recorded when written

Every file is written to a temporary name in the same folder, flushed to disk and renamed into
place, so a file is either absent or complete. A phase counts as finished only when its line is
in ``metrics.jsonl``, which is written last.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np


class RunExistsError(FileExistsError):
    """The run directory already holds a run."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` is never seen half-written."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.generic):
        return _json_safe(v.item())
    return v


def dumps_jsonl(rows: Iterable[dict[str, Any]]) -> str:
    return "".join(json.dumps(_json_safe(r), allow_nan=False) + "\n" for r in rows)


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: line {i + 1} is not valid JSON: {e.msg}") from None
    return rows


class RunDir:
    """A run directory on disk.

    Use :meth:`create` for a new run (refuses a directory that already holds anything) and
    :meth:`open` for an existing one.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    # -- creation -------------------------------------------------------------------------
    @classmethod
    def create(cls, path: Path, config_toml: str) -> RunDir:
        path = Path(path)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise RunExistsError(
                f"{path}: already exists and is not empty; a run is never overwritten. "
                f"Use 'mcpilco resume {path}' to continue it, or choose another --out"
            )
        path.mkdir(parents=True, exist_ok=True)
        run = cls(path)
        run.write_bytes("config.toml", config_toml.encode())
        return run

    @classmethod
    def open(cls, path: Path) -> RunDir:
        path = Path(path)
        if not (path / "config.toml").is_file():
            raise FileNotFoundError(f"{path}: not a run directory (no config.toml)")
        return cls(path)

    # -- files ----------------------------------------------------------------------------
    def write_bytes(self, rel: str, data: bytes) -> Path:
        target = self.path / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, data)
        self._record_checksum(rel, data)
        return target

    def write_npz(self, rel: str, **arrays: np.ndarray) -> Path:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return self.write_bytes(rel, buf.getvalue())

    def write_torch(self, rel: str, obj: Any) -> Path:
        import torch

        buf = io.BytesIO()
        torch.save(obj, buf)
        return self.write_bytes(rel, buf.getvalue())

    def write_jsonl(self, rel: str, rows: Iterable[dict[str, Any]]) -> Path:
        return self.write_bytes(rel, dumps_jsonl(rows).encode())

    def read_npz(self, rel: str) -> dict[str, np.ndarray]:
        self.verify(rel)
        with np.load(self.path / rel) as z:
            return {k: z[k] for k in z.files}

    def read_torch(self, rel: str) -> Any:
        import torch

        self.verify(rel)
        return torch.load(self.path / rel, weights_only=True)

    # -- checksums ------------------------------------------------------------------------
    @property
    def _checksum_path(self) -> Path:
        return self.path / "checksums.json"

    def checksums(self) -> dict[str, str]:
        if not self._checksum_path.exists():
            return {}
        return json.loads(self._checksum_path.read_text())

    def _record_checksum(self, rel: str, data: bytes) -> None:
        sums = self.checksums()
        sums[rel] = hashlib.sha256(data).hexdigest()
        atomic_write_bytes(self._checksum_path, json.dumps(sums, indent=1, sort_keys=True).encode())

    def verify(self, rel: str) -> None:
        """Raise ValueError when a recorded file's content no longer matches its checksum."""
        want = self.checksums().get(rel)
        if want is None:
            return
        got = hashlib.sha256((self.path / rel).read_bytes()).hexdigest()
        if got != want:
            raise ValueError(
                f"{self.path / rel}: content does not match the checksum recorded "
                "when it was written; the file was altered or damaged"
            )

    # -- metrics and phases ---------------------------------------------------------------
    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    def metrics(self) -> list[dict[str, Any]]:
        return read_jsonl(self.metrics_path)

    def finish_phase(self, row: dict[str, Any]) -> None:
        """Append one finished-phase line to ``metrics.jsonl`` (atomically rewritten)."""
        rows = self.metrics()
        rows.append(row)
        atomic_write_bytes(self.metrics_path, dumps_jsonl(rows).encode())

    def finished(self) -> set[tuple[int, str]]:
        return {(int(r["trial"]), str(r["phase"])) for r in self.metrics()}
