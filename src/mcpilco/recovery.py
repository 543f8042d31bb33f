"""Counting numerical recoveries, and the errors raised when recovery is not possible.

Library code that recovers from a numerical problem (a Cholesky factorisation that needed
jitter, a model fit restarted from its initial hyper-parameters, ...) calls :func:`note`; the
trial loop collects the counts of each phase with :func:`counting` and writes them into that
phase's line of ``metrics.jsonl``, so no recovery goes unrecorded. Outside a :func:`counting`
block :func:`note` does nothing.

Example:
    >>> with counting() as counts:
    ...     note("jitter_retries")
    >>> dict(counts)
    {'jitter_retries': 1}
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

_active: ContextVar[tuple[Counter[str], ...]] = ContextVar("mcpilco_recoveries", default=())


def note(name: str, n: int = 1) -> None:
    """Add ``n`` to the recovery counter ``name`` of every active :func:`counting` block."""
    for c in _active.get():
        c[name] += n


@contextmanager
def counting() -> Iterator[Counter[str]]:
    """Collect :func:`note` calls made inside the block (nested blocks all see them)."""
    c: Counter[str] = Counter()
    token = _active.set((*_active.get(), c))
    try:
        yield c
    finally:
        _active.reset(token)
