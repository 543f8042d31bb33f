"""Run a trained policy without torch (numpy only), e.g. on the computer next to a real rig.

This module imports only numpy and the standard library. A policy exported with
:meth:`mcpilco.policies.RBFPolicy.export` is written by :func:`save_policy` as an ``.npz`` (the
arrays plus a JSON ``metadata`` entry) or by :meth:`DeployedPolicy.to_json` as plain JSON (every
parameter as nested lists, for microcontroller code generators). :func:`load_policy` reads both.
:meth:`DeployedPolicy.to_c_header` writes a self-contained C header (:mod:`mcpilco.deploy_c`).

Example:
    >>> save_policy("policy.npz", rbf_policy.export())          # doctest: +SKIP
    >>> policy = load_policy("policy.npz")                       # doctest: +SKIP
    >>> u = policy(x)   # x [dx] -> u [du], or [M, dx] -> [M, du]  # doctest: +SKIP
"""

from __future__ import annotations

import io
import json
import logging
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
_ARRAYS = ("u_max", "centres", "lengthscales", "weights")
_TRACKING_ARRAYS = ("reference",)
_KINDS = ("rbf", "rbf-tracking")


class DeployedPolicy:
    """Numpy evaluation of an exported RBF policy, the same formula as ``RBFPolicy``.

    ``u = u_max * tanh(sum_i w_i exp(-0.5 ||(f(x) - c_i) / lambda||^2) / u_max)`` with features
    ``f(x)``: non-angle components in state order, then sin, then cos of each angle.

    A tracking policy (kind ``rbf-tracking``, from ``TrackingPolicy.export()``) applies the same
    network to ``z = [x, e]`` with the tracking error ``e = reference[min(t, T)][tracked] -
    x[tracked]`` (errors of angles wrapped to ``(-pi, pi]``), so it is called as ``policy(x, t)``.

    Args:
        exported: The dict from ``RBFPolicy.export()`` or ``TrackingPolicy.export()`` (or read
            back from a file).

    Attributes:
        spec: Description of the network's input (for a tracking policy: the state, then one
            error per tracked component).
        state_dim: Width of the state ``x`` the policy is called with.
        tracking: Whether this is a tracking policy; then ``state_spec``, ``tracked`` and
            ``reference [T+1, state_dim]`` are set too.
    """

    def __init__(self, exported: Mapping[str, Any]) -> None:
        kind = exported.get("kind")
        if kind not in _KINDS:
            raise ValueError(
                f"DeployedPolicy: unsupported policy kind {kind!r}; supported: "
                f"{', '.join(repr(k) for k in _KINDS)}"
            )
        self.kind = str(kind)
        self.tracking = kind == "rbf-tracking"
        needed = (*_ARRAYS, "spec", *(("state_spec", "tracked", "reference") * self.tracking))
        missing = [k for k in needed if k not in exported]
        if missing:
            raise ValueError(f"DeployedPolicy: missing entries {missing}")
        self.spec = _check_spec(exported["spec"])
        width = len(self.spec["names"])  # of the network input
        self.state_dim = width
        self._angles = self.spec["angles"]
        self._non_angles = [i for i in range(width) if i not in set(self._angles)]
        if self.tracking:
            self._init_tracking(exported)
        self.u_max = _finite_array(exported, "u_max", None).reshape(-1)
        self.centres = _finite_array(exported, "centres", 2)
        self.lengthscales = _finite_array(exported, "lengthscales", None).reshape(-1)
        self.weights = _finite_array(exported, "weights", 2)
        for key in ("u_max", "lengthscales"):
            a = getattr(self, key)
            if a.size and not (a > 0).all():
                i = int(np.argmax(~(a > 0)))
                raise ValueError(f"DeployedPolicy: {key}[{i}]: must be > 0, got {a[i]}")
        F = width + len(self._angles)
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
            k: v
            for k, v in exported.items()
            if k not in (*_ARRAYS, *_TRACKING_ARRAYS) and _jsonable(v) is not None
        }

    def _init_tracking(self, exported: Mapping[str, Any]) -> None:
        """Check and store ``state_spec``, ``tracked`` and ``reference`` of a tracking policy."""
        self.state_spec = _check_spec(exported["state_spec"], "state_spec")
        dx = len(self.state_spec["names"])
        tracked = exported["tracked"]
        tracked = [tracked] if isinstance(tracked, str) else list(np.ravel(tracked))
        for j, i in enumerate(tracked):
            if (
                isinstance(i, bool | np.bool_)
                or not isinstance(i, int | np.integer)
                or not (0 <= i < dx)
            ):
                raise ValueError(
                    f"DeployedPolicy: tracked[{j}]: {i!r} is not an index of a state component "
                    f"(0..{dx - 1})"
                )
        self.tracked = [int(i) for i in tracked]
        if len(self.spec["names"]) != dx + len(self.tracked) or (
            self.spec["angles"] != self.state_spec["angles"]
        ):
            raise ValueError(
                f"DeployedPolicy: spec: expected the {dx} state components followed by "
                f"{len(self.tracked)} tracking errors (same angles), got names "
                f"{self.spec['names']} and angles {self.spec['angles']}"
            )
        self.reference = _finite_array(exported, "reference", 2)
        if self.reference.shape[0] < 1 or self.reference.shape[1] != dx:
            raise ValueError(
                f"DeployedPolicy: reference: expected shape (T+1, {dx}), got {self.reference.shape}"
            )
        angles = set(self.state_spec["angles"])
        self._wrap = [k for k, i in enumerate(self.tracked) if i in angles]
        self.state_dim = dx

    def augment(self, x: np.ndarray, t: int | None) -> np.ndarray:
        """``[..., dx] -> [..., dx + k]``: the states followed by their tracking errors at step
        ``t`` (tracking policies only)."""
        if not self.tracking:
            raise ValueError("DeployedPolicy.augment: not a tracking policy")
        if t is None or isinstance(t, bool | np.bool_) or not isinstance(t, int | np.integer):
            raise ValueError(
                f"tracking policy: call it as policy(x, t) with the time step t, got t={t!r}"
            )
        if t < 0:
            raise ValueError(f"tracking policy: time step t must be >= 0, got {t}")
        r = self.reference[min(int(t), self.reference.shape[0] - 1)]
        e = r[self.tracked] - x[..., self.tracked]
        if self._wrap:
            e[..., self._wrap] = np.pi - np.mod(np.pi - e[..., self._wrap], 2.0 * np.pi)
        return np.concatenate([x, e], axis=-1)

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
            t: Time step; needed by a tracking policy (row ``min(t, T)`` of its reference),
                ignored otherwise (accepted so that the policy plugs into ``run_episode``).

        Returns:
            ``[du]`` or ``[M, du]`` inputs in ``[-u_max, u_max]``, always finite.

        Raises:
            ValueError: ``x`` is not a real number array (complex, text, objects), holds a NaN
                or an infinity (the first one is named), or has the wrong width. The policy
                never returns a NaN command: deciding what the rig does on a broken measurement
                is the caller's (e.g. ``u = 0``).
        """
        x = _checked_state(x)
        if x.ndim == 0 or x.shape[-1] != self.state_dim:
            if x.ndim == 0:
                raise ValueError(f"state is a scalar, policy expects width {self.state_dim}")
            raise ValueError(f"state has width {x.shape[-1]}, policy expects {self.state_dim}")
        if self.tracking:
            x = self.augment(x, t)
        inv = 1.0 / self.lengthscales
        z = self.features(x) * inv
        cz = self.centres * inv
        # -0.5 ||z - c||^2 = z.c - 0.5 ||z||^2 - 0.5 ||c||^2, as in RBFPolicy.basis
        with np.errstate(over="ignore", invalid="ignore"):  # huge states: handled below
            expo = z @ cz.T - 0.5 * (z * z).sum(-1, keepdims=True) - 0.5 * (cz * cz).sum(-1)
        # A huge finite state overflows ||z||^2 to inf and the expansion to inf - inf = nan;
        # the exact value there is a vanishing basis function.
        phi = np.exp(np.where(np.isnan(expo), -np.inf, expo))
        with np.errstate(over="ignore"):  # a tiny u_max: tanh(+-inf) = +-1, exact
            return self.u_max * np.tanh((phi @ self.weights) / self.u_max)

    def to_dict(self) -> dict[str, Any]:
        """Metadata plus the parameter arrays (numpy)."""
        d = dict(self.metadata)
        d.update(kind=self.kind, spec=self.spec)
        d.update({k: getattr(self, k) for k in _ARRAYS})
        if self.tracking:
            d.update(state_spec=self.state_spec, tracked=self.tracked, reference=self.reference)
        return d

    def to_json(self, path: str | os.PathLike) -> None:
        """Write every parameter as JSON (arrays as nested lists of floats, row-major)."""
        _atomic_write_text(path, self.json_text())

    def json_text(self) -> str:
        """The text :meth:`to_json` writes."""
        d = {k: _jsonable(v) for k, v in self.to_dict().items()}
        d["format_version"] = FORMAT_VERSION
        return json.dumps(d, indent=1)

    def to_c_header(
        self, path: str | os.PathLike, prefix: str = "policy", real: str = "double"
    ) -> None:
        """Write a C header (parameters and a ``static inline`` evaluator) for a microcontroller.

        See :mod:`mcpilco.deploy_c`; ``real`` is ``"double"`` or ``"float"``.
        """
        from mcpilco.deploy_c import write_c_header

        write_c_header(path, self, prefix=prefix, real=real)


def _checked_state(x: Any) -> np.ndarray:
    """``x`` as a float64 array of finite real numbers, or a ValueError saying what is wrong."""
    a = np.asarray(x)
    if np.iscomplexobj(a):
        raise ValueError("state: complex numbers are not a state; expected real numbers")
    if a.dtype.kind not in "biuf":
        raise ValueError(f"state: expected real numbers, got an array of dtype {a.dtype}")
    a = a.astype(np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"state{list(where)}: {a[where]} is not a finite number")
    return a


def _check_spec(spec: Any, field: str = "spec") -> dict[str, list[Any]]:
    """The ``spec`` entry (or ``field``): state ``names`` (strings) and index lists into them."""
    if not isinstance(spec, Mapping) or "names" not in spec:
        raise ValueError(
            f"DeployedPolicy: {field}: expected a table with 'names' (and 'angles', 'positions', "
            f"'velocities'), got {type(spec).__name__}"
        )
    names = spec["names"]
    if isinstance(names, str) or not all(isinstance(n, str | np.str_) for n in np.ravel(names)):
        raise ValueError(
            f"DeployedPolicy: {field}.names: expected a list of strings, got {names!r}"
        )
    out: dict[str, list[Any]] = {"names": [str(n) for n in np.ravel(names)]}
    for key in ("angles", "positions", "velocities"):
        idx = spec.get(key, ())
        if isinstance(idx, str):
            idx = [idx]
        idx = list(np.ravel(idx))
        for j, i in enumerate(idx):
            if (
                isinstance(i, bool | np.bool_)
                or not isinstance(i, int | np.integer)
                or not 0 <= i < len(out["names"])
            ):
                raise ValueError(
                    f"DeployedPolicy: {field}.{key}[{j}]: {i!r} is not an index of a state "
                    f"component (0..{len(out['names']) - 1})"
                )
        out[key] = [int(i) for i in idx]
    return out


def _finite_array(exported: Mapping[str, Any], key: str, ndim: int | None) -> np.ndarray:
    """``exported[key]`` as a finite float64 array (of ``ndim`` dimensions when given)."""
    try:
        raw = np.asarray(exported[key])
        if np.iscomplexobj(raw):
            raise ValueError("complex values")
        a = raw.astype(np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"DeployedPolicy: {key}: not an array of numbers ({e})") from None
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"DeployedPolicy: {key}: expected {ndim} dimensions, got shape {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        i = tuple(int(j) for j in bad[0])
        raise ValueError(f"DeployedPolicy: {key}{list(i)}: not a finite number ({a[i]})")
    return a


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
    """Write ``text`` (UTF-8) with :func:`mcpilco.runs.atomic_write_bytes`: a unique temporary
    in the same folder, flushed and fsynced, then renamed into place."""
    from mcpilco.runs import atomic_write_bytes  # numpy and the standard library only

    atomic_write_bytes(Path(path), text.encode("utf-8"))


def save_policy(path: str | os.PathLike, exported: Mapping[str, Any]) -> None:
    """Write an exported policy as ``.npz``: its arrays plus a JSON string ``metadata``.

    The file is written atomically (:func:`mcpilco.runs.atomic_write_bytes`: a unique temporary
    name, fsync, rename), so an interrupted or concurrent export never leaves a half file.
    Readable with ``np.load(path, allow_pickle=False)``.

    Args:
        path: Target file (conventionally ``policy.npz``).
        exported: ``RBFPolicy.export()`` or ``TrackingPolicy.export()``.
    """
    from mcpilco.runs import atomic_write_bytes  # numpy and the standard library only

    atomic_write_bytes(Path(path), _npz_bytes(exported))
    logger.debug("saved policy to %s", path)


def _npz_bytes(exported: Mapping[str, Any]) -> bytes:
    DeployedPolicy(exported)  # validate before writing
    names = [k for k in (*_ARRAYS, *_TRACKING_ARRAYS) if k in exported]
    arrays = {k: np.asarray(exported[k], dtype=np.float64) for k in names}
    meta = {k: _jsonable(v) for k, v in exported.items() if k not in names}
    meta["format_version"] = FORMAT_VERSION
    buf = io.BytesIO()
    np.savez(buf, metadata=np.array(json.dumps(meta)), **arrays)
    return buf.getvalue()


def write_exports(
    folder: str | os.PathLike, exported: Mapping[str, Any], stem: str = "policy"
) -> list[Path]:
    """Write every export form of a policy into ``folder`` (which must exist): ``STEM.npz``
    (:func:`save_policy`), ``STEM.json`` (:meth:`DeployedPolicy.to_json`) and the C header
    ``STEM.h`` (:meth:`DeployedPolicy.to_c_header`, C prefix ``policy``), all or nothing
    (:func:`mcpilco.runs.atomic_write_files`: a failure, e.g. a full disk, leaves none of them
    and names the path).

    ``mcpilco export`` and the outbox of ``mcpilco serve`` both write through this function.

    Returns:
        The paths written, in that order.
    """
    folder = Path(folder)
    npz, js, header = (folder / f"{stem}{ext}" for ext in (".npz", ".json", ".h"))
    deployed = DeployedPolicy(exported)  # validates before anything is written
    from mcpilco.deploy_c import c_header
    from mcpilco.runs import atomic_write_files  # numpy and the standard library only

    files = {
        npz: _npz_bytes(exported),
        js: deployed.json_text().encode("utf-8"),
        header: c_header(deployed).encode("utf-8"),
    }
    return atomic_write_files(files)


def load_policy(path: str | os.PathLike) -> DeployedPolicy:
    """Read a policy written by :func:`save_policy` (``.npz``) or ``to_json`` (``.json``)."""
    path = os.fspath(path)
    try:
        if path.endswith(".json"):
            with open(path, encoding="utf-8") as fh:
                d = json.load(fh)
        else:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in ("metadata", *_ARRAYS) if k not in data.files]
                if missing:
                    raise ValueError(f"missing entries {missing}")
                d = json.loads(str(data["metadata"]))
                if not isinstance(d, dict):
                    raise ValueError("metadata is not a JSON object")
                d.update({k: data[k] for k in (*_ARRAYS, *_TRACKING_ARRAYS) if k in data.files})
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, UnicodeDecodeError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable policy file ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(d).__name__}")
    version = d.get("format_version", FORMAT_VERSION)
    if isinstance(version, bool) or not isinstance(version, int):
        raise ValueError(f"{path}: format_version: expected an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{path}: policy format {version} is newer than supported {FORMAT_VERSION}"
        )
    try:
        return DeployedPolicy(d)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
