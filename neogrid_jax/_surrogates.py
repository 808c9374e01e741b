"""Power-flow surrogates fitted to data `v = f(p, q)`: least squares and a ReLU network.

Every surrogate is an `eqx.Module` called as `model(p, q)` on net loads (MW / MVAr) with
any leading batch dimensions; pure, jittable, vmappable and differentiable. (The linear
models built from the feeder alone, LinDistFlow and its multiphase counterpart, are in
[`neogrid_jax._powerflow.linear`][].)
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from jaxtyping import Array, Float, Int, PRNGKeyArray

from ._checks import check_pq
from ._data import Dataset
from ._errors import deprecated
from ._grids.base import AbstractFeeder
from ._powerflow.linear import LinearModel
from ._progress import progress_bar
from ._sharding import resolve_mesh, sharded_mean


class LeastSquares(eqx.Module):
    """The affine map `v = W [p; q] + b` (the paper's "Linear Regression (LS)")."""

    W: Float[Array, "n two_n"]
    b: Float[Array, " n"]
    feeder_hash: str = eqx.field(static=True, default="")

    @property
    def n_bus(self) -> int:
        """Number of buses N (its outputs)."""
        return int(self.b.shape[0])

    def __call__(self, p: Float[Array, "*batch n"], q: Float[Array, "*batch n"]):
        p, q = check_pq(p, q, self.n_bus, leading=True)
        return jnp.concatenate([p, q], axis=-1) @ self.W.T + self.b


class MLP(eqx.Module):
    """A ReLU network `[p; q] -> v` with min-max scaling folded in.

    Inputs are scaled to [0, 1] with the training split's `x_min`, `x_max`; the network
    predicts scaled voltages, unscaled with `y_min`, `y_max`.
    """

    weights: tuple[Float[Array, "out in"], ...]
    biases: tuple[Float[Array, " out"], ...]
    x_min: Float[Array, " two_n"]
    x_max: Float[Array, " two_n"]
    y_min: Float[Array, " n"]
    y_max: Float[Array, " n"]
    feeder_hash: str = eqx.field(static=True, default="")

    @property
    def n_bus(self) -> int:
        """Number of buses N (its outputs)."""
        return int(self.y_min.shape[0])

    @property
    def hidden(self) -> tuple[int, ...]:
        """The hidden layers' widths."""
        return tuple(int(w.shape[0]) for w in self.weights[:-1])

    def scaled(self, z: Float[Array, "*batch two_n"]) -> Float[Array, "*batch n"]:
        """The network on scaled inputs, returning scaled outputs."""
        h = z
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = jax.nn.relu(h @ w.T + b)
        return h @ self.weights[-1].T + self.biases[-1]

    def __call__(self, p: Float[Array, "*batch n"], q: Float[Array, "*batch n"]):
        p, q = check_pq(p, q, self.n_bus, leading=True)
        x = jnp.concatenate([p, q], axis=-1)
        z = (x - self.x_min) / (self.x_max - self.x_min)
        return self.y_min + (self.y_max - self.y_min) * self.scaled(z)

    def affine_relu(self):
        """`(W1, b1, W2, b2)` in physical units with `v = W2 relu(W1 [p; q] + b1) + b2`.

        Only for one hidden layer (what the VVO MILP embeds).
        """
        if len(self.weights) != 2:
            raise ValueError(
                f"affine_relu() needs exactly one hidden layer; this network has hidden={self.hidden}."
            )
        w1, w2 = self.weights
        b1, b2 = self.biases
        sx = 1.0 / (self.x_max - self.x_min)
        sy = self.y_max - self.y_min
        return w1 * sx, b1 - (w1 * sx) @ self.x_min, sy[:, None] * w2, self.y_min + sy * b2


@functools.singledispatch
def der_response(model, der: Int[Array, " d"]):
    """A surrogate's voltages at the DER buses as a function of the DERs' var change: the
    map a closed loop iterates (`v_D = f(p, q + dq|_D)[D]`), without the other buses.

    **Arguments:**

    - `model`: a surrogate `model(p, q) -> v`.
    - `der`: the DER buses (indices into `v`).

    **Returns:**

    `(prepare, step)`: `state = prepare(p, q)` once per scenario (`(N,)` vectors), then
    `step(state, dq)` gives `model(p, q.at[der].add(dq))[der]` for a `(d,)` change `dq`.
    The models affine in `q` (the linear ones, least squares) and the ReLU network keep
    what does not depend on `dq` in `state`, so a step costs `d x d` (or `hidden x d`)
    instead of the whole model; any other callable is evaluated in full.
    """

    def prepare(p, q):
        return p, q

    def step(state, dq):
        p, q = state
        return model(p, q.at[der].add(dq))[der]

    return prepare, step


@der_response.register
def _(model: LinearModel, der):
    x_dd = model.X[der][:, der]
    v0 = model.v0 if jnp.ndim(model.v0) == 0 else model.v0[der]

    def prepare(p, q):
        return v0 - model.R[der] @ p - model.X[der] @ q

    def step(state, dq):
        return state - x_dd @ dq

    return prepare, step


@der_response.register
def _(model: LeastSquares, der):
    w_d = model.W[der]
    w_dd = w_d[:, model.n_bus + der]

    def prepare(p, q):
        return w_d @ jnp.concatenate([p, q]) + model.b[der]

    def step(state, dq):
        return state + w_dd @ dq

    return prepare, step


@der_response.register
def _(model: MLP, der):
    # The first layer's pre-activation is affine in the inputs, the last layer's rows
    # outside D are not needed.
    w1 = model.weights[0]
    n = model.n_bus
    w1_d = w1[:, n + der] / (model.x_max - model.x_min)[n + der]
    w_out, b_out = model.weights[-1][der], model.biases[-1][der]
    y0, sy = model.y_min[der], (model.y_max - model.y_min)[der]

    def prepare(p, q):
        z = (jnp.concatenate([p, q]) - model.x_min) / (model.x_max - model.x_min)
        return w1 @ z + model.biases[0]

    def step(state, dq):
        h = jax.nn.relu(state + w1_d @ dq)
        for w, b in zip(model.weights[1:-1], model.biases[1:-1]):
            h = jax.nn.relu(w @ h + b)
        return y0 + sy * (w_out @ h + b_out)

    return prepare, step


def _training_arrays(train: Dataset):
    if not isinstance(train, Dataset):
        raise ValueError(f"`train` must be a Dataset, got {type(train).__name__}.")
    if len(train) == 0:
        raise ValueError("`train` is empty.")
    x = np.concatenate([np.asarray(train.p), np.asarray(train.q)], axis=1)
    y = np.asarray(train.v)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("`train` contains NaN or infinite values.")
    return x, y


# Tall least-squares problems with more columns than this go through their row space
# first (`_row_space_lstsq`); the smaller ones (every grid up to 1,000 buses) stay numpy's.
ROW_SPACE_MIN_COLS = 2048


def _row_space_lstsq(a, y, *, seed: int = 0, probes: int = 4, check: float = 1e-9):
    """numpy's minimum-norm `lstsq(a, y, rcond=None)` for a tall `a` of low rank, through
    a basis of its row space; `None` where the rank is not low or the check fails.

    A year's loads span few dimensions (a few hundred profile shapes and the DERs' random
    vars, against `2N + 1` columns), and numpy's SVD of a 20,000 x 10,957 matrix takes
    tens of minutes. Here `Q` is an orthonormal basis of the row space, from `a^T G` for a
    seeded Gaussian `G` with more columns than the rank (1,024, doubled until the sketch is
    rank-deficient, so that it holds the whole row space; at most a quarter of the
    columns), then `c = Q lstsq(a Q, y)` with
    numpy's cut-off for `a`'s shape. That is the same solution: the minimum-norm solution
    lies in the row space, and `a Q` has `a`'s nonzero singular values. Checked on
    `probes` random vectors of the row space, `a^T g`, which must lie in `span Q` to
    `check` (relative).
    """
    m, n = a.shape
    rng = np.random.default_rng(seed)
    cut = np.finfo(np.float64).eps * max(m, n)  # numpy's relative cut-off for `a`
    k = min(1024, n // 4)
    while True:
        u, sv, _ = np.linalg.svd(a.T @ rng.standard_normal((m, k)), full_matrices=False)
        # keep every direction well below numpy's cut-off (a sketch mixes the singular
        # values by small factors); round-off directions sit lower still
        rank = int(np.sum(sv > sv[0] * 1e-2 * cut))
        if rank < k:
            break
        if 2 * k > n // 4:
            return None  # not of low rank: numpy's own SVD costs about as much
        k *= 2
    q = u[:, :rank]
    g = a.T @ rng.standard_normal((m, probes))
    if np.linalg.norm(g - q @ (q.T @ g)) > check * np.linalg.norm(g):
        return None
    c = np.linalg.lstsq(a @ q, y, rcond=cut)[0]
    return q @ c


def _lstsq(a, y, *, overwrite: bool = False):
    """`argmin ||a c - y||`: numpy's minimum-norm solution for a tall `a` (through its row
    space where it is wide and of low rank: `_row_space_lstsq`); for a wide one (fewer
    samples than columns) the minimum-norm solution on columns scaled to unit range, with
    singular values below `1e-10` of the largest dropped (a relative cut-off that ignores
    the round-off directions of inputs lying in a low-dimensional subspace). With
    `overwrite`, a wide `a` is scaled in place (a whole grid's design is 263 MB)."""
    if a.shape[0] >= a.shape[1]:
        if a.shape[1] > ROW_SPACE_MIN_COLS:
            coef = _row_space_lstsq(a, y)
            if coef is not None:
                return coef
        return np.linalg.lstsq(a, y, rcond=None)[0]
    scale = np.ptp(a, axis=0)
    scale = np.where(scale > 0, scale, np.maximum(np.abs(a).max(axis=0), 1.0))
    a = np.divide(a, scale, out=a if overwrite else None)
    coef = np.linalg.lstsq(a, y, rcond=1e-10)[0]
    coef /= scale[:, None]  # in place: the coefficients are 480 MB on a whole grid
    return coef


def fit_least_squares(train: Dataset) -> LeastSquares:
    """Fit the affine least-squares map `[p; q] -> v` in closed form.

    **Arguments:**

    - `train`: a [`neogrid_jax.Dataset`][]. With fewer than `2N + 1` samples (a grid of
        thousands of buses) the fit is the minimum-norm one, on inputs scaled to their
        range and with singular values below `1e-10` of the largest dropped: a year's
        loads span a subspace of far fewer dimensions than `2N`, and the fit is exact
        there.

    **Returns:**

    A [`neogrid_jax.LeastSquares`][] model.
    """
    x, y = _training_arrays(train)
    a = np.concatenate([x, np.ones((x.shape[0], 1))], axis=1)
    del x  # `a` holds it (the host copies are hundreds of MB on a whole grid)
    coef = _lstsq(a, y, overwrite=True)
    del a
    return LeastSquares(jnp.asarray(coef[:-1].T), jnp.asarray(coef[-1]), train.feeder_hash)


def _init_mlp(sizes, key):
    weights, biases = [], []
    keys = jax.random.split(key, len(sizes) - 1)
    for k, (fan_in, fan_out) in zip(keys, zip(sizes[:-1], sizes[1:])):
        lim = 1.0 / math.sqrt(fan_in)
        kw, kb = jax.random.split(k)
        weights.append(jax.random.uniform(kw, (fan_out, fan_in), minval=-lim, maxval=lim))
        biases.append(jax.random.uniform(kb, (fan_out,), minval=-lim, maxval=lim))
    return tuple(weights), tuple(biases)


FULL_SVD_MAX = 2048


def _top_svd(a, r, oversample=10, power=4):
    """The top `r` singular triplets of `a` by a seeded randomised range finder (Halko,
    Martinsson & Tropp 2011) with `power` subspace iterations: a few products with `a`
    instead of its full SVD (minutes for a 10,000-bus grid's least-squares map)."""
    rng = np.random.default_rng(0)
    y = a @ rng.standard_normal((a.shape[1], r + oversample))
    for _ in range(power):
        y = a @ (a.T @ np.linalg.qr(y)[0])
    basis = np.linalg.qr(y)[0]
    ub, sv, vt = np.linalg.svd(basis.T @ a, full_matrices=False)
    return (basis @ ub)[:, :r], sv[:r], vt[:r]


def _affine_start(zx, zy, weights, biases, r):
    """Start a one-hidden-layer network at a rank-r least-squares fit (scaled units)."""
    k = weights[0].shape[0]
    r = min(r, k, zx.shape[1], zy.shape[1])
    a = np.concatenate([zx, np.ones((zx.shape[0], 1))], axis=1)
    coef = _lstsq(a, zy, overwrite=True)
    del a
    lin, off = coef[:-1].T, coef[-1]  # zy ~ lin @ z + off
    if min(lin.shape) > FULL_SVD_MAX:  # thousands of buses: only the top r directions
        u, sv, vt = _top_svd(lin, r)
    else:
        u, sv, vt = np.linalg.svd(lin, full_matrices=False)
    w1 = np.array(weights[0])
    b1 = np.array(biases[0])
    w2 = np.zeros((zy.shape[1], k))
    b2 = off.copy()
    for j in range(r):
        d = vt[j]
        lo = np.minimum(d, 0).sum()  # min of d . z over the unit box
        w1[j] = d
        b1[j] = 0.05 - lo  # positive on the whole box: acts linearly there
        w2[:, j] = u[:, j] * sv[j]
        b2 = b2 - w2[:, j] * b1[j]
    dtype = weights[0].dtype
    return (
        (jnp.asarray(w1, dtype), jnp.asarray(w2, dtype)),
        (jnp.asarray(b1, dtype), jnp.asarray(b2, dtype)),
    )


def _box_bounds(w1, b1, x, cols, box_lo, box_hi):
    """Interval bounds `(L, U)`, each `(batch, hidden)`, of the first layer's pre-activations
    `W1 x' + b1` over `x'` equal to `x` but for the entries `cols`, which move by a
    `delta` in `[box_lo, box_hi]` (exact for one layer)."""
    z0 = x @ w1.T + b1
    w = w1[:, cols]
    low = z0 + jnp.sum(jnp.minimum(w * box_lo, w * box_hi), axis=1)
    up = z0 + jnp.sum(jnp.maximum(w * box_lo, w * box_hi), axis=1)
    return low, up


def _mlp_optimiser(*, learning_rate: float, steps: int, alpha: float):
    return optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha))


# One compiled chunk of training steps for every call with the same shapes and settings:
# the model, parameters, optimiser state, keys and training data are arguments. (Captured,
# the training data would be copied into the program, 2.6 GB for 20,000 samples of a
# 5,478-bus grid; and a chunk defined per call would be traced and compiled per call.)
@eqx.filter_jit
def _mlp_chunk(
    model, tr, state, keys, zx, zy, box, *, batch_size, mesh, stability, learning_rate, steps, alpha
):
    opt = _mlp_optimiser(learning_rate=learning_rate, steps=steps, alpha=alpha)
    n = zx.shape[0]

    def squared_errors(tr, x_batch, y_batch):
        m = eqx.tree_at(lambda mm: (mm.weights, mm.biases), model, tr)
        return (m.scaled(x_batch) - y_batch) ** 2

    def instability(tr, x_batch):
        (w1, _), (b1, _) = tr
        low, up = _box_bounds(w1, b1, x_batch, *box)
        return -jnp.tanh(1.0 + low * up)

    def loss_fn(tr, xb, yb):
        # The mini-batch is split across the mesh's devices; gradients are all-reduced.
        mse = sharded_mean(squared_errors, mesh, tr, xb, yb)
        if stability == 0:
            return mse, mse
        return mse + stability * sharded_mean(instability, mesh, tr, xb), mse

    def step(carry, k):
        tr, state = carry
        idx = jax.random.randint(k, (batch_size,), 0, n)
        (_, loss), g = jax.value_and_grad(loss_fn, has_aux=True)(tr, zx[idx], zy[idx])
        updates, state = opt.update(g, state, tr)
        return (optax.apply_updates(tr, updates), state), loss

    (tr, state), losses = jax.lax.scan(step, (tr, state), keys)
    return tr, state, jnp.mean(losses)


def fit_mlp(
    train: Dataset,
    *,
    hidden: int | tuple[int, ...] = 64,
    key: PRNGKeyArray,
    steps: int = 40_000,
    batch_size: int = 256,
    learning_rate: float = 3e-3,
    final_learning_rate: float = 1e-5,
    ls_units: int = 16,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
    mesh: Mesh | None = None,
    stability: float = 0.0,
    feeder: AbstractFeeder | None = None,
    return_history: bool | None = None,
) -> MLP:
    """Train the ReLU network surrogate with Adam on min-max scaled data.

    Mini-batches are drawn uniformly with replacement; the learning rate follows a cosine
    decay from `learning_rate` to `final_learning_rate`. Training runs in chunks of jitted
    `lax.scan` steps with a tqdm progress bar. A fixed `key` gives the same model.

    **Arguments:**

    - `train`: the training [`neogrid_jax.Dataset`][].
    - `hidden`: hidden width, or a tuple of widths for a deeper network.
    - `key`: a `jax.random` key (keyword-only).
    - `steps`, `batch_size`, `learning_rate`, `final_learning_rate`: the optimisation.
    - `ls_units`: for one hidden layer, this many units start as an always-active
        rank-`ls_units` copy of the least-squares map (its leading singular directions),
        with the other units' output weights at zero: training starts from the affine fit
        and learns the nonlinear correction. 0 for a plain random start.
    - `progress`: show a progress bar (default: only on a terminal).
    - `callback`: called as `callback(step, loss)` after every chunk of 1,000 steps (or
        fewer, the last), with the chunk's mean scaled MSE (without the penalty): the
        loss history, without changing what `fit_mlp` returns.
    - `mesh`: a `jax.sharding.Mesh` whose devices share each mini-batch (data parallel,
        parameters replicated; default: every local device).
    - `stability`: weight of a ReLU-stability penalty for faster VVO MILPs (Xiao et al.,
        ICLR 2019, "Training for faster adversarial robustness verification via inducing
        ReLU stability"): for each training sample, the interval bounds `[L_j, U_j]` of
        every hidden pre-activation over the VVO box (the DERs' var setpoints over
        `[q_min, q_max]`) add `stability * mean_j(-tanh(1 + L_j U_j))` to the loss, which
        pushes units to be stably active or inactive over the box, and each such unit is
        a binary fewer in the MILP. One hidden layer only; needs `feeder`. 0 (default):
        off. `benchmarks/vvo_stability.py` measures its accuracy against free binaries and
        solve time.
    - `feeder`: the feeder whose DER buses and var limits span the VVO box (only with
        `stability`).
    - `return_history`: deprecated; pass a `callback` instead (with `True`, the old
        `(mlp, history)` pair is still returned for one release).

    **Returns:**

    An [`neogrid_jax.MLP`][].
    """
    x, y = _training_arrays(train)
    hidden = (hidden,) if isinstance(hidden, int) else tuple(int(h) for h in hidden)
    if not hidden or min(hidden) < 1:
        raise ValueError(f"`hidden` must be positive widths, got {hidden}.")
    if steps < 1 or batch_size < 1:
        raise ValueError("`steps` and `batch_size` must be positive.")
    if not (np.isfinite(stability) and stability >= 0):
        raise ValueError(f"`stability` must be a non-negative number, got {stability}.")
    if stability > 0:
        if len(hidden) != 1:
            raise ValueError(f"`stability` needs one hidden layer, got hidden={hidden}.")
        if feeder is None:
            raise ValueError("`stability` needs the `feeder` whose DERs span the VVO box.")
        if 2 * feeder.n_bus != x.shape[1]:
            raise ValueError(
                f"`feeder` has {feeder.n_bus} buses but `train` has {x.shape[1] // 2}."
            )
        if train.feeder_hash and not feeder.made_for(train.feeder_hash):
            raise ValueError(
                "`feeder` is not the feeder `train` was made for (its fingerprint differs): "
                "its DERs and var limits would span another VVO box."
            )
    x_min, x_max = x.min(0), x.max(0)
    x_max = np.where(x_max > x_min, x_max, x_min + 1.0)
    y_min, y_max = y.min(0), y.max(0)
    y_max = np.where(y_max > y_min, y_max, y_min + 1.0)
    zx_np, zy_np = x - x_min, y - y_min  # scaled in place: no temporaries
    zx_np /= x_max - x_min
    zy_np /= y_max - y_min
    init_key, batch_key = jax.random.split(key)
    weights, biases = _init_mlp((x.shape[1], *hidden, y.shape[1]), init_key)
    del x, y  # the unscaled host copies (the caller keeps `train`)
    if len(hidden) == 1 and ls_units > 0:
        weights, biases = _affine_start(zx_np, zy_np, weights, biases, ls_units)
    zx, zy = jnp.asarray(zx_np), jnp.asarray(zy_np)  # one transfer of the training data
    del zx_np, zy_np
    model = MLP(
        weights,
        biases,
        jnp.asarray(x_min),
        jnp.asarray(x_max),
        jnp.asarray(y_min),
        jnp.asarray(y_max),
        train.feeder_hash,
    )
    schedule = dict(
        learning_rate=float(learning_rate),
        steps=int(steps),
        alpha=float(final_learning_rate / learning_rate),
    )
    trainable = (model.weights, model.biases)
    state = _mlp_optimiser(**schedule).init(trainable)
    mesh = resolve_mesh(mesh)
    box = None
    if stability > 0:
        # The VVO box in scaled inputs: q at a DER bus moves by -q_g, q_g in [q_min, q_max].
        cols = feeder.n_bus + np.asarray(feeder.der_buses)
        span = (x_max - x_min)[cols]
        box = (
            jnp.asarray(cols),
            jnp.asarray(-np.asarray(feeder.q_max) / span),
            jnp.asarray(-np.asarray(feeder.q_min) / span),
        )
    static = dict(batch_size=int(batch_size), mesh=mesh, stability=float(stability), **schedule)

    chunk = min(1000, steps)
    n_chunks = -(-steps // chunk)
    keys = jax.random.split(batch_key, n_chunks * chunk)
    keys = keys.reshape((n_chunks, chunk) + keys.shape[1:])
    history = []
    bar = progress_bar(range(n_chunks), progress=progress, desc="fit_mlp", unit="kstep")
    for c in bar:
        # optax's schedules mix integer step counts with floats internally.
        with jax.numpy_dtype_promotion("standard"):
            trainable, state, loss = _mlp_chunk(
                model, trainable, state, keys[c], zx, zy, box, **static
            )
        history.append(float(loss))
        bar.set_postfix(scaled_mse=f"{history[-1]:.2e}")
        if callback is not None:
            callback(min((c + 1) * chunk, steps), history[-1])
    model = eqx.tree_at(lambda mm: (mm.weights, mm.biases), model, trainable)
    if return_history is not None:
        deprecated("fit_mlp(return_history=...)", "fit_mlp(callback=...)")
        if return_history:
            return model, np.asarray(history)
    return model
