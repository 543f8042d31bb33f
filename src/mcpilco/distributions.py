"""Initial-state distributions p(x0), sampled for the particles (torch) and the system (numpy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class InitialDistribution:
    """A Gaussian, uniform or Gaussian-mixture distribution over ``dx``-dimensional states.

    Attributes:
        kind: ``gaussian``, ``uniform`` or ``mixture``.
        a: Means ``[K, dx]`` (gaussian/mixture; K = 1 for gaussian) or lows ``[1, dx]``.
        b: Standard deviations ``[K, dx]`` or highs ``[1, dx]``.
        weights: Mixture weights ``[K]`` summing to one.
    """

    kind: str
    a: np.ndarray
    b: np.ndarray
    weights: np.ndarray

    @property
    def dim(self) -> int:
        return self.a.shape[1]

    @staticmethod
    def from_config(cfg, dim: int) -> InitialDistribution:
        """Build from an :class:`~mcpilco.config.InitialConfig`, checking every width."""

        def vec(name: str, v: list[float], default: float) -> np.ndarray:
            if not v:
                return np.full(dim, default)
            a = np.asarray(v, dtype=float)
            if a.shape != (dim,):
                raise ValueError(f"initial.{name}: has {a.size} entries, the state has {dim}")
            return a

        if cfg.kind == "gaussian":
            a, b = vec("mean", cfg.mean, 0.0)[None], vec("std", cfg.std, 0.01)[None]
            if (b < 0).any():
                raise ValueError("initial.std: must be non-negative")
            return InitialDistribution("gaussian", a, b, np.ones(1))
        if cfg.kind == "uniform":
            lo, hi = vec("low", cfg.low, 0.0), vec("high", cfg.high, 0.0)
            if (hi < lo).any():
                i = int(np.argmax(hi < lo))
                raise ValueError(f"initial.high[{i}]: {hi[i]} is below initial.low[{i}] {lo[i]}")
            return InitialDistribution("uniform", lo[None], hi[None], np.ones(1))
        if cfg.kind == "mixture":
            k = len(cfg.means)
            if k == 0:
                raise ValueError("initial.means: a mixture needs at least one component")
            if len(cfg.stds) != k or len(cfg.weights) != k:
                raise ValueError(
                    f"initial: a mixture of {k} components needs {k} stds and {k} weights, "
                    f"got {len(cfg.stds)} and {len(cfg.weights)}"
                )
            a = np.stack([vec(f"means[{i}]", m, 0.0) for i, m in enumerate(cfg.means)])
            b = np.stack([vec(f"stds[{i}]", s, 0.01) for i, s in enumerate(cfg.stds)])
            w = np.asarray(cfg.weights, dtype=float)
            if (w < 0).any() or w.sum() <= 0:
                raise ValueError("initial.weights: must be non-negative with a positive sum")
            return InitialDistribution("mixture", a, b, w / w.sum())
        raise ValueError(f"initial.kind: {cfg.kind!r}; choose gaussian, uniform or mixture")

    def sample(
        self,
        m: int,
        generator: torch.Generator,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> torch.Tensor:
        """``m`` particles ``[m, dx]`` drawn with ``generator``."""
        a = torch.as_tensor(self.a, dtype=dtype, device=device)
        b = torch.as_tensor(self.b, dtype=dtype, device=device)
        if self.kind == "uniform":
            r = torch.rand(m, self.dim, generator=generator, dtype=dtype, device=device)
            return a + (b - a) * r
        if self.kind == "mixture":
            w = torch.as_tensor(self.weights, dtype=dtype, device=device)
            comp = torch.multinomial(w, m, replacement=True, generator=generator)
            a, b = a[comp], b[comp]
        z = torch.randn(m, self.dim, generator=generator, dtype=dtype, device=device)
        return a + b * z

    def sample_np(self, rng: np.random.Generator) -> np.ndarray:
        """One state ``[dx]`` for resetting the system."""
        if self.kind == "uniform":
            return rng.uniform(self.a[0], self.b[0])
        k = int(rng.choice(len(self.weights), p=self.weights)) if self.kind == "mixture" else 0
        return self.a[k] + self.b[k] * rng.standard_normal(self.dim)
