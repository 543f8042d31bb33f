"""Dynamics models built on GPs."""

from mcpilco.models.dynamics import (
    MODELS,
    DeltaStateModel,
    DynamicsModel,
    FitSettings,
    SpeedIntegrationModel,
    make_kernel_factory,
)

__all__ = [
    "MODELS",
    "DeltaStateModel",
    "DynamicsModel",
    "FitSettings",
    "SpeedIntegrationModel",
    "make_kernel_factory",
]
