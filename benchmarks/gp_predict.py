"""GP prediction hot path: predictive mean + variance + backward to the particles.

Setting (the cart-pole reference): M = 400 particles, 2 GPs, 6-D inputs, SE(ARD) + MPK(2)
kernel, N kept points in {60, 150, 300}, float64 and float32, one thread, median over
repeats. Backends:

* ``torch``: :class:`mcpilco.gp.Posterior` (Kinv cache, fused SE kernel, variance backward
  reusing ``K* Kinv``).
* ``torch_cholesky``: the same but with the Cholesky factor cached and the variance computed
  as ``|L^-1 k*|^2`` by autograd (the alternative cache design, for the record).
* ``gpytorch``: a batch ``gpytorch.models.ExactGP`` with ``ScaleKernel(RBFKernel(ard)) +
  ProductKernel(LinearKernel(ard) + ConstantKernel, LinearKernel(ard) + ConstantKernel)``
  (exactly the same function as the MPK) with the same hyper-parameters; eval mode, caches
  warmed by a first call (``detach_test_caches`` on, the default), timed both with exact
  variances and with ``fast_pred_var()`` (LOVE); the faster of the two is the gpytorch number.

``gemm_bound_s``: flops the computation needs / GEMM rate measured in this process, with
``flops = 2 B M N^2`` (variance quadratic form ``k*^T Kinv k*``; its gradient reuses the
product, so the backward needs no further N^2 matmul) ``+ 18 B M N D`` (SE: 2 fwd + 4 bwd,
MPK(2): 4 fwd + 8 bwd) ``+ 4 B M N`` (mean, fwd + bwd). The GEMM rate is that of the batched
matmul ``2 x (400 x 300 @ 300 x 300)`` (the shape of the variance term at N = 300); a square
512 matmul rate is recorded too.

Usage: ``python benchmarks/gp_predict.py [--quick] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from mcpilco.gp import ExactGP, PolynomialKernel, SEKernel
from mcpilco.runs import cpu_model

B, D, M = 2, 6, 400
NS = (60, 150, 300)


def timeit(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def gemm_gflops(dtype: torch.dtype, repeats: int) -> dict[str, float]:
    g = torch.Generator().manual_seed(0)
    a = torch.randn(2, 400, 300, generator=g, dtype=dtype)
    b = torch.randn(2, 300, 300, generator=g, dtype=dtype)
    t = timeit(lambda: torch.bmm(a, b), repeats * 5)
    s = torch.randn(512, 512, generator=g, dtype=dtype)
    t2 = timeit(lambda: s @ s, repeats * 2)
    return {
        "bmm_2x400x300x300": 2 * 2 * 400 * 300 * 300 / t / 1e9,
        "square_512": 2 * 512**3 / t2 / 1e9,
    }


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).detach().abs().max() / b.detach().abs().max())


def flops(n: int) -> float:
    return 2 * B * M * n * n + 18 * B * M * n * D + 4 * B * M * n


def make_data(n: int):
    g = torch.Generator().manual_seed(n)
    x = torch.rand(n, D, generator=g, dtype=torch.float64) * 2 - 1
    y = torch.stack(
        [torch.sin(3 * x[:, 0]) + x[:, 1] * x[:, 2], torch.cos(2 * x[:, 3]) * x[:, 4]], -1
    )
    y = y + 0.05 * torch.randn(n, B, generator=g, dtype=torch.float64)
    return x, y


def build_torch(n: int) -> ExactGP:
    x, y = make_data(n)
    g = torch.Generator().manual_seed(1)
    ls = 0.5 + torch.rand(B, D, generator=g)
    k = SEKernel(D, B, lengthscale=ls, outputscale=torch.tensor([1.0, 0.7])) + PolynomialKernel(
        D, 2, B, weight=0.05, bias=0.5
    )
    gp = ExactGP(k, noise_std=0.1)
    gp.set_data(x, y)
    return gp


def torch_runner(gp: ExactGP, dtype: torch.dtype):
    post = gp.posterior().to(dtype)
    xq0 = torch.randn(M, D, generator=torch.Generator().manual_seed(7), dtype=dtype)

    def run():
        xq = xq0.clone().requires_grad_(True)
        mean, var = post.predict(xq)
        (mean.sum() + var.sum()).backward()
        return mean, var, xq.grad

    return run


def torch_cholesky_runner(gp: ExactGP, dtype: torch.dtype):
    post = gp.posterior().to(dtype)
    kinv = post.kinv.double()
    L = torch.linalg.cholesky(torch.linalg.inv(kinv)).to(dtype)  # factor of K + s2 I
    cross, alpha3 = post._cross, post._alpha3
    ys, ym = post.y_std, post.y_mean
    xq0 = torch.randn(M, D, generator=torch.Generator().manual_seed(7), dtype=dtype)

    def run():
        xq = xq0.clone().requires_grad_(True)
        ks = cross(xq)
        mean = torch.bmm(ks, alpha3).squeeze(-1) * ys.unsqueeze(-1) + ym.unsqueeze(-1)
        v = torch.linalg.solve_triangular(L, ks.transpose(-1, -2), upper=False)
        var = (cross.diag(xq) - v.square().sum(-2)).clamp_min(1e-10) * ys.square().unsqueeze(-1)
        (mean.sum() + var.sum()).backward()
        return mean.mT, var.mT, xq.grad

    return run


def _dense_mpk_class():
    """A gpytorch kernel computing the MPK densely (same function as ours)."""
    import gpytorch
    from gpytorch.constraints import Positive

    class DenseMPK(gpytorch.kernels.Kernel):
        def __init__(self, degree: int, batch_shape: torch.Size):
            super().__init__(batch_shape=batch_shape)
            self.degree = degree
            self.register_parameter(
                "raw_weight", torch.nn.Parameter(torch.zeros(degree, *batch_shape, 1, D))
            )
            self.register_parameter(
                "raw_bias", torch.nn.Parameter(torch.zeros(degree, *batch_shape, 1, 1))
            )
            self.register_constraint("raw_weight", Positive())
            self.register_constraint("raw_bias", Positive())

        def forward(self, x1, x2, diag=False, **params):
            w = self.raw_weight_constraint.transform(self.raw_weight)
            c = self.raw_bias_constraint.transform(self.raw_bias)
            out = None
            for j in range(self.degree):
                if diag:
                    f = (x1 * w[j] * x2).sum(-1) + c[j].squeeze(-1)
                else:
                    f = torch.matmul(x1 * w[j], x2.transpose(-1, -2)) + c[j]
                out = f if out is None else out * f
            return out

    return DenseMPK


def gpytorch_runner(gp: ExactGP, dtype: torch.dtype, fast: bool, dense_mpk: bool = True):
    """``dense_mpk``: MPK as one dense custom gpytorch kernel (fast); otherwise the stock
    ``ProductKernel`` of ``LinearKernel + ConstantKernel`` factors (lazy ``MulLinearOperator``,
    orders of magnitude slower in this path)."""
    import gpytorch
    from gpytorch.kernels import (
        ConstantKernel,
        LinearKernel,
        ProductKernel,
        RBFKernel,
        ScaleKernel,
    )

    bs = torch.Size([B])
    dense_cls = _dense_mpk_class()
    x = gp.train_x.to(dtype)
    ys = gp._ys.to(dtype)  # standardised targets [B, N], as our GP uses internally
    se_k = gp.kernel.kernels[0]
    pk = gp.kernel.kernels[1]

    class Model(gpytorch.models.ExactGP):
        def __init__(self, lik):
            super().__init__(x.expand(B, -1, -1), ys, lik)
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=bs)
            rbf = RBFKernel(ard_num_dims=D, batch_shape=bs)
            self.se = ScaleKernel(rbf, batch_shape=bs)
            if dense_mpk:
                self.mpk = dense_cls(2, bs)
                self.covar_module = self.se + self.mpk
            else:
                self.f = [
                    LinearKernel(ard_num_dims=D, batch_shape=bs) + ConstantKernel(batch_shape=bs)
                    for _ in range(2)
                ]
                self.covar_module = self.se + ProductKernel(*self.f)

        def forward(self, xx):
            return gpytorch.distributions.MultivariateNormal(
                self.mean_module(xx), self.covar_module(xx)
            )

    lik = gpytorch.likelihoods.GaussianLikelihood(batch_shape=bs)
    model = Model(lik).to(dtype)
    with torch.no_grad():
        model.se.base_kernel.lengthscale = se_k.lengthscale.detach().to(dtype).unsqueeze(-2)
        model.se.outputscale = se_k.outputscale.detach().to(dtype)
        if dense_mpk:
            mk = model.mpk
            mk.initialize(
                raw_weight=mk.raw_weight_constraint.inverse_transform(
                    pk.weight.detach().to(dtype).unsqueeze(-2)
                ),
                raw_bias=mk.raw_bias_constraint.inverse_transform(
                    pk.bias.detach().to(dtype).view(2, B, 1, 1)
                ),
            )
        else:
            for j in range(2):
                lin, const = model.f[j].kernels
                lin.variance = pk.weight[j].detach().to(dtype).unsqueeze(-2)
                const.constant = pk.bias[j].detach().to(dtype).view(B, 1)
        lik.noise = gp.noise_std_model.detach().square().to(dtype).view(B, 1)
    model.eval()
    lik.eval()
    xq0 = torch.randn(M, D, generator=torch.Generator().manual_seed(7), dtype=dtype)
    ystd, ymean = gp.y_std.to(dtype), gp.y_mean.to(dtype)

    def run():
        xq = xq0.clone().requires_grad_(True)
        ctx = gpytorch.settings.fast_pred_var(fast)
        with ctx, gpytorch.settings.max_cholesky_size(10**6):
            f = model(xq.expand(B, -1, -1))
            mean = f.mean * ystd.unsqueeze(-1) + ymean.unsqueeze(-1)
            var = f.variance * ystd.square().unsqueeze(-1)
        (mean.sum() + var.sum()).backward()
        return mean.mT, var.mT, xq.grad

    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="few repeats (smoke run)")
    ap.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "gp_predict.json"
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    repeats = 5 if args.quick else 40
    gemm = {
        str(dt).removeprefix("torch."): gemm_gflops(dt, repeats)
        for dt in (torch.float64, torch.float32)
    }
    ref_rate = {k: v["bmm_2x400x300x300"] for k, v in gemm.items()}
    results = []
    for n in NS:
        gp = build_torch(n)
        for dtype in (torch.float64, torch.float32):
            dname = str(dtype).removeprefix("torch.")
            runners = {
                "torch": torch_runner(gp, dtype),
                "torch_cholesky": torch_cholesky_runner(gp, dtype),
                "gpytorch_exact": gpytorch_runner(gp, dtype, fast=False),
                "gpytorch_fast_pred_var": gpytorch_runner(gp, dtype, fast=True),
            }
            if n == NS[0]:  # stock ProductKernel(LinearKernel + ConstantKernel): very slow
                runners["gpytorch_stock_product_exact"] = gpytorch_runner(
                    gp, dtype, fast=False, dense_mpk=False
                )
                runners["gpytorch_stock_product_fast_pred_var"] = gpytorch_runner(
                    gp, dtype, fast=True, dense_mpk=False
                )
            ref_m, ref_v, ref_g = runners["torch"]()
            bound = flops(n) / (ref_rate[dname] * 1e9)
            for name, fn in runners.items():
                m, v, g = fn()
                slow = "stock" in name
                t = timeit(fn, 3 if slow else repeats, warmup=1 if slow else 3)
                results.append(
                    {
                        "backend": name,
                        "N": n,
                        "M": M,
                        "B": B,
                        "D": D,
                        "dtype": dname,
                        "median_s": t,
                        "gemm_bound_s": bound,
                        "x_bound": t / bound,
                        "max_rel_diff_mean_vs_torch": rel(m, ref_m),
                        "max_rel_diff_var_vs_torch": rel(v, ref_v),
                        "max_rel_diff_grad_vs_torch": rel(g, ref_g),
                    }
                )
                print(
                    f"N={n:4d} {dname:8s} {name:24s} {t * 1e3:8.3f} ms  bound "
                    f"{bound * 1e3:6.3f} ms  x{t / bound:5.1f}  dvar {rel(v, ref_v):.1e}",
                    file=sys.stderr,
                )
    out = {
        "machine": f"{cpu_model()} ({platform.system()} {platform.machine()})",
        "torch": torch.__version__,
        "gpytorch": __import__("gpytorch").__version__,
        "threads": torch.get_num_threads(),
        "quick": args.quick,
        "repeats": repeats,
        "gemm_gflops": gemm,
        "gemm_reference": "bmm_2x400x300x300",
        "flops_formula": "2*B*M*N^2 + 18*B*M*N*D + 4*B*M*N",
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
