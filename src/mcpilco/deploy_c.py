"""C header export of an RBF policy, for a microcontroller control loop.

Like :mod:`mcpilco.deploy` this module imports only numpy and the standard library. The header
holds the parameters as ``static const`` arrays and one ``static inline`` function that evaluates
the squashed RBF policy with the same formula as :class:`mcpilco.deploy.DeployedPolicy`::

    u = u_max * tanh(sum_i w_i exp(-0.5 ||(f(x) - c_i) / lambda||^2) / u_max)

where ``f(x)`` holds the non-angle state components in state order, then ``sin`` and then ``cos``
of each angle (unrolled into the generated feature function). Nothing is allocated and nothing is
linked but ``libm``.

The generated C (for prefix ``policy``)::

    #define POLICY_STATE_DIM 4
    static const double policy_u_max[1] = {...};
    static const double policy_centres[200][5] = {...};
    static const double policy_lengthscales[5] = {...};
    static const double policy_weights[200][1] = {...};
    static inline void policy_features(const double x[4], double f[5]);
    static inline void policy_eval(const double x[4], double u[1]);

Example:
    >>> from mcpilco.deploy import load_policy                  # doctest: +SKIP
    >>> write_c_header("policy.h", load_policy("policy.npz"))    # doctest: +SKIP
"""

from __future__ import annotations

import math
import os
import re
from typing import Any

import numpy as np

__all__ = ["c_header", "write_c_header"]

_REALS = {"double": ("", ""), "float": ("f", "f")}  # literal suffix, libm function suffix


def _literal(v: float, real: str, where: str) -> str:
    if not math.isfinite(v):
        raise ValueError(f"C header: {where} is not finite ({v}); cannot export")
    if real == "double":
        text = repr(float(v))  # shortest text that reads back to the same double
    else:
        text = f"{float(v):.9g}"  # enough digits to round-trip a float
    if not any(ch in text for ch in ".eE"):
        text += ".0"
    return text + _REALS[real][0]


def _array(name: str, a: np.ndarray, real: str, indent: str = "    ") -> str:
    """``static const REAL name[d0][d1] = {...};`` with one row per line."""
    dims = "".join(f"[{d}]" for d in a.shape)
    if a.ndim == 1:
        body = ", ".join(_literal(v, real, f"{name}[{i}]") for i, v in enumerate(a))
        return f"static const {real} {name}{dims} = {{{body}}};"
    rows = []
    for i, row in enumerate(a):
        vals = ", ".join(_literal(v, real, f"{name}[{i}][{j}]") for j, v in enumerate(row))
        rows.append(f"{indent}{{{vals}}}")
    return f"static const {real} {name}{dims} = {{\n" + ",\n".join(rows) + "\n};"


def c_header(policy: Any, prefix: str = "policy", real: str = "double") -> str:
    """The C header text of a deployed RBF policy.

    Args:
        policy: A :class:`mcpilco.deploy.DeployedPolicy` (anything with its attributes
            ``spec``, ``state_dim``, ``input_dim``, ``num_basis``, ``u_max``, ``centres``,
            ``lengthscales``, ``weights``).
        prefix: C identifier prefix of every generated name (``policy_eval``, ``POLICY_...``).
        real: ``"double"`` (matches the numpy loader to rounding) or ``"float"`` (single
            precision arithmetic and ``expf``/``tanhf``, for FPUs without doubles).

    Returns:
        The header source.

    Raises:
        ValueError: for a prefix that is not a C identifier, an unknown ``real``, or a parameter
            that is not finite (named by array and index).
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix):
        raise ValueError(f"C header: prefix {prefix!r} is not a C identifier")
    if real not in _REALS:
        raise ValueError(f"C header: real {real!r} is not known; choose one of {tuple(_REALS)}")
    fn = _REALS[real][1]
    # state names only appear inside C comments; keep them from closing the comment
    names = [str(n).replace("*/", "* /") for n in policy.spec["names"]]
    angles = list(policy.spec["angles"])
    non_angles = [i for i in range(policy.state_dim) if i not in set(angles)]
    dx, du, nb = policy.state_dim, policy.input_dim, policy.num_basis
    nf = dx + len(angles)
    up = prefix.upper()
    feature_lines = []
    for k, i in enumerate(non_angles):
        feature_lines.append(f"    f[{k}] = x[{i}]; /* {names[i]} */")
    for k, i in enumerate(angles):
        feature_lines.append(
            f"    f[{len(non_angles) + k}] = sin{fn}(x[{i}]); /* sin({names[i]}) */"
        )
    for k, i in enumerate(angles):
        j = len(non_angles) + len(angles) + k
        feature_lines.append(f"    f[{j}] = cos{fn}(x[{i}]); /* cos({names[i]}) */")
    half = _literal(0.5, real, "0.5")
    zero = _literal(0.0, real, "0")
    state_doc = ", ".join(f"{i}: {n}" for i, n in enumerate(names))
    return f"""\
/* Squashed RBF policy exported by mcpilco (generated file; do not edit).
 *
 * u = u_max * tanh(sum_i w_i exp(-0.5 ||(f(x) - c_i) / lambda||^2) / u_max)
 * f(x): non-angle state components in state order, then sin, then cos of each angle.
 * State x[{dx}] ({state_doc}).
 * Output u[{du}], inside [-u_max, u_max] by the tanh squashing.
 * Arithmetic: {real}. Link with -lm.
 */
#ifndef {up}_H
#define {up}_H

#include <math.h>

#define {up}_STATE_DIM {dx}
#define {up}_INPUT_DIM {du}
#define {up}_FEATURE_DIM {nf}
#define {up}_NUM_BASIS {nb}

{_array(f"{prefix}_u_max", np.asarray(policy.u_max), real)}
{_array(f"{prefix}_lengthscales", np.asarray(policy.lengthscales), real)}
{_array(f"{prefix}_centres", np.asarray(policy.centres), real)}
{_array(f"{prefix}_weights", np.asarray(policy.weights), real)}

/* Policy features f[{nf}] of the state x[{dx}]. */
static inline void {prefix}_features(const {real} x[{dx}], {real} f[{nf}])
{{
{chr(10).join(feature_lines)}
}}

/* Policy input u[{du}] for the state x[{dx}]. */
static inline void {prefix}_eval(const {real} x[{dx}], {real} u[{du}])
{{
    {real} f[{nf}];
    {real} acc[{du}];
    int i, j, k;
    {prefix}_features(x, f);
    for (k = 0; k < {du}; ++k) {{
        acc[k] = {zero};
    }}
    for (i = 0; i < {nb}; ++i) {{
        {real} d2 = {zero};
        {real} phi;
        for (j = 0; j < {nf}; ++j) {{
            const {real} z = (f[j] - {prefix}_centres[i][j]) / {prefix}_lengthscales[j];
            d2 += z * z;
        }}
        phi = exp{fn}(-{half} * d2);
        for (k = 0; k < {du}; ++k) {{
            acc[k] += {prefix}_weights[i][k] * phi;
        }}
    }}
    for (k = 0; k < {du}; ++k) {{
        u[k] = {prefix}_u_max[k] * tanh{fn}(acc[k] / {prefix}_u_max[k]);
    }}
}}

#endif /* {up}_H */
"""


def write_c_header(
    path: str | os.PathLike, policy: Any, prefix: str = "policy", real: str = "double"
) -> None:
    """Write :func:`c_header` to ``path`` (via a temporary file renamed into place)."""
    text = c_header(policy, prefix=prefix, real=real)
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)
