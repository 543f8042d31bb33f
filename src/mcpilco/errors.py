"""Every error the library raises on purpose, under one root class.

``except mcpilco.errors.MCPilcoError`` catches all of them; each also derives from the built-in
exception a caller would expect (a bad config is a ``ValueError``, a file that cannot be
written an ``OSError``), so code written against those keeps working. This module imports
nothing: every layer may raise these errors, and none has to import a layer above it to do so.
The classes are also importable from the modules that raise them (``mcpilco.config.ConfigError``,
``mcpilco.runs.WriteError``, ...).
"""

from __future__ import annotations

from pathlib import Path


class MCPilcoError(Exception):
    """Root of the library's errors."""


# ---- input: configs, data files, measurements ---------------------------------------------


class ConfigError(MCPilcoError, ValueError):
    """A configuration is invalid; the message names the field."""


class MeasurementError(MCPilcoError, ValueError):
    """Measured data of a trial hold NaN or Inf; the data stay on disk."""


class DataError(MCPilcoError, ValueError):
    """A data file from the rig is refused; the message names the file, the row and why."""

    def __init__(self, path: Path, row: int | None, reason: str) -> None:
        where = f"{path}" if row is None else f"{path}: row {row}"
        super().__init__(f"{where}: {reason}")
        self.path, self.row, self.reason = Path(path), row, reason


# ---- run directories ----------------------------------------------------------------------


class RunExistsError(MCPilcoError, FileExistsError):
    """The run directory already holds a run."""


class RunInUseError(MCPilcoError, FileExistsError):
    """Another process is writing the run directory."""


class WriteError(MCPilcoError, OSError):
    """A file could not be written (disk full, read-only directory, ...); nothing was written
    half: the file at the target path, if any, still holds its previous content."""

    def __str__(self) -> str:
        return str(self.args[1]) if len(self.args) > 1 else super().__str__()


# ---- numerics and phases of a run ---------------------------------------------------------


class GPNumericalError(MCPilcoError, RuntimeError):
    """A covariance matrix could not be factorised even with the largest jitter.

    Attributes:
        output: Index of the (first) GP / output column whose matrix failed.
    """

    def __init__(self, message: str, output: int | None = None) -> None:
        super().__init__(message)
        self.output = output


class RunFailure(MCPilcoError, RuntimeError):
    """A phase of a run failed in a way no recovery could fix; the run directory keeps every
    finished phase, and the message says what failed."""


class ModelFitError(RunFailure):
    """GP hyper-parameter fitting failed even after restarting from the initial values."""


class OptimisationError(RunFailure):
    """Policy optimisation never produced a finite cost, even after re-initialisations."""


class WorkerError(RunFailure):
    """A worker process of a :class:`mcpilco.parallel.ParticlePool` died, failed or did not
    answer in time (the run keeps its finished phases and its last checkpoint: ``mcpilco
    resume`` goes on)."""
