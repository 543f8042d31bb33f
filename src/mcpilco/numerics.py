"""Numerical helpers shared by the particle hot paths."""

from __future__ import annotations

import functools

import torch

_EXP_FLOOR = {torch.float64: -700.0, torch.float32: -80.0}


def exp_floor(dtype: torch.dtype) -> float:
    """Smallest exponent the hot paths pass to ``exp`` in ``dtype``.

    On x86 CPUs torch's vectorised ``exp`` leaves its fast path for every element whose result
    underflows (below about -708 in float64, -88 in float32): a ``400 x 200`` exp took 12-35
    times longer when all of it underflowed (AMD EPYC, torch 2.13 AVX2). Clamping the exponent
    just above that bound costs one cheap pass, changes each result by less than ``exp(-700)``
    (``1e-304``) or ``exp(-80)`` (``2e-35``), and keeps the products of such results with
    ordinary numbers out of the subnormal range.
    """
    return _EXP_FLOOR.get(dtype, -80.0)


def floored_exp_(t: torch.Tensor) -> torch.Tensor:
    """``exp`` in place of ``t`` with the exponent clamped below at :func:`exp_floor`."""
    return t.clamp_min_(exp_floor(t.dtype)).exp_()


@functools.lru_cache(maxsize=64)
def cached_ones(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A tensor of ones made once per shape, dtype and device (the hot paths concatenate such
    columns at every time step). Shared: never modify it in place."""
    return torch.ones(shape, dtype=dtype, device=device)
