"""Dynamics models built on GPs."""

from mcpilco.models.dynamics import (
    MODELS,
    DeltaStateModel,
    DynamicsModel,
    SpeedIntegrationModel,
    make_kernel_factory,
)

__all__ = [
    "MODELS",
    "DeltaStateModel",
    "DynamicsModel",
    "SpeedIntegrationModel",
    "make_kernel_factory",
]
