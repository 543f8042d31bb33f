"""Policies: the RBF network optimised by MC-PILCO and exploration policies."""

from mcpilco.policies.exploration import RandomPolicy, SinusoidPolicy
from mcpilco.policies.rbf import RBFPolicy, default_centre_range

__all__ = ["RBFPolicy", "RandomPolicy", "SinusoidPolicy", "default_centre_range"]
