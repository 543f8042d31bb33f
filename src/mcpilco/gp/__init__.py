"""Gaussian-process models: kernels, exact GP regression with a prediction cache, subset of data.

Typical use::

    kernel = SEKernel(input_dim=6, num_outputs=2) + PolynomialKernel(6, degree=2, num_outputs=2)
    gp = ExactGP(kernel)
    gp.set_data(X, Y)              # X: N x 6, Y: N x 2
    gp.fit("adam", iterations=1500, lr=0.01)
    post = gp.posterior(select_subset(gp, threshold=0.5))
    mean, var = post.predict(particles)  # M x 2 each, differentiable in the particles
"""

from .exact import JITTER_LEVELS, ExactGP, GPNumericalError, Posterior, robust_cholesky
from .kernels import (
    CrossKernel,
    Kernel,
    LinearFeatureKernel,
    PolynomialKernel,
    ProductKernel,
    SEKernel,
    SumKernel,
)
from .sod import select_subset

__all__ = [
    "JITTER_LEVELS",
    "CrossKernel",
    "ExactGP",
    "GPNumericalError",
    "Kernel",
    "LinearFeatureKernel",
    "PolynomialKernel",
    "Posterior",
    "ProductKernel",
    "SEKernel",
    "SumKernel",
    "robust_cholesky",
    "select_subset",
]
