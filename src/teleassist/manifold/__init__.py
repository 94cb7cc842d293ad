"""teleassist.manifold: Gaussians on R^n x S^3 (hand poses) -- the room beside ``gauss``.

- :mod:`.geometry`: unit quaternions (Pinocchio's (x, y, z, w), sign-agnostic), exponential and
  logarithmic maps at a point, parallel transport, products of manifolds (:func:`pose_manifold`);
- :mod:`.gaussian`: :class:`ManifoldGaussian` (mean on the manifold, covariance in the tangent space at
  it), the :func:`product` of Gaussians by the iterative tangent-space method, :class:`ManifoldFrame`;
- :mod:`.mixture`: EM for a :class:`ManifoldGMM` and the Riemannian :class:`ManifoldTPGMM`.

Pure numpy: no robots, no I/O (Calinon, "Gaussians on Riemannian manifolds", IEEE RAM 2020).
"""

from __future__ import annotations

from .gaussian import ManifoldFrame, ManifoldGaussian, ProductResult, product
from .geometry import (
    S3,
    Euclidean,
    Manifold,
    pose_manifold,
    quat_conjugate,
    quat_exp,
    quat_from_matrix,
    quat_log,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
)
from .mixture import ManifoldDemonstration, ManifoldGMM, ManifoldTPGMM, em_manifold

__all__ = [
    "S3",
    "Euclidean",
    "Manifold",
    "ManifoldDemonstration",
    "ManifoldFrame",
    "ManifoldGMM",
    "ManifoldGaussian",
    "ManifoldTPGMM",
    "ProductResult",
    "em_manifold",
    "pose_manifold",
    "product",
    "quat_conjugate",
    "quat_exp",
    "quat_from_matrix",
    "quat_log",
    "quat_multiply",
    "quat_normalize",
    "quat_to_matrix",
]
