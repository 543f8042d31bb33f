"""Deterministic fault injection, for the crash-safety tests (off unless asked for).

The environment variable ``MCPILCO_FAULT`` (read at import, or set with :func:`configure`)
names one fault point of the process; when execution reaches it, the process kills itself with
SIGKILL (no cleanup, no ``finally`` blocks, no buffered output flushed), or an ``OSError`` is
raised, as a full disk or a read-only directory would. Forms:

``write:N:STAGE``
    The ``N``-th atomic file write of the process (1-based, every file of a run directory,
    ``checksums.json`` and ``metrics.jsonl`` included). ``STAGE`` is ``partial`` (half of the
    bytes written to the temporary file and flushed), ``before`` (temporary file complete and
    synced, not yet renamed) or ``after`` (renamed into place, nothing recorded about it yet).
``fit:N``
    The ``N``-th GP hyper-parameter fitting iteration of the process (counted over trials).
``optim:N``
    The ``N``-th policy optimisation step of the process (counted over trials).
``enospc:N``
    The ``N``-th atomic write fails with ``ENOSPC`` (no space left on device) after half of its
    bytes went to the temporary file.
``eacces:N``
    The ``N``-th atomic write fails with ``EACCES`` (permission denied) when it opens its
    temporary file, as in a read-only directory.

Several points may be given separated by commas; the first one reached acts. Counters are
per process: a resumed run counts from 1 again.
"""

from __future__ import annotations

import errno
import logging
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

ENV = "MCPILCO_FAULT"
KINDS = ("write", "fit", "optim", "enospc", "eacces")
WRITE_STAGES = ("partial", "before", "after")


@dataclass(frozen=True)
class FaultPoint:
    """One point: the ``index``-th event of ``kind`` (at ``stage`` for writes)."""

    kind: str
    index: int
    stage: str = ""


def parse(spec: str | None) -> list[FaultPoint]:
    """Parse a ``MCPILCO_FAULT`` value; an empty or missing value gives no points.

    Raises:
        ValueError: naming the malformed entry.
    """
    points: list[FaultPoint] = []
    for item in (spec or "").split(","):
        item = item.strip()
        if not item:
            continue
        parts = item.split(":")
        kind = parts[0]
        if kind not in KINDS or len(parts) < 2:
            raise ValueError(f"{ENV}: {item!r}: expected KIND:N with KIND one of {KINDS}")
        try:
            index = int(parts[1])
        except ValueError:
            raise ValueError(f"{ENV}: {item!r}: N must be an integer") from None
        if index < 1:
            raise ValueError(f"{ENV}: {item!r}: N must be >= 1")
        stage = ""
        if kind == "write":
            if len(parts) != 3 or parts[2] not in WRITE_STAGES:
                raise ValueError(
                    f"{ENV}: {item!r}: expected write:N:STAGE, STAGE in {WRITE_STAGES}"
                )
            stage = parts[2]
        elif len(parts) != 2:
            raise ValueError(f"{ENV}: {item!r}: expected {kind}:N")
        points.append(FaultPoint(kind, index, stage))
    return points


_points: list[FaultPoint] = parse(os.environ.get(ENV))
_counts: dict[str, int] = {}


def configure(spec: str | None) -> None:
    """Replace the active fault points (``None`` or ``""``: none) and reset the counters."""
    global _points
    _points = parse(spec)
    _counts.clear()


def active() -> bool:
    """Whether any fault point is set in this process."""
    return bool(_points)


def tick(kind: str) -> int:
    """Count one event of ``kind`` (``write``, ``fit`` or ``optim``); returns its 1-based index,
    or 0 when fault injection is off."""
    if not _points:
        return 0
    _counts[kind] = _counts.get(kind, 0) + 1
    return _counts[kind]


def _kill(point: FaultPoint) -> None:
    log.warning("fault injection: SIGKILL at %s", point)
    os.kill(os.getpid(), signal.SIGKILL)


def check(kind: str, index: int, stage: str = "", path: Any = None) -> None:
    """Act on a fault point set for the ``index``-th ``kind`` event at ``stage``.

    For writes (``kind == "write"``) the error kinds are matched too: ``enospc`` at the
    ``partial`` stage and ``eacces`` at the ``open`` stage raise ``OSError`` naming ``path``.
    """
    if not _points or index == 0:
        return
    for p in _points:
        if p.index != index:
            continue
        if p.kind == kind and p.stage == stage:
            _kill(p)
        if kind == "write" and p.kind == "enospc" and stage == "partial":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        if kind == "write" and p.kind == "eacces" and stage == "open":
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))


def with_faults(
    events: Callable[[str, dict[str, Any]], None],
) -> Callable[[str, dict[str, Any]], None]:
    """Wrap a trial-loop observer so that ``fit_step`` and ``optim_step`` events reach the
    ``fit`` and ``optim`` fault points; returns ``events`` itself when injection is off."""
    if not _points:
        return events

    def wrapped(kind: str, info: dict[str, Any]) -> None:
        events(kind, info)
        if kind == "fit_step":
            check("fit", tick("fit"))
        elif kind == "optim_step":
            check("optim", tick("optim"))

    return wrapped
