"""mcpilco: data-efficient reinforcement learning on physical systems with MC-PILCO.

The top-level package imports nothing heavy, so that the numpy-only deployment loader
(:mod:`mcpilco.deploy`) works on machines without torch.
"""

__version__ = "0.1.0"
