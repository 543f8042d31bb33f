"""Learning algorithms sharing one trial loop and run directory.

``ALGORITHMS`` maps the config field ``algorithm`` to a class taking ``(cfg, run, events)``;
:func:`make_algorithm` builds the one a config names.
"""

from __future__ import annotations

from typing import Any

from mcpilco.algorithms.blackdrops import BlackDrops
from mcpilco.algorithms.mcpilco import MCPILCO, Events, MeasurementError, phase_seed
from mcpilco.algorithms.pilco import PILCO
from mcpilco.algorithms.pms import MCPILCO4PMS
from mcpilco.algorithms.tracking import TrackingMCPILCO
from mcpilco.runs import RunDir
from mcpilco.settings import ExperimentConfig

ALGORITHMS: dict[str, type[MCPILCO]] = {"mcpilco": MCPILCO}
"""Name (the config's ``algorithm``) -> class with the :class:`MCPILCO` interface."""
ALGORITHMS["mcpilco4pms"] = MCPILCO4PMS
ALGORITHMS["pilco"] = PILCO
ALGORITHMS["blackdrops"] = BlackDrops
ALGORITHMS["mcpilco-tracking"] = TrackingMCPILCO


def make_algorithm(cfg: ExperimentConfig, run: RunDir, events: Events | None = None) -> Any:
    """The algorithm ``cfg.algorithm`` bound to ``run`` (``events`` as for :class:`MCPILCO`)."""
    return ALGORITHMS[cfg.algorithm](cfg, run, events)


__all__ = ["ALGORITHMS", "MCPILCO", "Events", "MeasurementError", "make_algorithm", "phase_seed"]
