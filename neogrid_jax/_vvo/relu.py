"""One-hidden-layer ReLU surrogates as VVO sees them: affine in the DERs' vars, piecewise."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._grids.base import AbstractFeeder
from .._surrogates import MLP
from .._tree_mlp import TreeMLP, to_blocks


class ReluNet:
    """A one-hidden-layer ReLU surrogate as VVO sees it:

        z = z0(p, q) + A q_g,   v = W2 relu(z) + G q_g + b2

    - the dense network ([`neogrid_jax.MLP`][]): `G = 0`, `b2` a constant;
    - the topology-aware one ([`neogrid_jax.TreeMLP`][]): its units in block order, `W2`
      the corrections' map (each unit writes to its block's buses and every bus below
      them: sparse), `G` and `b2` its linear part's (`G` its columns of the DERs' vars,
      `b2` its voltages at the scenario's loads).

    `b2` is the offset at the scenario last given to `z0(p, q)` (constant for the dense
    network): call `z0` first for each scenario.
    """

    def __init__(self, model: MLP | TreeMLP, feeder: AbstractFeeder):
        n = feeder.n_bus
        der = np.asarray(feeder.der_buses)
        self.n, self.d = n, der.size
        self.model = model
        if isinstance(model, TreeMLP):
            self._tree_form(model, der)
        else:
            w1, b1, w2, b2 = (np.asarray(a, dtype=np.float64) for a in model.affine_relu())
            self.w1, self.b1, self.w2, self.b2 = w1, b1, w2, b2
            self.a = -w1[:, n + der]  # z = z0 + A q_g (the DERs' injections lower the net q)
            self.g = None
        self.k = self.a.shape[0]

    def _tree_form(self, model: TreeMLP, der: np.ndarray) -> None:
        n, k = self.n, model.n_units
        span = model.f_max - model.f_min

        def pre(dx):  # the pre-activations' linear part, (k,)
            zb = to_blocks((model.flows(dx) / span).reshape(2, n), model.tree)
            zb = jnp.concatenate([zb[0], zb[1]], axis=-1)
            return jnp.einsum("ki,khi->kh", zb, model.w1).reshape(-1)

        eye_q = jnp.zeros((der.size, 2 * n)).at[jnp.arange(der.size), n + der].set(1.0)
        self.a = -np.asarray(jax.vmap(pre)(eye_q)).T  # (k, d)
        self.w2 = np.empty((n, k))  # (n, k), a chunk of unit basis vectors at a time
        corrections = jax.jit(jax.vmap(model.corrections))
        for i in range(0, k, 1024):
            c = min(1024, k - i)
            units = jnp.zeros((c, k)).at[jnp.arange(c), i + jnp.arange(c)].set(1.0)
            units = units.reshape(c, model.n_blocks, model.hidden)
            self.w2[:, i : i + c] = np.asarray(corrections(units)).T
        self.g = -np.asarray(model.linear.W)[:, n + der]
        self.b2 = np.asarray(model.linear.b, dtype=np.float64)

        @jax.jit
        def scenario(p, q):
            x = jnp.concatenate([p, q])
            return model.pre_activations(model.scaled_flows(x)).reshape(-1), model.linear(p, q)

        self._scenario = scenario

    def z0(self, p, q) -> np.ndarray:
        """The pre-activations at `q_g = 0` (and, for the topology-aware network, `b2` at
        this scenario)."""
        if self.g is None:
            return self.w1 @ np.concatenate([p, q]) + self.b1
        z0, b2 = self._scenario(jnp.asarray(p), jnp.asarray(q))
        self.b2 = np.asarray(b2, dtype=np.float64)
        return np.asarray(z0, dtype=np.float64)

    def linear_term(self, qg) -> np.ndarray | float:
        """`G q_g` (0 for the dense network)."""
        return 0.0 if self.g is None else self.g @ qg

    def voltages(self, z0, qg) -> np.ndarray:
        """`v` at `q_g`, for the scenario of `z0`."""
        return self.w2 @ np.maximum(z0 + self.a @ qg, 0.0) + self.linear_term(qg) + self.b2

    def interval_bounds(self, z0, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """Exact pre-activation bounds over the q_g box (one layer: interval arithmetic)."""
        a = self.a
        return z0 + np.minimum(a * lo, a * hi).sum(1), z0 + np.maximum(a * lo, a * hi).sum(1)

    def objective(self, z0, qg) -> float:
        return float(np.sum(np.abs(self.voltages(z0, qg) - 1)))
