"""The whole particle rollout as one compiled kernel (numba) with a hand-written backward.

:class:`mcpilco.rollout.FusedStep` makes each time step one autograd node, but a step still
dispatches about 185 torch operations (forward and backward), which on the reference
cart-pole costs more than its arithmetic. :class:`RolloutKernel` takes all ``T`` steps of the
same computation (features, RBF policy, fused GP prediction of :mod:`mcpilco.gp.fused`,
reparameterised sample, output bounds, integration) as one :class:`torch.autograd.Function`
whose forward and backward are numba-compiled loops over the particles, with BLAS (``np.dot``)
for the products with ``N`` or ``nb`` columns: per step and GP ``[K_se, phi] @ [W1; W2]``,
``(K_se * A) @ [c, 1]`` and the policy's ``z @ c'^T``, ``P @ W'``. The backward keeps what
:mod:`mcpilco.gp.fused` keeps (``B x M x (D + S)`` terms per step, no ``B x M x N`` tensor)
and, like the torch path, the policy's ``M x nb`` activations of every step; it takes the
policy's part of a step in one pass over its activations, and the polynomial terms with the
particles innermost, so that both vectorise.

Same maths as the torch path, same numbers up to floating-point rounding, in the dtype of the
tensors (float64 or float32). It applies where :class:`~mcpilco.rollout.FusedStep` does, with a
SE, polynomial (MPK), SE + MPK or SE + linear kernel on a feature map of the form
:class:`~mcpilco.gp.features.TrigForm` (``furuta``, ``cartpole``), on the CPU and when numba can
be imported, without a generic ``observe``; MC-PILCO4PMS's measurement chain
(:func:`mcpilco.rollout.pms_rollout`: noisy positions, filtered finite-difference velocities,
the policy on the estimate) runs inside it.
``optim.kernel`` chooses (``"auto"``: this kernel where it applies, ``"torch"``: never,
``"numba"``: like auto but numba must be importable). The compiled code is cached on disk
(numba ``cache=True``); where no cache directory is writable it is compiled in every process
instead (about as long as the first call of a cached one). ``tests/test_rollout_kernel.py``
and ``tests/test_pms.py`` check states, inputs and gradients against the torch paths.
"""

from __future__ import annotations

import ctypes
import logging
import os
import threading
import warnings
import weakref
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mcpilco.numerics import exp_floor

log = logging.getLogger(__name__)

KERNELS = ("auto", "numba", "torch")
"""Values of ``optim.kernel`` (see the module docstring)."""
FEATURES = 2
"""The GP's linear part in the compiled loops (their ``poly`` argument): 0 none, 1 a polynomial
kernel (``idx``: the factors of its monomials), ``FEATURES`` a feature map of
:class:`~mcpilco.gp.features.TrigForm` (``idx[0]``: the query columns of the input, the two
velocities, sin and cos, then ``n_sq``; its ``ratio`` is the constants' ``cst[5]``)."""

try:  # numba is a dependency, but the torch path must keep working without it
    import numba

    _IMPORT_ERROR: str | None = None
except Exception as e:  # pragma: no cover - depends on the installation
    numba = None
    _IMPORT_ERROR = f"{type(e).__name__}: {e}"


def available() -> bool:
    """Whether numba can be imported (the kernel can run)."""
    return numba is not None


def import_error() -> str | None:
    """Why numba cannot be imported, or None."""
    return _IMPORT_ERROR


def check_kernel(value: str, field: str = "optim.kernel") -> None:
    """Refuse an unknown kernel name, or ``"numba"`` without numba (ValueError naming
    ``field``)."""
    if value not in KERNELS:
        raise ValueError(f"{field}: {value!r} is not allowed; choose one of {list(KERNELS)}")
    if value == "numba" and numba is None:
        raise ValueError(
            f"{field}: 'numba' needs the numba package, which cannot be imported "
            f"({_IMPORT_ERROR}); use 'auto' or 'torch'"
        )


def _jit(fn=None, **opts):
    """``numba.njit(cache=True)``, without the disk cache where numba finds no place for it."""
    if fn is None:
        return lambda f: _jit(f, **opts)
    if numba is None:  # pragma: no cover
        return fn
    try:
        return numba.njit(cache=True, nogil=True, **opts)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(nogil=True, **opts)(fn)


# --------------------------------------------------------------------------------------------
# exp: numba's np.exp is a scalar libm call (about 20 ns here against torch's 3 ns); this one
# vectorises. 2^k exp(r) with k = round(x / ln 2), |r| <= ln(2) / 2 and the degree-13 Taylor
# polynomial of exp(r) (truncation below 1e-17 relative): within 1.01 ulp of numpy's exp over
# [-708, 709] (tests/test_rollout_kernel.py), NaN for NaN, inf above 709.78 and 0 below -708
# (no subnormal results; the callers clamp the exponents at -700 anyway). The only
# fast-math flag is "contract" (multiply-adds as FMAs: one rounding instead of two).


if numba is not None:
    from llvmlite import ir as _ir
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic

    def _bitcast(src, dst, ir_dst):
        """An intrinsic reinterpreting the bits of a ``src`` value as ``dst``."""

        @_intrinsic
        def cast(typingctx, x):  # pragma: no cover - compiled
            def codegen(context, builder, signature, args):
                return builder.bitcast(args[0], ir_dst)

            return dst(src), codegen

        return cast

    _f64_bits = _bitcast(_types.float64, _types.int64, _ir.IntType(64))
    _bits_f64 = _bitcast(_types.int64, _types.float64, _ir.DoubleType())
    _f32_bits = _bitcast(_types.float32, _types.int32, _ir.IntType(32))
    _bits_f32 = _bitcast(_types.int32, _types.float32, _ir.FloatType())


def _jit_exp(fn):
    if numba is None:  # pragma: no cover
        return fn
    try:
        return numba.njit(cache=True, nogil=True, fastmath={"contract"})(fn)
    except RuntimeError:
        return numba.njit(nogil=True, fastmath={"contract"})(fn)


@_jit_exp
def _exp(v):  # pragma: no cover - compiled
    """``exp`` of a float64 ``v`` (see above); the callers' loops vectorise it."""
    kd = v * 1.4426950408889634 + 6755399441055744.0  # 1.5 * 2^52: round to an integer
    ki = _f64_bits(kd)
    kd = kd - 6755399441055744.0
    r = (v - kd * 6.93147180369123816490e-01) - kd * 1.90821492927058770002e-10  # ln 2 hi, lo
    p = 1.0 / 6227020800.0
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    if v < -708.0:
        return 0.0
    if v > 709.78:
        return np.inf
    return p * _bits_f64((ki - 0x4338000000000000 + 1023) << 52)


# The float32 twin, in float32 throughout (eight lanes where float64 has four): k =
# round(x / ln 2) by 1.5 * 2^23, ln 2 split as Cephes does (0.693359375 - 2.12194440e-4), the
# degree-7 Taylor polynomial of exp(r) (truncation below 6e-9 relative); within 1 ulp of the
# correctly rounded float32 value over [-86.6, 88.7] (tests/test_rollout_kernel.py), 0 below
# -86.6 (no subnormal results; the callers clamp at -80), inf above 88.72.
_F32 = np.float32


@_jit_exp
def _exp32(v):  # pragma: no cover - compiled
    """``exp`` of a float32 ``v`` (see above)."""
    kd = v * _F32(1.4426950408889634) + _F32(12582912.0)
    ki = _f32_bits(kd)
    kd = kd - _F32(12582912.0)
    r = (v - kd * _F32(0.693359375)) + kd * _F32(2.12194440e-4)
    p = _F32(1.0 / 5040.0)
    p = p * r + _F32(1.0 / 720.0)
    p = p * r + _F32(1.0 / 120.0)
    p = p * r + _F32(1.0 / 24.0)
    p = p * r + _F32(1.0 / 6.0)
    p = p * r + _F32(0.5)
    p = p * r + _F32(1.0)
    p = p * r + _F32(1.0)
    if v < _F32(-86.6):
        return _F32(0.0)
    if v > _F32(88.72):
        return _F32(np.inf)
    # (2 p) 2^(k - 1): 2^k itself overflows for k = 128 (x above 88.38)
    return (p + p) * _bits_f32((ki - np.int32(0x4B400000) + np.int32(126)) << np.int32(23))


def _exp_t(v):
    """``exp`` in the dtype of ``v``: :func:`_exp32` for float32, :func:`_exp` otherwise."""
    return np.exp(v)


if numba is not None:
    from numba.extending import overload as _overload

    @_overload(_exp_t, jit_options={"fastmath": {"contract"}})
    def _exp_t_impl(v):  # pragma: no cover - compiled
        if v == _types.float32:
            return lambda v: _exp32(v)
        return lambda v: _exp(np.float64(v))


# --------------------------------------------------------------------------------------------
# The compiled loops. Every scalar constant comes in the tensors' dtype through ``cst`` (a
# float64 literal would promote float32 arithmetic): cst = [exp floor, 0.5, 1, 0, 2, the ratio
# of a TrigForm feature map].


@_jit
def _features(x, lin, ang, f):  # pragma: no cover - compiled
    """``f [M, F]`` = non-angle components, sines, cosines of the angles of ``x [M, dx]``."""
    nl, na = lin.shape[0], ang.shape[0]
    for m in range(x.shape[0]):
        for j in range(nl):
            f[m, j] = x[m, lin[j]]
        for j in range(na):
            v = x[m, ang[j]]
            f[m, nl + j] = np.sin(v)
            f[m, nl + na + j] = np.cos(v)


@_jit
def _policy_forward(f, inv, czt, czn, z, p, has_mask, mask, t, cst):  # pragma: no cover
    """The RBF policy's activations ``p [M, nb]`` = exp(z c'^T - |z|^2/2 - |c'|^2/2) * keep of
    the features ``f [M, F]`` at step ``t`` (``z`` = f * inv: scratch)."""
    floor, half, zero = cst[0], cst[1], cst[3]
    m_num, nf, nb = f.shape[0], f.shape[1], czt.shape[1]
    for i in range(m_num):
        for j in range(nf):
            z[i, j] = f[i, j] * inv[j]
    np.dot(z, czt, p)
    for i in range(m_num):
        zz = zero
        for j in range(nf):
            zz += z[i, j] * z[i, j]
        zz *= half
        for k in range(nb):
            e = p[i, k] + czn[k] - zz
            if e < floor:
                e = floor
            e = _exp_t(e)
            if has_mask and mask[t, i, k] == 0:
                e = zero
            p[i, k] = e


@_jit
def _gp_queries(f, act, umax, su, u_t, q):  # pragma: no cover - compiled
    """The bounded inputs ``u_t [M, du]`` = u_max tanh(act / u_max) (``su``: the tanh) and the
    GP queries ``q [M, F + du]`` = [f, u]."""
    nf, du = f.shape[1], act.shape[1]
    for i in range(f.shape[0]):
        for j in range(nf):
            q[i, j] = f[i, j]
        for k in range(du):
            sv = np.tanh(act[i, k] / umax[k])
            su[i, k] = sv
            u = umax[k] * sv
            u_t[i, k] = u
            q[i, nf + k] = u


@_jit
def _monomials(q, idx, kp, n, one):  # pragma: no cover - compiled
    """The monomials of ``[q, 1]`` (``idx [S, degree]``: their factors) into ``kp[:, n:]``."""
    dq, deg = q.shape[1], idx.shape[1]
    for i in range(q.shape[0]):
        for s in range(idx.shape[0]):
            v = one
            for c in range(deg):
                j = idx[s, c]
                v = v * (q[i, j] if j < dq else one)
            kp[i, n + s] = v


@_jit
def _trig_features(q, cols, kp, n, one, ratio):  # pragma: no cover - compiled
    """A feature map of :class:`~mcpilco.gp.features.TrigForm` (``furuta``, ``cartpole``) of
    the queries ``q`` into ``kp[:, n:n + 8 + n_sq]``: with ``base = (u, v1, v2, s)`` (``cols``:
    their columns in ``q``, then that of ``c``, then ``n_sq``), ``[base, c base, s^2 base[4 -
    n_sq:]] / (1 + ratio s^2)``."""
    n_sq = cols[5]
    for i in range(q.shape[0]):
        s, c = q[i, cols[3]], q[i, cols[4]]
        s2 = s * s
        r = one / (one + ratio * s2)
        for j in range(4):
            v = q[i, cols[j]] * r
            kp[i, n + j] = v
            kp[i, n + 4 + j] = c * v
        for j in range(n_sq):
            kp[i, n + 8 + j] = s2 * q[i, cols[4 - n_sq + j]] * r


@_jit
def _linear_terms(q, poly, idx, kp, n, cst):  # pragma: no cover - compiled
    """The linear part's terms of the queries into ``kp[:, n:]``: the features of a
    ``TrigForm`` map or the monomials (``poly``, ``idx``: see :data:`FEATURES`)."""
    if poly == FEATURES:
        _trig_features(q, idx[0], kp, n, cst[2], cst[5])
    else:
        _monomials(q, idx, kp, n, cst[2])


@_jit
def _se_products(q, il, ct, cbase, w12, c1, aq, ka, kp, r, sb, cst):  # pragma: no cover - compiled
    """One output's SE terms: ``kp[:, :N]`` = K_se / s2 of the queries ``q`` (lengthscales
    ``1 / il``), ``r`` = kp [W1; W2] = [K_se A, K alpha, A Psi^T, K_se (alpha [c, 1])] and
    ``sb`` = (K_se * A) [c, 1] (``aq``, ``ka``: scratch)."""
    floor, half, zero = cst[0], cst[1], cst[3]
    m_num, dq, n = q.shape[0], q.shape[1], ct.shape[1]
    for i in range(m_num):
        for j in range(dq):
            aq[i, j] = q[i, j] * il[j]
    np.dot(aq, ct, ka)  # a . c
    for i in range(m_num):
        aa = zero
        for j in range(dq):
            aa += aq[i, j] * aq[i, j]
        aa *= half
        for c in range(n):
            e = ka[i, c] + cbase[c] - aa
            if e < floor:
                e = floor
            elif e > zero:
                e = zero
            kp[i, c] = _exp_t(e)
    np.dot(kp, w12, r)
    for i in range(m_num):
        for c in range(n):
            ka[i, c] = kp[i, c] * r[i, c]
    np.dot(ka, c1, sb)


@_jit(inline="always")
def _mean_quad(i, b, se, poly, n, ns, kp, r, sb, gb, palpha, zero):  # pragma: no cover - compiled
    """Particle ``i``'s standardised posterior mean and quadratic variance term ``k^T K^-1 k``
    of output ``b``."""
    if not se:
        mean = zero
        quad = zero
        for s in range(ns):
            v = kp[i, s]
            mean += v * palpha[b, s]
            quad += gb[i, s] * v
        return mean, quad
    mean = r[i, n]
    quad = sb[i, sb.shape[1] - 1]
    if poly:
        acc = zero
        for s in range(ns):
            acc += r[i, n + 1 + s] * kp[i, n + s]
        quad = quad + acc
    return mean, quad


@_jit
def _save_terms(ts, b, se, poly, n, ns, r, sb, gb, q_s, s_s, g_s):  # pragma: no cover - compiled
    """What the backward needs of output ``b``, at ``ts``: the columns K_se (alpha [c, 1]) of
    ``r`` (``q_s``) and ``sb`` (``s_s``) for the SE terms; the columns A Psi^T of ``r`` (or
    ``gb`` without SE) by particle (``g_s [.., ns, M]``: particles innermost, as the backward's
    loops take them)."""
    if se:
        dq1 = sb.shape[1]
        w = r.shape[1]
        q_s[ts, b] = r[:, w - dq1 :]
        s_s[ts, b] = sb
    if poly:
        src = r[:, n + 1 : n + 1 + ns] if se else gb[:, :]
        dst = g_s[ts, b]
        for s in range(ns):
            for i in range(src.shape[0]):
                dst[s, i] = src[i, s]


@_jit
def _gp_output(
    t, ts, b, se, poly, n, ns, kp, r, sb, gb, dpoly, palpha, s2, ymean, ystd, yvar, nvar,
    vfloor, sample, eps, bounded, lo, hi, cst, q_s, s_s, g_s, keep_s, sd_s, ins_s, d,
):  # fmt: skip  # pragma: no cover - compiled
    """Output ``b`` of every particle at step ``t`` into ``d[:, b]``: the posterior mean plus,
    when ``sample``, its standard deviation times ``eps``, clipped to ``[lo, hi]`` when
    ``bounded`` (saving the variance's keep mask, the deviation and the clip mask at ``ts``)."""
    _save_terms(ts, b, se, poly, n, ns, r, sb, gb, q_s, s_s, g_s)
    for i in range(kp.shape[0]):
        mean, quad = _mean_quad(i, b, se, poly, n, ns, kp, r, sb, gb, palpha, cst[3])
        if se:
            diag = dpoly[i] + s2[b] if poly else s2[b]
        else:
            diag = dpoly[i]
        var = diag - quad + nvar[b]
        keep_s[ts, b, i] = var > vfloor
        if var < vfloor:
            var = vfloor
        mean = ymean[b] + mean * ystd[b]
        var = var * yvar[b]
        if sample:
            sd = np.sqrt(var)
            sd_s[ts, i, b] = sd
            out = mean + sd * eps[t, i, b]
        else:
            out = mean
        if bounded:
            oc = out
            if oc < lo[b]:
                oc = lo[b]
            if oc > hi[b]:
                oc = hi[b]
            ins_s[ts, i, b] = oc == out
            out = oc
        d[i, b] = out


@_jit
def _poly_diag(kp, coef, n, dpoly, zero):  # pragma: no cover - compiled
    """``dpoly [M]`` = sum_s coef_s phi_s^2 of the monomials ``kp[:, n:]`` (one output)."""
    for i in range(kp.shape[0]):
        acc = zero
        for s in range(coef.shape[0]):
            v = kp[i, n + s]
            acc += v * v * coef[s]
        dpoly[i] = acc


@_jit
def _integrate(x, d, a_mat, b_mat, x_next, zero):  # pragma: no cover - compiled
    """``x_next`` = x A^T + d B^T."""
    dx, nout = x.shape[1], d.shape[1]
    for i in range(x.shape[0]):
        for j in range(dx):
            acc = zero
            for c in range(dx):
                acc += x[i, c] * a_mat[j, c]
            for c in range(nout):
                acc += d[i, c] * b_mat[j, c]
            x_next[i, j] = acc


@_jit
def _filter_state(chain, m_num, dx, dt):  # pragma: no cover - compiled
    """Scratch for the estimator of ``chain`` (see :meth:`RolloutKernel.chain`): the filter
    state ``prev [M, nv]``, ``zf [M, nv, order]`` (or their adjoints) and an estimate (or its
    gradient) ``[M, dx]``; empty without a chain."""
    pms, vel, fa = chain[0], chain[3], chain[6]
    nv = vel.shape[0] if pms else 0
    order = fa.shape[0] - 1 if pms else 0
    return np.zeros((m_num, nv), dt), np.zeros((m_num, nv, order), dt), np.empty((m_num, dx), dt)


@_jit
def _estimate(t, states, chain, prev, zf, xh):  # pragma: no cover - compiled
    """MC-PILCO4PMS's online estimate ``xh [M, dx]`` of the particles at step ``t``
    (:class:`mcpilco.measurement.OnlineEstimator`; ``states`` up to step ``t``): the measured
    components ``meas`` (each from ``delay`` steps back, no earlier than step 0) plus their
    noise ``noise[t]``; each estimated velocity ``vel[k]`` the low-pass filtered (``fb``,
    ``fa``) finite difference of its measured source ``src[k]`` (``prev``, ``zf``: the filter
    state)."""
    noise, meas, vel, src, fb, fa, fdt, delay = chain[1:9]
    nz = zf.shape[2]
    lagged = delay.shape[0] > 0
    for i in range(xh.shape[0]):
        for c in range(meas.shape[0]):
            tc = max(t - delay[c], 0) if lagged else t
            xh[i, meas[c]] = states[tc, i, meas[c]] + noise[t, i, c]
        for k in range(vel.shape[0]):
            s = xh[i, src[k]]
            if t == 0:
                prev[i, k] = s
                for j in range(nz):
                    zf[i, k, j] = s * 0
                xh[i, vel[k]] = s * 0
                continue
            v = (s - prev[i, k]) / fdt
            prev[i, k] = s
            out = fb[0] * v
            if nz > 0:
                out += zf[i, k, 0]
            for j in range(nz):
                zn = fb[j + 1] * v - fa[j + 1] * out
                if j + 1 < nz:
                    zn += zf[i, k, j + 1]
                zf[i, k, j] = zn
            xh[i, vel[k]] = out


@_jit
def _estimate_backward(t, gxh, gx, chain, lam_p, lam_z, gy, pend):  # pragma: no cover - compiled
    """The gradient ``gxh [M, dx]`` on the estimate of step ``t`` onto the measurements
    (``gy``, scratch) and from them onto the particles' state: ``gx`` (step ``t``) for an
    undelayed component, ``pend[t - delay]`` (added to the gradient of that step when the
    backward reaches it) for a delayed one; and through the filter state onto earlier steps
    (``lam_p``, ``lam_z``: the adjoints of the filter state after step ``t``, updated to those
    after step ``t - 1``)."""
    meas, vel, src, fb, fa, fdt, delay = chain[2:9]
    nz = lam_z.shape[2]
    lagged = delay.shape[0] > 0
    for i in range(gx.shape[0]):
        for c in range(meas.shape[0]):
            gy[i, meas[c]] = gxh[i, meas[c]]
        for k in range(vel.shape[0]):
            if t == 0:  # the estimator starts at the first measurement, velocities zero
                gy[i, src[k]] += lam_p[i, k]
                continue
            g_out = gxh[i, vel[k]]
            for j in range(nz):
                g_out -= lam_z[i, k, j] * fa[j + 1]
            g_v = fb[0] * g_out
            for j in range(nz):
                g_v += lam_z[i, k, j] * fb[j + 1]
            g_v = g_v / fdt
            gy[i, src[k]] += g_v + lam_p[i, k]
            lam_p[i, k] = -g_v
            for j in range(nz - 1, 0, -1):
                lam_z[i, k, j] = lam_z[i, k, j - 1]
            if nz > 0:
                lam_z[i, k, 0] = g_out
        for c in range(meas.shape[0]):
            if lagged and delay[c] > 0:
                pend[max(t - delay[c], 0), i, c] += gy[i, meas[c]]
            else:
                gx[i, meas[c]] += gy[i, meas[c]]


@_jit
def _forward(
    x0, a_mat, b_mat, lin, ang, inv, czt, czn, w_eff, umax,
    se, poly, il, ct, cbase, w12, c1, idx, coef, palpha, pkp, s2,
    ymean, ystd, yvar, nvar, vfloor, sample, eps, has_mask, mask, bounded, lo, hi, cst, save,
    chain, states, inputs, pp, su_s, q_s, s_s, g_s, keep_s, sd_s, ins_s, qq_s, est, fq_s,
):  # fmt: skip  # pragma: no cover - compiled
    t_steps, m_num, dx = inputs.shape[0], x0.shape[0], x0.shape[1]
    du, nf = inputs.shape[2], czt.shape[0]
    dq, nout = nf + du, ymean.shape[0]
    n = ct.shape[2] if se else 0
    ns = coef.shape[1] if poly else 0
    zero = cst[3]
    dt = x0.dtype
    f = np.empty((m_num, nf), dt)
    z = np.empty((m_num, nf), dt)
    act = np.empty((m_num, du), dt)
    kp = np.empty((m_num, n + ns), dt)  # [K_se / s2, phi]
    ka = np.empty((m_num, n), dt)
    r = np.empty((m_num, w12.shape[2]), dt)
    sb = np.empty((m_num, dq + 1), dt)
    gb = np.empty((m_num, ns), dt)
    aq = np.empty((m_num, dq), dt)
    dpoly = np.empty(m_num, dt)
    d = np.empty((m_num, nout), dt)
    pms = chain[0]
    prev, zf, _ = _filter_state(chain, m_num, dx, dt)
    for i in range(m_num):
        for j in range(dx):
            states[0, i, j] = x0[i, j]
    for t in range(t_steps):
        ts = t if save else 0
        _features(states[t], lin, ang, f)
        p = pp[ts]
        if pms:  # the policy sees the online estimate, the model the particle
            _estimate(t, states, chain, prev, zf, est[t])
            _features(est[t], lin, ang, fq_s[ts])
            _policy_forward(fq_s[ts], inv, czt, czn, z, p, has_mask, mask, t, cst)
        else:
            _policy_forward(f, inv, czt, czn, z, p, has_mask, mask, t, cst)
        np.dot(p, w_eff, act)
        q = qq_s[ts]
        _gp_queries(f, act, umax, su_s[ts], inputs[t], q)
        if poly:
            _linear_terms(q, poly, idx, kp, n, cst)
        for b in range(nout):
            if poly:
                _poly_diag(kp, coef[b], n, dpoly, zero)
            if se:
                _se_products(q, il[b], ct[b], cbase[b], w12[b], c1[b], aq, ka, kp, r, sb, cst)
            else:
                np.dot(kp, pkp[b], gb)  # phi Psi Kinv Psi^T
            _gp_output(
                t, ts, b, se, poly, n, ns, kp, r, sb, gb, dpoly, palpha, s2, ymean, ystd, yvar,
                nvar, vfloor, sample, eps, bounded, lo, hi, cst, q_s, s_s, g_s, keep_s, sd_s,
                ins_s, d,
            )  # fmt: skip
        _integrate(states[t], d, a_mat, b_mat, states[t + 1], zero)
    if pms:
        _estimate(t_steps, states, chain, prev, zf, est[t_steps])


@_jit
def _output_grads(
    i, t, g_states, carry, a_mat, b_mat, ystd, yvar, sample, eps, bounded, cst,
    keep_s, sd_s, ins_s, gx, gd, gm, gv,
):  # fmt: skip  # pragma: no cover - compiled
    """Particle ``i``'s gradients at step ``t`` on its state (``gx``), on the model outputs
    (``gd``) and on each output's standardised mean (``gm[:, i]``) and variance
    (``gv[:, i]``)."""
    half, zero = cst[1], cst[3]
    dx, nout = a_mat.shape[0], ystd.shape[0]
    for b in range(nout):
        acc = zero
        for c in range(dx):
            acc += (g_states[t + 1, i, c] + carry[i, c]) * b_mat[c, b]
        if bounded and not ins_s[t, i, b]:
            acc = zero
        gd[i, b] = acc
    for j in range(dx):
        acc = zero
        for c in range(dx):
            acc += (g_states[t + 1, i, c] + carry[i, c]) * a_mat[c, j]
        gx[i, j] = acc
    for b in range(nout):
        gm[b, i] = gd[i, b] * ystd[b]
        if sample and keep_s[t, b, i]:
            gv[b, i] = gd[i, b] * eps[t, i, b] * (half / sd_s[t, i, b]) * yvar[b]
        else:
            gv[b, i] = zero


@_jit
def _se_query_grads(i, t, q, il, q_s, s_s, gm, gv, gq, two):  # pragma: no cover - compiled
    """Add the SE terms' gradient on particle ``i``'s GP query to ``gq[i]``."""
    dq = q.shape[1]
    for b in range(gm.shape[0]):
        q1, s1, g2 = q_s[t, b, i, dq], s_s[t, b, i, dq], -two * gv[b, i]
        for j in range(dq):
            aj = q[i, j] * il[b, j]
            gaj = gm[b, i] * (q_s[t, b, i, j] - aj * q1) + g2 * (s_s[t, b, i, j] - aj * s1)
            gq[i, j] += gaj * il[b, j]


@_jit
def _poly_query_grads(
    q, idx, coef, palpha, gst, gmt, gvt, qt, buf, gqt, gq, cst
):  # pragma: no cover
    """Add the polynomial terms' gradient on every particle's GP query ``q`` at one step to
    ``gq``, computed with the particles innermost so that the loops vectorise: ``gst [nout, ns,
    M]``: the saved columns A Psi^T, ``gmt``, ``gvt [nout, M]``: the gradients on the
    standardised means and variances; ``qt [dq + 1, M]`` ([q, 1]^T), ``gqt [dq, M]`` and ``buf
    [3, M]`` (a monomial, its gradient, a partial product): scratch."""
    one, zero, two = cst[2], cst[3], cst[4]
    dq, m_num = gqt.shape[0], gqt.shape[1]
    ns, deg, nout = idx.shape[0], idx.shape[1], gmt.shape[0]
    phi, gphi, h = buf[0], buf[1], buf[2]
    for i in range(m_num):
        for j in range(dq):
            qt[j, i] = q[i, j]
    qt[dq] = one
    gqt[:] = zero
    for s in range(ns):
        phi[:] = one
        for c in range(deg):
            row = qt[idx[s, c]]
            for i in range(m_num):
                phi[i] *= row[i]
        gphi[:] = zero
        for b in range(nout):
            pa, cf, gsb, gmb, gvb = palpha[b, s], two * coef[b, s], gst[b, s], gmt[b], gvt[b]
            for i in range(m_num):
                gphi[i] += gmb[i] * pa + gvb[i] * (cf * phi[i] - two * gsb[i])
        for c in range(deg):
            j = idx[s, c]
            if j >= dq:  # the constant factor
                continue
            h[:] = gphi
            for c2 in range(deg):
                if c2 != c:
                    row = qt[idx[s, c2]]
                    for i in range(m_num):
                        h[i] *= row[i]
            out = gqt[j]
            for i in range(m_num):
                out[i] += h[i]
    for i in range(m_num):
        for j in range(dq):
            gq[i, j] += gqt[j, i]


@_jit
def _trig_query_grads(q, cols, coef, palpha, gst, gmt, gvt, gq, cst):  # pragma: no cover
    """Add the ``TrigForm`` features' gradient on every particle's GP query ``q`` at one step
    to ``gq`` (see :func:`_trig_features`; ``gst [nout, F, M]``: the saved columns A Psi^T,
    ``gmt``, ``gvt [nout, M]``: the gradients on the standardised means and variances)."""
    one, zero, two, ratio = cst[2], cst[3], cst[4], cst[5]
    nout, n_sq = gmt.shape[0], cols[5]
    nfeat, n0 = 8 + n_sq, 4 - n_sq
    feats = np.empty((q.shape[0], nfeat), q.dtype)
    _trig_features(q, cols, feats, 0, one, ratio)
    g = np.empty(nfeat, q.dtype)
    for i in range(q.shape[0]):
        phi = feats[i]
        s, c = q[i, cols[3]], q[i, cols[4]]
        s2 = s * s
        r = one / (one + ratio * s2)
        for k in range(nfeat):  # the gradient on the features, summed over the GPs
            acc = zero
            for b in range(nout):
                acc += gmt[b, i] * palpha[b, k]
                acc += gvt[b, i] * (two * coef[b, k] * phi[k] - two * gst[b, k, i])
            g[k] = acc
        # phi = r h with h = [base, c base, s^2 base[n0:]]; g . phi through base, c and s
        gh = zero  # g . h
        for k in range(nfeat):
            gh += g[k] * phi[k]
        gh = gh / r
        g_c = zero
        g_sq = zero  # through s^2 in h
        for j in range(4):
            v = q[i, cols[j]]
            gb = r * (g[j] + c * g[4 + j])
            if j >= n0:
                gb += r * s2 * g[4 + n_sq + j]
                g_sq += r * g[4 + n_sq + j] * v
            gq[i, cols[j]] += gb
            g_c += r * g[4 + j] * v
        gq[i, cols[4]] += g_c
        gq[i, cols[3]] += two * s * (g_sq - ratio * r * r * gh)


@_jit(fastmath={"contract", "reassoc"})
def _policy_backward(p, fz, inv, ga, wt, czt, g_wt, g_czt, rows, cols, gzc, ge):  # pragma: no cover
    """The RBF policy's backward at one step, one pass over its activations ``p [M, nb]`` of
    the features ``fz``: g_E = P * (g_a W'^T) (into the scratch ``ge [nb]``, particle by
    particle); adds P^T g_a to ``g_wt [du, nb]``, g_E^T z (z = fz * inv) to ``g_czt [nf, nb]``
    and g_E's column sums to ``cols``; sets its row sums ``rows`` and ``gzc`` = g_E c'. The
    reductions over the basis functions may be reordered (``reassoc``) so that they vectorise."""
    nb, du, nf = p.shape[1], wt.shape[0], czt.shape[0]
    zero = ge.dtype.type(0)
    for i in range(p.shape[0]):
        for c in range(nb):
            ge[c] = zero
        for k in range(du):
            g = ga[i, k]
            for c in range(nb):
                ge[c] += g * wt[k, c]
                g_wt[k, c] += p[i, c] * g
        acc = zero
        for c in range(nb):
            e = p[i, c] * ge[c]
            ge[c] = e
            cols[c] += e
            acc += e
        rows[i] = acc
        for j in range(nf):
            zj = fz[i, j] * inv[j]
            acc = zero
            for c in range(nb):
                g_czt[j, c] += ge[c] * zj
                acc += ge[c] * czt[j, c]
            gzc[i, j] = acc


@_jit
def _policy_feature_grads(f, inv, gzc, rows, g_inv):  # pragma: no cover - compiled
    """From the policy's gradient ``gzc`` = g_E c' on its scaled features of ``f``: adds to
    ``g_inv`` and leaves in ``gzc`` the gradient on ``f``."""
    for i in range(f.shape[0]):
        for j in range(inv.shape[0]):
            zj = f[i, j] * inv[j]
            gz = gzc[i, j] - zj * rows[i]
            g_inv[j] += gz * f[i, j]
            gzc[i, j] = gz * inv[j]


@_jit
def _features_to_state(f, gf, lin, ang, gx):  # pragma: no cover - compiled
    """Adds to ``gx`` the gradient ``gf`` on the features ``f`` (non-angle components, sines,
    cosines; as :func:`_features` makes them) taken back to the state."""
    nl, na = lin.shape[0], ang.shape[0]
    for i in range(f.shape[0]):
        for j in range(nl):
            gx[i, lin[j]] += gf[i, j]
        for j in range(na):
            gx[i, ang[j]] += gf[i, nl + j] * f[i, nl + na + j] - gf[i, nl + na + j] * f[i, nl + j]


@_jit
def _feature_backward(
    t, q, fq_s, inv, lin, ang, gzc, rows, g_inv, gq, gx, chain, gxh, lam_p, lam_z, gy, pend
):  # fmt: skip  # pragma: no cover - compiled
    """Step ``t``'s gradients on the features back to the state ``gx``: the policy's ``gzc``
    (g_E c', on its scaled features; adds to ``g_inv``) and the model's
    ``gq`` on its queries ``q``. With a measurement ``chain`` the policy saw the estimate's
    features ``fq_s[t]``: its gradient goes to the estimate (``gxh``) and through the estimator
    to the state (:func:`_estimate_backward`)."""
    if chain[0]:
        fq = fq_s[t]
        _policy_feature_grads(fq, inv, gzc, rows, g_inv)
        gxh[:] = 0
        _features_to_state(fq, gzc, lin, ang, gxh)
        _features_to_state(q, gq, lin, ang, gx)
        _estimate_backward(t, gxh, gx, chain, lam_p, lam_z, gy, pend)
    else:  # the same features: one gradient on them
        _policy_feature_grads(q, inv, gzc, rows, g_inv)
        gq[:, : inv.shape[0]] += gzc
        _features_to_state(q, gq, lin, ang, gx)


@_jit
def _model_backward(
    t, q, g_states, g_inputs, carry, a_mat, b_mat, se, poly, il, idx, coef, palpha,
    ystd, yvar, sample, eps, bounded, cst, su_s, q_s, s_s, g_s, keep_s, sd_s, ins_s,
    gx, gd, gq, gmt, gvt, qt, pbuf, gqt, ga,
):  # fmt: skip  # pragma: no cover - compiled
    """Step ``t``'s gradients through the model and the integration: on the state (``gx``),
    on the GP queries ``q`` (``gq``) and on the policy's unbounded actions (``ga``)."""
    m_num, dq, du = q.shape[0], q.shape[1], ga.shape[1]
    nf = dq - du
    one, zero, two = cst[2], cst[3], cst[4]
    for i in range(m_num):
        for j in range(dq):
            gq[i, j] = zero
        _output_grads(
            i, t, g_states, carry, a_mat, b_mat, ystd, yvar, sample, eps, bounded, cst,
            keep_s, sd_s, ins_s, gx, gd, gmt, gvt,
        )  # fmt: skip
        if se:
            _se_query_grads(i, t, q, il, q_s, s_s, gmt, gvt, gq, two)
    if poly == FEATURES:
        _trig_query_grads(q, idx[0], coef, palpha, g_s[t], gmt, gvt, gq, cst)
    elif poly:
        _poly_query_grads(q, idx, coef, palpha, g_s[t], gmt, gvt, qt, pbuf, gqt, gq, cst)
    for i in range(m_num):
        for k in range(du):
            sv = su_s[t, i, k]
            ga[i, k] = (gq[i, nf + k] + g_inputs[t, i, k]) * (one - sv * sv)


@_jit
def _backward(
    g_states, g_inputs, a_mat, b_mat, lin, ang, inv, cz, w_eff,
    se, poly, il, idx, coef, palpha, ystd, yvar, sample, eps, bounded, cst,
    pp, su_s, q_s, s_s, g_s, keep_s, sd_s, ins_s, qq_s, chain, fq_s,
    g_x0, g_inv, g_cz, g_w,
):  # fmt: skip  # pragma: no cover - compiled
    t_steps, m_num, dx = g_inputs.shape[0], g_states.shape[1], g_states.shape[2]
    du, nb, nf = g_inputs.shape[2], cz.shape[0], cz.shape[1]
    dq, nout = nf + du, ystd.shape[0]
    zero = cst[3]
    dt = g_states.dtype
    carry = np.zeros((m_num, dx), dt)
    gx = np.empty((m_num, dx), dt)
    gd = np.empty((m_num, nout), dt)
    gq = np.empty((m_num, dq), dt)
    ga = np.empty((m_num, du), dt)
    rows = np.empty(m_num, dt)
    cols = np.zeros(nb, dt)
    gmt = np.empty((nout, m_num), dt)  # by particle: gradients on the means, variances
    gvt = np.empty((nout, m_num), dt)
    qt = np.empty((dq + 1, m_num), dt)  # scratch of the polynomial terms' gradient
    gqt = np.empty((dq, m_num), dt)
    pbuf = np.empty((3, m_num), dt)
    ge = np.empty(nb, dt)
    gzc = np.empty((m_num, nf), dt)
    g_wt = np.zeros((du, nb), dt)
    g_czt = np.zeros((nf, nb), dt)
    wt = np.ascontiguousarray(w_eff.T)
    czt = np.ascontiguousarray(cz.T)
    lam_p, lam_z, gxh = _filter_state(chain, m_num, dx, dt)
    gy = np.empty_like(gxh)
    # the gradient on the measurements of delayed components, by the step they were taken at
    nm = chain[2].shape[0] if chain[0] and chain[8].shape[0] > 0 else 0
    pend = np.zeros((t_steps + 1 if nm else 0, m_num, nm), dt)
    g_inv[:] = zero
    for t in range(t_steps - 1, -1, -1):
        q = qq_s[t]
        _model_backward(
            t, q, g_states, g_inputs, carry, a_mat, b_mat, se, poly, il, idx, coef, palpha,
            ystd, yvar, sample, eps, bounded, cst, su_s, q_s, s_s, g_s, keep_s, sd_s, ins_s,
            gx, gd, gq, gmt, gvt, qt, pbuf, gqt, ga,
        )  # fmt: skip
        fz = fq_s[t] if chain[0] else q  # the features the policy saw
        _policy_backward(pp[t], fz, inv, ga, wt, czt, g_wt, g_czt, rows, cols, gzc, ge)
        _feature_backward(t, q, fq_s, inv, lin, ang, gzc, rows, g_inv, gq, gx,
                          chain, gxh, lam_p, lam_z, gy, pend)  # fmt: skip
        for i in range(m_num):
            for c in range(nm):
                gx[i, chain[2][c]] += pend[t, i, c]
            for j in range(dx):
                carry[i, j] = gx[i, j]
    for i in range(m_num):
        for j in range(dx):
            g_x0[i, j] = g_states[0, i, j] + carry[i, j]
    g_w[:] = g_wt.T
    g_cz[:] = g_czt.T  # g_c' = sum_t g_E^T z - c' colsum(g_E)
    for c in range(nb):
        for j in range(nf):
            g_cz[c, j] -= cz[c, j] * cols[c]


# --------------------------------------------------------------------------------------------
# BLAS threads: numba's np.dot calls scipy's OpenBLAS, which starts one thread per core by
# default; the rollout runs on as many threads as torch (``threads`` in the config).
#
# BLAS kernels: OpenBLAS picks its kernels for the CPU when it is loaded, unless
# ``OPENBLAS_CORETYPE`` names them. On the development VMs that variable is set to Haswell (AVX2)
# for older OpenBLAS builds' sake; OpenBLAS's own choice there, SkylakeX (AVX-512), runs the
# GP's products 1.5-1.9x faster (docs/performance.md). The kernel leaves the choice to
# OpenBLAS and the environment and reports it (:func:`blas_core`).


def blas_core() -> str | None:
    """The kernel set of the OpenBLAS that numba's ``np.dot`` calls (scipy's), once loaded."""
    for lib in _scipy_openblas():
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.argtypes, fn.restype = [], ctypes.c_char_p
                return fn().decode()
    return None


_blas_lock = threading.Lock()
_blas_setters: list[Any] | None = None
_blas_threads: int | None = None


def _scipy_openblas() -> list[Any]:
    """The loaded OpenBLAS libraries of scipy (Linux; empty elsewhere)."""
    libs = []
    try:
        with open("/proc/self/maps") as fh:
            paths = {ln.split()[-1] for ln in fh if "openblas" in ln and "scipy" in ln}
    except OSError:  # pragma: no cover - not Linux
        return libs
    for path in sorted(paths):
        if not os.path.isfile(path):
            continue
        try:
            libs.append(ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_GLOBAL))
        except OSError:  # pragma: no cover
            continue
    return libs


def _find_blas_setters() -> list[Any]:
    setters = []
    for lib in _scipy_openblas():
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.argtypes, fn.restype = [ctypes.c_int], None
                setters.append(fn)
                break
    return setters


def _set_blas_threads(n: int) -> None:
    global _blas_setters, _blas_threads
    if _blas_threads == n:
        return
    with _blas_lock:
        if _blas_setters is None:
            import scipy.linalg.cython_blas  # noqa: F401  (what numba's np.dot calls)

            _blas_setters = _find_blas_setters()
            log.debug("numba's BLAS: OpenBLAS with its %s kernels", blas_core())
        for fn in _blas_setters:
            fn(n)
        _blas_threads = n


# --------------------------------------------------------------------------------------------


def _np(t: Tensor | None, like: np.ndarray | None = None, ndim: int = 1) -> np.ndarray:
    """A zero-copy numpy view of a CPU tensor (made contiguous), or an empty placeholder."""
    if t is None:
        assert like is not None
        return np.empty((0,) * ndim, like.dtype)
    return t.detach().contiguous().numpy()


_CONSTANTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _gp_constants(fp: Any) -> dict[str, np.ndarray]:
    """The fused predictor's terms in the layout of the kernel (made once per predictor)."""
    got = _CONSTANTS.get(fp)
    if got is not None:
        return got
    d = fp.d
    dt = fp.y_std.dtype
    ref = torch.empty(0, dtype=dt)
    out: dict[str, Any] = {}
    with torch.no_grad():
        if fp.se:
            out["il"] = fp.il.contiguous()
            out["ct"] = fp.c_aug_t[:, :d].contiguous()  # [B, D, N]
            out["cbase"] = fp.c_aug_t[:, d].contiguous()  # [B, N]: -|c|^2/2
            w12 = fp.w1 if fp.w2 is None else torch.cat([fp.w1, fp.w2], 1)
            out["w12"] = w12.contiguous()
            out["c1"] = fp.c1t.transpose(1, 2).contiguous()  # [B, N, D+1] (times s2)
            out["s2"] = fp.s2.contiguous()
        if fp.feature_fn is not None:
            cols = [*fp.feature_fn.columns.values(), fp.feature_fn.trig.n_sq]
            out["idx"] = torch.tensor([cols], dtype=torch.int64)
        elif fp.poly:
            idx = torch.stack([pk.argmax(0) for pk in fp.pick], 1)  # [S, degree]
            out["idx"] = idx.to(torch.int64).contiguous()
        if fp.poly:
            out["coef"] = fp.coef.contiguous()
            out["palpha"] = fp.psi_alpha.contiguous()
            out["pkp"] = fp.psi_kinv_psi.contiguous()
    arrays = {k: v.numpy() for k, v in out.items()}
    e = np.empty
    npdt = ref.numpy().dtype
    arrays.setdefault("il", e((0, 0), npdt))
    arrays.setdefault("ct", e((0, 0, 0), npdt))
    arrays.setdefault("cbase", e((0, 0), npdt))
    arrays.setdefault("w12", e((0, 0, 0), npdt))
    arrays.setdefault("c1", e((0, 0, 0), npdt))
    arrays.setdefault("s2", e(0, npdt))
    arrays.setdefault("idx", e((0, 1), np.int64))
    arrays.setdefault("coef", e((0, 0), npdt))
    arrays.setdefault("palpha", e((0, 0), npdt))
    arrays.setdefault("pkp", e((0, 0, 0), npdt))
    for name in ("y_mean", "y_std", "y_var", "noise_var"):
        arrays[name] = getattr(fp, name).detach().contiguous().numpy()
    _CONSTANTS[fp] = arrays
    return arrays


class RolloutKernel:
    """The compiled rollout of one (model, policy) pair; build with :meth:`build`."""

    def __init__(self, step: Any, measurement: Any = None) -> None:
        self.step = step
        fp = step.fp
        self.fp = fp
        self.gp = _gp_constants(fp)
        spec = step.policy.spec
        self.lin = np.asarray(spec.non_angles, dtype=np.int64)
        self.ang = np.asarray(spec.angles, dtype=np.int64)
        self.a = step.a.contiguous().numpy()
        self.b = step.b.contiguous().numpy()
        dt = fp.y_std.dtype
        self.dtype = dt
        npdt = torch.empty(0, dtype=dt).numpy().dtype
        trig = getattr(fp.feature_fn, "trig", None)
        ratio = trig.ratio if trig is not None else 1.0
        self.cst = np.array([exp_floor(dt), 0.5, 1.0, 0.0, 2.0, ratio], dtype=npdt)
        self.vfloor = npdt.type(fp.var_floor)
        bounds = step.bounds
        self.bounded = bounds is not None
        if bounds is None:
            self.lo = self.hi = np.empty(0, npdt)
        else:
            self.lo = bounds[0].detach().contiguous().numpy()
            self.hi = bounds[1].detach().contiguous().numpy()
        self.umax = step.policy.u_max.detach().contiguous().numpy()
        self.poly = 0 if not fp.poly else FEATURES if fp.feature_fn is not None else 1
        # MC-PILCO4PMS: the policy sees the online estimate of ``measurement``
        self.pms = measurement is not None
        m = measurement
        meas, vel, src = (m.measured, m.estimated, m.sources) if self.pms else ((), (), ())
        self._chain = (
            *(np.asarray(v, dtype=np.int64) for v in (meas, vel, src)),
            np.asarray(m.b if self.pms else [1.0], dtype=npdt),
            np.asarray(m.a if self.pms else [1.0], dtype=npdt),
            npdt.type(m.dt if self.pms else 1.0),
            np.asarray(m.delay if self.pms else (), dtype=np.int64),
        )

    def chain(self, noise: np.ndarray) -> tuple:
        """The estimator's constants as the compiled loops take them: ``(pms, noise [T+1, M,
        n_measured], measured, estimated velocities, their sources, b, a, dt, delays)``
        (delays empty where no component lags)."""
        return (self.pms, noise, *self._chain)

    @staticmethod
    def reason(model: Any, policy: Any, x0: Tensor, step: Any, observe: Any) -> str | None:
        """Why the kernel does not apply, or None when it does (``step``: the
        :class:`~mcpilco.rollout.FusedStep` of the pair, or None)."""
        if numba is None:
            return f"numba cannot be imported ({_IMPORT_ERROR})"
        if step is None:
            return "policy and model are not a fused RBF / GP pair"
        if observe is not None:
            return "the policy observes another state (observe)"
        if step.fp.feature_fn is not None and getattr(step.fp.feature_fn, "trig", None) is None:
            return "the GP has a linear kernel on features of another form than TrigForm"
        if not (step.fp.se or step.fp.poly):
            return "the GP kernel is neither SE nor polynomial"
        if x0.device.type != "cpu" or step.a.device.type != "cpu":
            return "the particles are not on the CPU"
        if x0.dtype not in (torch.float32, torch.float64):
            return f"dtype {x0.dtype}"
        return None

    def __call__(
        self,
        x0: Tensor,
        steps: int,
        eps: Tensor | None,
        masks: tuple[Tensor, float] | None,
        noise: Tensor | None = None,
    ) -> tuple[Tensor, ...]:
        """``states [T+1, M, dx]`` and ``inputs [T, M, du]``; built with a measurement model,
        also the estimates ``[T+1, M, dx]`` the policy saw (no gradient) from the measurement
        noise ``noise [T+1, M, n_measured]``."""
        k = self.step.constants(1.0 if masks is None else masks[1])
        keep = None if masks is None else masks[0]
        if self.pms != (noise is not None):
            raise ValueError("the measurement noise goes with a kernel built on a measurement")
        states, inputs, est = _KernelFn.apply(
            x0, k.inv, k.cz, k.w_eff, self, steps, eps, keep, noise
        )
        return (states, inputs, est) if self.pms else (states, inputs)


class _KernelFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x0, inv, cz, w_eff, kern: RolloutKernel, steps, eps, keep, noise):  # type: ignore[override]
        gp = kern.gp
        dt = kern.dtype
        m, dx = x0.shape
        du = w_eff.shape[1]
        nb, nf = cz.shape
        nout = gp["y_mean"].shape[0]
        dq = nf + du
        ns = gp["coef"].shape[1] if kern.fp.poly else 0
        save = any(ctx.needs_input_grad[:4])  # (grad mode is off inside forward)
        ts = steps if save else 1
        states = torch.empty(steps + 1, m, dx, dtype=dt)
        inputs = torch.empty(steps, m, du, dtype=dt)
        bufs = {
            "pp": np.empty((ts, m, nb), kern.cst.dtype),
            "su_s": np.empty((ts, m, du), kern.cst.dtype),
            "q_s": np.empty((ts, nout, m, dq + 1) if kern.fp.se else (0, 0, 0, 0), kern.cst.dtype),
            "s_s": np.empty((ts, nout, m, dq + 1) if kern.fp.se else (0, 0, 0, 0), kern.cst.dtype),
            "g_s": np.empty((ts, nout, ns, m), kern.cst.dtype),
            "keep_s": np.empty((ts, nout, m), np.bool_),
            "sd_s": np.empty((ts, m, nout) if eps is not None else (0, 0, 0), kern.cst.dtype),
            "ins_s": np.empty((ts, m, nout) if kern.bounded else (0, 0, 0), np.bool_),
            "qq_s": np.empty((ts, m, dq), kern.cst.dtype),
            "fq_s": np.empty((ts, m, nf) if kern.pms else (0, 0, 0), kern.cst.dtype),
        }
        est = torch.empty((steps + 1, m, dx) if kern.pms else (0, 0, 0), dtype=dt)
        czd = cz.detach()
        xn = _np(x0)
        invn, czn_, wn = _np(inv), _np(czd), _np(w_eff)
        czt = czd.t().contiguous().numpy()
        czsq = (-0.5 * (czd * czd).sum(-1)).contiguous().numpy()
        epsn = _np(eps, xn, 3)
        maskn = (
            np.empty((0, 0, 0), np.uint8)
            if keep is None
            else keep.contiguous().view(torch.uint8).numpy()
        )
        _set_blas_threads(torch.get_num_threads())
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", module="numba")
            _forward(
                xn, kern.a, kern.b, kern.lin, kern.ang, invn, czt, czsq, wn, kern.umax,
                kern.fp.se, kern.poly, gp["il"], gp["ct"], gp["cbase"], gp["w12"], gp["c1"],
                gp["idx"], gp["coef"], gp["palpha"], gp["pkp"], gp["s2"],
                gp["y_mean"], gp["y_std"], gp["y_var"], gp["noise_var"], kern.vfloor,
                eps is not None, epsn, keep is not None, maskn, kern.bounded, kern.lo, kern.hi,
                kern.cst, save, kern.chain(_np(noise, xn, 3)),
                states.numpy(), inputs.numpy(), bufs["pp"], bufs["su_s"], bufs["q_s"],
                bufs["s_s"], bufs["g_s"], bufs["keep_s"], bufs["sd_s"], bufs["ins_s"],
                bufs["qq_s"], est.numpy(), bufs["fq_s"],
            )  # fmt: skip
        if save:
            ctx.kern, ctx.bufs, ctx.eps, ctx.sample = kern, bufs, epsn, eps is not None
            ctx.consts = (invn, czn_, wn)
            ctx.x_grad = ctx.needs_input_grad[0]
        else:
            ctx.bufs = None
        ctx.mark_non_differentiable(est)
        return states, inputs, est

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_states, g_inputs, g_est):  # type: ignore[override]
        if ctx.bufs is None:
            raise RuntimeError("the rollout kernel ran without saving for the backward")
        kern: RolloutKernel = ctx.kern
        gp, b = kern.gp, ctx.bufs
        invn, czn_, wn = ctx.consts
        dt = kern.dtype
        m = g_states.shape[1]
        g_x0 = torch.empty(m, g_states.shape[2], dtype=dt)
        g_inv = torch.empty(invn.shape[0], dtype=dt)
        g_cz = torch.empty(czn_.shape, dtype=dt)
        g_w = torch.empty(wn.shape, dtype=dt)
        _set_blas_threads(torch.get_num_threads())
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", module="numba")
            _backward(
                _np(g_states), _np(g_inputs), kern.a, kern.b, kern.lin, kern.ang, invn, czn_, wn,
                kern.fp.se, kern.poly, gp["il"], gp["idx"], gp["coef"], gp["palpha"],
                gp["y_std"], gp["y_var"], ctx.sample, ctx.eps, kern.bounded, kern.cst,
                b["pp"], b["su_s"], b["q_s"], b["s_s"], b["g_s"], b["keep_s"], b["sd_s"],
                b["ins_s"], b["qq_s"],
                kern.chain(_np(None, ctx.eps, 3)), b["fq_s"],
                g_x0.numpy(), g_inv.numpy(), g_cz.numpy(), g_w.numpy(),
            )  # fmt: skip
        ctx.bufs = None  # once differentiable: the saved buffers go
        return (g_x0 if ctx.x_grad else None), g_inv, g_cz, g_w, None, None, None, None, None
