"""Learning algorithms sharing one trial loop and run directory.

An algorithm is the trial loop (:class:`MCPILCO`) with its parts: PILCO and Black-DROPS are
the loop with another policy optimiser (:class:`~mcpilco.algorithms.pilco.MomentLBFGS`,
:class:`~mcpilco.algorithms.blackdrops.CMAESSearch`), MC-PILCO4PMS the loop with another
measurement chain (:class:`~mcpilco.algorithms.pms.FilteredMeasurement`), tracking the loop
with another task (:class:`~mcpilco.algorithms.tracking.ReferenceTracking`: cost, policy and
exploration bound to the system's reference). ``ALGORITHMS`` maps the config field ``algorithm`` to
a callable ``(cfg, run, events=None, **parts)`` building it; :func:`make_algorithm` builds the
one a config names.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mcpilco.algorithms.blackdrops import BlackDrops
from mcpilco.algorithms.mcpilco import (
    MCPILCO,
    ConfiguredTask,
    DirectMeasurement,
    EpisodeSource,
    Events,
    MeasurementChain,
    MeasurementError,
    MonteCarloAdam,
    PolicyOptimiser,
    PolicySearch,
    Simulated,
    Task,
    phase_seed,
)
from mcpilco.algorithms.pilco import PILCO
from mcpilco.algorithms.pms import MCPILCO4PMS
from mcpilco.algorithms.tracking import TrackingMCPILCO
from mcpilco.runs import RunDir
from mcpilco.settings import ExperimentConfig

ALGORITHMS: dict[str, Callable[..., MCPILCO]] = {"mcpilco": MCPILCO}
"""Name (the config's ``algorithm``) -> the trial loop with that algorithm's parts."""
ALGORITHMS["mcpilco4pms"] = MCPILCO4PMS
ALGORITHMS["pilco"] = PILCO
ALGORITHMS["blackdrops"] = BlackDrops
ALGORITHMS["mcpilco-tracking"] = TrackingMCPILCO


def make_algorithm(
    cfg: ExperimentConfig, run: RunDir, events: Events | None = None, **parts: Any
) -> MCPILCO:
    """The algorithm ``cfg.algorithm`` bound to ``run`` (``events`` and further ``parts``, such
    as ``episodes``, as for :class:`MCPILCO`)."""
    return ALGORITHMS[cfg.algorithm](cfg, run, events, **parts)


__all__ = [
    "ALGORITHMS",
    "MCPILCO",
    "ConfiguredTask",
    "DirectMeasurement",
    "EpisodeSource",
    "Events",
    "MeasurementChain",
    "MeasurementError",
    "MonteCarloAdam",
    "PolicyOptimiser",
    "PolicySearch",
    "Simulated",
    "Task",
    "make_algorithm",
    "phase_seed",
]
