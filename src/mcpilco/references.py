"""User code by reference: ``"module:attribute"`` in a config field, imported by path.

``cost.name = "mypkg.costs:swing_up"`` names the function ``swing_up`` of the importable module
``mypkg.costs``; ``system.name`` and ``success`` take references the same way. The reference
is what the run's ``config.toml`` records, so ``mcpilco resume``, ``eval``, ``sweep`` and
``report`` import the same code from the command line, wherever the module is importable (on
``PYTHONPATH`` or installed). Nothing is registered in a process-wide table.

Example:
    >>> resolve("cost.name", "mcpilco.costs:saturating_cost").__name__
    'saturating_cost'
"""

from __future__ import annotations

import importlib
import re
from typing import Any

from mcpilco.errors import ConfigError

_REFERENCE = re.compile(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*")


def is_reference(name: str) -> bool:
    """True when ``name`` is meant as ``"module:attribute"`` (it holds a colon)."""
    return ":" in name


def resolve(field: str, ref: str) -> Any:
    """Import ``ref`` (``"module:attribute"``, dots allowed on both sides) and return the
    attribute, which must be callable.

    Raises:
        ConfigError: naming ``field`` when the reference is malformed, its module cannot be
            imported or it has no such callable attribute.
    """
    if not _REFERENCE.fullmatch(ref):
        raise ConfigError(
            f"{field}: {ref!r} is not a reference; expected 'module:attribute', e.g. "
            "'mypkg.costs:swing_up'"
        )
    module_name, attr = ref.split(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as e:
        raise ConfigError(
            f"{field}: cannot import module {module_name!r} of {ref!r} ({e}); put its folder on "
            "PYTHONPATH or install its package"
        ) from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ConfigError(
                f"{field}: module {module_name!r} has no attribute {attr!r}"
            ) from None
    if not callable(obj):
        raise ConfigError(f"{field}: {ref!r} is {type(obj).__name__}, not a function or class")
    return obj
