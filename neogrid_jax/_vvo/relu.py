"""The one-hidden-layer ReLU network as VVO sees it: affine in the DERs' vars, piecewise."""

from __future__ import annotations

import numpy as np

from .._grids.base import AbstractFeeder
from .._surrogates import MLP


class ReluNet:
    """The one-hidden-layer network as VVO sees it: `z = z0 + A q_g`, `v = W2 relu(z) + b2`."""

    def __init__(self, model: MLP, feeder: AbstractFeeder):
        w1, b1, w2, b2 = (np.asarray(a, dtype=np.float64) for a in model.affine_relu())
        n = feeder.n_bus
        der = np.asarray(feeder.der_buses)
        self.w1, self.b1, self.w2, self.b2 = w1, b1, w2, b2
        self.a = -w1[:, n + der]  # z = z0 + A q_g (the DERs' injections lower the net q)
        self.k, self.n, self.d = w1.shape[0], n, der.size

    def z0(self, p, q) -> np.ndarray:
        return self.w1 @ np.concatenate([p, q]) + self.b1

    def interval_bounds(self, z0, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """Exact pre-activation bounds over the q_g box (one layer: interval arithmetic)."""
        a = self.a
        return z0 + np.minimum(a * lo, a * hi).sum(1), z0 + np.maximum(a * lo, a * hi).sum(1)

    def objective(self, z0, qg) -> float:
        v = self.w2 @ np.maximum(z0 + self.a @ qg, 0.0) + self.b2
        return float(np.sum(np.abs(v - 1)))
