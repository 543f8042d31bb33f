"""Run a trained policy without torch (numpy only), e.g. on the computer next to a real rig.

This module imports only numpy and the standard library. A policy exported with
:meth:`mcpilco.policies.RBFPolicy.export` is written by :func:`save_policy` as an ``.npz`` (the
arrays plus a JSON ``metadata`` entry) or by :meth:`DeployedPolicy.to_json` as plain JSON (every
parameter as nested lists, for microcontroller code generators). :func:`load_policy` reads both.

Example:
    >>> save_policy("policy.npz", rbf_policy.export())          # doctest: +SKIP
    >>> policy = load_policy("policy.npz")                       # doctest: +SKIP
    >>> u = policy(x)   # x [dx] -> u [du], or [M, dx] -> [M, du]  # doctest: +SKIP
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
_ARRAYS = ("u_max", "centres", "lengthscales", "weights")


class DeployedPolicy:
    """Numpy evaluation of an exported RBF policy, the same formula as ``RBFPolicy``.

    ``u = u_max * tanh(sum_i w_i exp(-0.5 ||(f(x) - c_i) / lambda||^2) / u_max)`` with features
    ``f(x)``: non-angle components in state order, then sin, then cos of each angle.

    Args:
        exported: The dict from ``RBFPolicy.export()`` (or read back from a file).
    """

    def __init__(self, exported: Mapping[str, Any]) -> None:
        kind = exported.get("kind")
        if kind != "rbf":
            raise ValueError(f"DeployedPolicy: unsupported policy kind {kind!r}; supported: 'rbf'")
        missing = [k for k in (*_ARRAYS, "spec") if k not in exported]
        if missing:
            raise ValueError(f"DeployedPolicy: missing entries {missing}")
        spec = dict(exported["spec"])
        self.spec = {
            "names": [str(n) for n in spec["names"]],
            "angles": [int(i) for i in spec.get("angles", ())],
            "positions": [int(i) for i in spec.get("positions", ())],
            "velocities": [int(i) for i in spec.get("velocities", ())],
        }
        self.state_dim = len(self.spec["names"])
        self._angles = self.spec["angles"]
        self._non_angles = [i for i in range(self.state_dim) if i not in set(self._angles)]
        self.u_max = np.asarray(exported["u_max"], dtype=np.float64).reshape(-1)
        self.centres = np.asarray(exported["centres"], dtype=np.float64)
        self.lengthscales = np.asarray(exported["lengthscales"], dtype=np.float64).reshape(-1)
        self.weights = np.asarray(exported["weights"], dtype=np.float64)
        F = self.state_dim + len(self._angles)
        nb = self.centres.shape[0]
        du = self.u_max.shape[0]
        if (
            self.centres.shape != (nb, F)
            or self.lengthscales.shape != (F,)
            or self.weights.shape != (nb, du)
        ):
            raise ValueError(
                f"DeployedPolicy: inconsistent shapes centres {self.centres.shape}, lengthscales "
                f"{self.lengthscales.shape}, weights {self.weights.shape}, u_max {self.u_max.shape}"
                f" for feature width {F}"
            )
        self.input_dim = du
        self.num_basis = nb
        self.metadata = {
            k: v for k, v in exported.items() if k not in _ARRAYS and _jsonable(v) is not None
        }

    def features(self, x: np.ndarray) -> np.ndarray:
        """``[..., dx] -> [..., F]``: non-angles, then sin, then cos of the angles."""
        if not self._angles:
            return x
        a = x[..., self._angles]
        return np.concatenate([x[..., self._non_angles], np.sin(a), np.cos(a)], axis=-1)

    def __call__(self, x: np.ndarray, t: int | None = None) -> np.ndarray:
        """Policy input.

        Args:
            x: ``[dx]`` or ``[M, dx]`` (any leading dims) states.
            t: Ignored; accepted so that the policy plugs into ``run_episode``.

        Returns:
            ``[du]`` or ``[M, du]`` inputs in ``[-u_max, u_max]``.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1] != self.state_dim:
            raise ValueError(f"state has width {x.shape[-1]}, policy expects {self.state_dim}")
        inv = 1.0 / self.lengthscales
        z = self.features(x) * inv
        cz = self.centres * inv
        # -0.5 ||z - c||^2 = z.c - 0.5 ||z||^2 - 0.5 ||c||^2, as in RBFPolicy.basis
        expo = z @ cz.T - 0.5 * (z * z).sum(-1, keepdims=True) - 0.5 * (cz * cz).sum(-1)
        phi = np.exp(expo)
        return self.u_max * np.tanh((phi @ self.weights) / self.u_max)

    def to_dict(self) -> dict[str, Any]:
        """Metadata plus the parameter arrays (numpy)."""
        d = dict(self.metadata)
        d.update(kind="rbf", spec=self.spec)
        d.update({k: getattr(self, k) for k in _ARRAYS})
        return d

    def to_json(self, path: str | os.PathLike) -> None:
        """Write every parameter as JSON (arrays as nested lists of floats, row-major)."""
        d = {k: _jsonable(v) for k, v in self.to_dict().items()}
        d["format_version"] = FORMAT_VERSION
        _atomic_write_text(path, json.dumps(d, indent=1))


def _jsonable(v: Any) -> Any:
    """JSON-compatible form of ``v``, or None when it has none."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, str | int | float | bool) or v is None:
        return v
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return None


def _atomic_write_text(path: str | os.PathLike, text: str) -> None:
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)


def save_policy(path: str | os.PathLike, exported: Mapping[str, Any]) -> None:
    """Write an exported policy as ``.npz``: its arrays plus a JSON string ``metadata``.

    The file is written to a temporary name and renamed into place. Readable with
    ``np.load(path, allow_pickle=False)``.

    Args:
        path: Target file (conventionally ``policy.npz``).
        exported: ``RBFPolicy.export()``.
    """
    DeployedPolicy(exported)  # validate before writing
    arrays = {k: np.asarray(exported[k], dtype=np.float64) for k in _ARRAYS}
    meta = {k: _jsonable(v) for k, v in exported.items() if k not in _ARRAYS}
    meta["format_version"] = FORMAT_VERSION
    path = os.fspath(path)
    tmp = path + ".tmp.npz"
    with open(tmp, "wb") as fh:
        np.savez(fh, metadata=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)
    logger.debug("saved policy to %s", path)


def load_policy(path: str | os.PathLike) -> DeployedPolicy:
    """Read a policy written by :func:`save_policy` (``.npz``) or ``to_json`` (``.json``)."""
    path = os.fspath(path)
    if path.endswith(".json"):
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
    else:
        with np.load(path, allow_pickle=False) as data:
            d = json.loads(str(data["metadata"]))
            d.update({k: data[k] for k in _ARRAYS})
    version = d.get("format_version", FORMAT_VERSION)
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{path}: policy format {version} is newer than supported {FORMAT_VERSION}"
        )
    return DeployedPolicy(d)
