"""IEEE 1547 piecewise-linear volt-var rules, their bounds and the stability set."""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import renamed
from ._grids.base import AbstractFeeder
from ._powerflow.linear import der_row_sums, der_x

V_REF_BOUNDS = (0.95, 1.05)
DELTA_MAX = 0.03
RAMP_MIN = 0.02  # sigma >= delta + RAMP_MIN
SIGMA_MAX = 0.18


class VoltVarRule(eqx.Module):
    """IEEE 1547 volt-var rules at the DER buses, `q_g = rule(v_der)`.

    Per DER i, with slope `alpha = q_bar / (sigma - delta)`:
    `g(v) = alpha relu(v_ref - delta - v) - alpha relu(v_ref - sigma - v)
            - alpha relu(v - v_ref - delta) + alpha relu(v - v_ref - sigma)`,
    i.e. inject up to `q_bar` below the deadband, absorb up to `q_bar` above it.

    **Fields** (arrays over the DERs): `v_ref` (p.u.), `delta` (deadband half-width, p.u.),
    `sigma` (distance from `v_ref` where the ramp saturates, p.u.), `q_bar` (MVAr).
    """

    v_ref: Float[Array, " d"]
    delta: Float[Array, " d"]
    sigma: Float[Array, " d"]
    q_bar: Float[Array, " d"]

    @property
    def n_der(self) -> int:
        """Number of DERs."""
        return int(jnp.shape(self.v_ref)[0])

    @property
    def alpha(self) -> Float[Array, " d"]:
        """Ramp slopes (MVAr per p.u.)."""
        return self.q_bar / (self.sigma - self.delta)

    def __call__(self, v: Float[Array, "*batch d"]) -> Float[Array, "*batch d"]:
        v = jnp.asarray(v)
        if v.shape[-1:] != (self.n_der,):
            raise ValueError(f"The rule has {self.n_der} DERs but got voltages of shape {v.shape}.")
        a = self.alpha
        r = jax.nn.relu
        return a * (
            r(self.v_ref - self.delta - v)
            - r(self.v_ref - self.sigma - v)
            - r(v - self.v_ref - self.delta)
            + r(v - self.v_ref - self.sigma)
        )

    def curve(self) -> tuple[Float[Array, "d 4"], Float[Array, "d 4"]]:
        """The standard's curve points: V1..V4 (p.u.) and Q1..Q4 (MVAr, injection +)."""
        v = jnp.stack(
            [
                self.v_ref - self.sigma,
                self.v_ref - self.delta,
                self.v_ref + self.delta,
                self.v_ref + self.sigma,
            ],
            axis=-1,
        )
        z = jnp.zeros_like(self.q_bar)
        q = jnp.stack([self.q_bar, z, z, -self.q_bar], axis=-1)
        return v, q

    @classmethod
    def from_curve(cls, v_points, q_points) -> VoltVarRule:
        """Build from symmetric curve points V1..V4, Q1..Q4 (as returned by `curve`)."""
        v = jnp.asarray(v_points)
        q = jnp.asarray(q_points)
        if v.shape[-1] != 4 or q.shape != v.shape:
            raise ValueError("`v_points` and `q_points` must have shape (d, 4).")
        v_ref = 0.5 * (v[..., 1] + v[..., 2])
        delta = 0.5 * (v[..., 2] - v[..., 1])
        sigma = 0.5 * (v[..., 3] - v[..., 0])
        if not np.allclose(np.asarray(v_ref), np.asarray(0.5 * (v[..., 0] + v[..., 3]))):
            raise ValueError("Only curves symmetric about v_ref are supported.")
        if not np.allclose(np.asarray(q[..., 0]), np.asarray(-q[..., 3])):
            raise ValueError("Only curves with Q1 = -Q4 are supported.")
        return cls(v_ref, delta, sigma, q[..., 0])


def stability_row_sums(feeder: AbstractFeeder) -> Float[Array, " d"]:
    """`sum_{j in D} |X_ij|` for each DER i (p.u. per MVAr), `X` the feeder's linear
    model's reactive sensitivities ([`neogrid_jax.linear_model`][]): O(N) tree passes on a
    radial feeder, the dense row sums on a multiphase one."""
    return der_row_sums(feeder)


def spectral_radius(rule: VoltVarRule, feeder: AbstractFeeder) -> Float[Array, ""]:
    """Spectral radius of `diag(alpha) X_DD` (< 1 means a contractive linear-model loop)."""
    m = rule.alpha[:, None] * der_x(feeder)
    return jnp.max(jnp.abs(jnp.linalg.eigvals(m)))


def _project_delta_sigma(delta, sigma):
    """Exact Euclidean projection onto {0 <= d <= 0.03, d + 0.02 <= s <= 0.18} (per DER)."""
    inside = (
        (delta >= 0) & (delta <= DELTA_MAX) & (sigma >= delta + RAMP_MIN) & (sigma <= SIGMA_MAX)
    )
    cands = []
    # edge d = 0, s in [0.02, 0.18]
    cands.append((jnp.zeros_like(delta), jnp.clip(sigma, RAMP_MIN, SIGMA_MAX)))
    # edge d = 0.03, s in [0.05, 0.18]
    cands.append(
        (jnp.full_like(delta, DELTA_MAX), jnp.clip(sigma, DELTA_MAX + RAMP_MIN, SIGMA_MAX))
    )
    # edge s = 0.18, d in [0, 0.03]
    cands.append((jnp.clip(delta, 0.0, DELTA_MAX), jnp.full_like(sigma, SIGMA_MAX)))
    # edge s = d + 0.02, d in [0, 0.03]: project onto the line, then clip
    t = jnp.clip(0.5 * (delta + sigma - RAMP_MIN), 0.0, DELTA_MAX)
    cands.append((t, t + RAMP_MIN))
    dist = jnp.stack([(cd - delta) ** 2 + (cs - sigma) ** 2 for cd, cs in cands])
    best = jnp.argmin(dist, axis=0)
    cd = jnp.choose(best, [c[0] for c in cands], mode="clip")
    cs = jnp.choose(best, [c[1] for c in cands], mode="clip")
    return jnp.where(inside, delta, cd), jnp.where(inside, sigma, cs)


# The faces of the per-DER polytope: the sets of 1, 2 or 3 of its 7 constraints whose
# normals can be independent (the two bounds of delta, or of q_bar, are parallel).
_PARALLEL = ({0, 1}, {4, 5})
_FACES = {
    k: np.array(
        [
            f
            for f in itertools.combinations(range(7), k)
            if not any(pair <= set(f) for pair in _PARALLEL)
        ]
    )
    for k in (1, 2, 3)
}


def _constraints(q_hat, c):
    """`A x <= b` per DER for `x = (delta, sigma, q_bar)`: shapes `(d, 7, 3)`, `(d, 7)`."""
    d = q_hat.shape[0]
    one, zero = jnp.ones(d), jnp.zeros(d)
    rows = [
        (-one, zero, zero),
        (one, zero, zero),  # 0 <= delta <= 0.03
        (one, -one, zero),
        (zero, one, zero),  # delta + 0.02 <= sigma <= 0.18
        (zero, zero, -one),
        (zero, zero, one),  # 0 <= q_bar <= q_hat
        (c, -c, one),  # q_bar <= c (sigma - delta): the stability half-space
    ]
    a = jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=1)
    b = jnp.stack(
        [zero, zero + DELTA_MAX, zero - RAMP_MIN, zero + SIGMA_MAX, zero, q_hat, zero], axis=1
    )
    return a, b


def _dot(u, v):
    return jnp.sum(u * v, axis=-1)


def _face_points(a, b, x):
    """Projections of `x` onto the affine hulls of every face, in closed form.

    `a`: `(d, 7, 3)`, `b`: `(d, 7)`, `x`: `(d, 3)`. Returns candidates `(d, F, 3)` and
    whether each face's normals are independent `(d, F)`.
    """
    points, ok = [], []
    xe = x[:, None, :]
    a1, b1 = (
        a[:, _FACES[1][:, 0]],
        b[:, _FACES[1][:, 0]],
    )  # one constraint: y = x - a (a.x - b) / |a|^2
    points.append(xe - a1 * ((_dot(a1, xe) - b1) / _dot(a1, a1))[..., None])
    ok.append(jnp.ones(a1.shape[:2], bool))
    f2 = _FACES[2]
    u, v = a[:, f2[:, 0]], a[:, f2[:, 1]]  # two: y = x - [u v] G^-1 (A x - b)
    ru, rv = _dot(u, xe) - b[:, f2[:, 0]], _dot(v, xe) - b[:, f2[:, 1]]
    guu, guv, gvv = _dot(u, u), _dot(u, v), _dot(v, v)
    det = guu * gvv - guv**2
    ok.append(det > 1e-12 * guu * gvv)
    det = jnp.where(ok[-1], det, 1.0)
    lu, lv = (gvv * ru - guv * rv) / det, (guu * rv - guv * ru) / det
    points.append(xe - lu[..., None] * u - lv[..., None] * v)
    f3 = _FACES[3]  # three: the vertex A y = b, by Cramer's rule
    r0, r1, r2 = (a[:, f3[:, i]] for i in range(3))
    c12 = jnp.cross(r1, r2)
    det = _dot(r0, c12)
    scale = jnp.sqrt(_dot(r0, r0) * _dot(r1, r1) * _dot(r2, r2))
    ok.append(jnp.abs(det) > 1e-12 * scale)
    det = jnp.where(ok[-1], det, 1.0)
    b0, b1_, b2 = (b[:, f3[:, i]][..., None] for i in range(3))
    points.append((b0 * c12 + b1_ * jnp.cross(r2, r0) + b2 * jnp.cross(r0, r1)) / det[..., None])
    return jnp.concatenate(points, axis=1), jnp.concatenate(ok, axis=1)


def _project_polytope(x, q_hat, c):
    """The exact Euclidean projection of `x` `(d, 3)` onto each DER's polytope.

    The projection lies in the relative interior of one face, whose affine hull is cut
    out by at most 3 independent active constraints; so it is the nearest feasible point
    among `x` itself and its projections onto the affine hulls of all sets of at most 3
    constraints (52 closed-form candidates per DER, vectorised).
    """
    a, b = _constraints(q_hat, c)
    cand, ok = _face_points(a, b, x)
    cand = jnp.concatenate([x[:, None, :], cand], axis=1)
    ok = jnp.concatenate([jnp.ones((x.shape[0], 1), bool), ok], axis=1)
    slack = jnp.einsum("dij,dfj->dfi", a, cand) - b[:, None, :]
    feasible = ok & jnp.all(slack <= 1e-12 * (1.0 + jnp.abs(b[:, None, :])), axis=-1)
    dist = jnp.where(feasible, jnp.sum((cand - x[:, None, :]) ** 2, axis=-1), jnp.inf)
    return jnp.take_along_axis(cand, jnp.argmin(dist, axis=1)[:, None, None], axis=1)[:, 0]


def project_rule(rule: VoltVarRule, feeder: AbstractFeeder, eps: float = 0.1) -> VoltVarRule:
    """The Euclidean projection onto the IEEE 1547 bounds and the stability set.

    Per DER the constraints on `(delta, sigma, q_bar)` form a convex polytope: the polygon
    `0 <= delta <= 0.03`, `delta + 0.02 <= sigma <= 0.18`, the box `0 <= q_bar <= q_hat`,
    and the polytopic stability condition `alpha_i sum_{j in D} |X_ij| <= 1 - eps`, which
    with `alpha = q_bar / (sigma - delta)` is the half-space
    `q_bar <= c_i (sigma - delta)`, `c_i = (1 - eps) / sum_{j in D} |X_ij|`. `v_ref` is
    clipped to `[0.95, 1.05]`. The projection onto the polytope is exact: the nearest
    feasible point among the projections onto every face's affine hull (see the concepts
    page), vectorised over the DERs. A last step lowers `q_bar` to `c_i (sigma - delta)`
    where round-off leaves it above, so the result satisfies every constraint exactly; a
    feasible rule is returned unchanged.

    **Arguments:**

    - `rule`: the rule.
    - `feeder`: supplies `q_hat`, the DER buses and `X`.
    - `eps`: the stability margin.

    **Returns:**

    The projected [`neogrid_jax.VoltVarRule`][].

    **Raises:**

    `ValueError` for a rule of another size or `eps` outside [0, 1).
    """
    # The checks run first; then the feeder's row sums (one jitted computation per feeder,
    # shared with `check_rule`), and the projection, jitted per number of DERs only.
    if not isinstance(rule, VoltVarRule):
        raise ValueError(f"`rule` must be a VoltVarRule, got {type(rule).__name__}.")
    if rule.n_der != feeder.n_der:
        raise ValueError(f"The rule has {rule.n_der} DERs but the feeder has {feeder.n_der}.")
    if not (0.0 <= eps < 1.0):
        raise ValueError(f"`eps` must lie in [0, 1), got {eps}.")
    return _project_rule(rule, feeder.q_hat, stability_row_sums(feeder), float(eps))


@eqx.filter_jit
def _project_rule(rule: VoltVarRule, q_hat, row_sums, eps: float) -> VoltVarRule:
    v_ref = jnp.clip(rule.v_ref, *V_REF_BOUNDS)
    c = (1.0 - eps) / row_sums
    x = jnp.stack([rule.delta, rule.sigma, rule.q_bar], axis=1)
    y = _project_polytope(x, q_hat, c)
    delta, sigma = _project_delta_sigma(y[:, 0], y[:, 1])
    q_bar = jnp.clip(y[:, 2], 0.0, q_hat)
    q_bar = jnp.minimum(q_bar, c * (sigma - delta))
    return VoltVarRule(v_ref, delta, sigma, q_bar)


def check_rule(
    rule: VoltVarRule,
    feeder: AbstractFeeder,
    eps: float = 0.1,
    atol: float = 1e-9,
    *,
    slack: float | None = None,
    tol: float | None = None,
) -> dict:
    """Which IEEE 1547 bounds and stability constraints a rule violates (by more than
    `atol`, in the constraint's own unit; `slack` and `tol` are its deprecated old names).

    **Returns:**

    A dict `name -> number of DERs violating it`; all zero for a feasible rule.
    """
    atol = renamed(atol, slack, "check_rule(slack=...)", "check_rule(atol=...)", 1e-9)
    tol = renamed(atol, tol, "check_rule(tol=...)", "check_rule(atol=...)", 1e-9)
    r = jax.tree.map(np.asarray, rule)
    qh = np.asarray(feeder.q_hat)
    stab = np.asarray(rule.alpha * stability_row_sums(feeder))
    return {
        "v_ref": int(np.sum((r.v_ref < V_REF_BOUNDS[0] - tol) | (r.v_ref > V_REF_BOUNDS[1] + tol))),
        "delta": int(np.sum((r.delta < -tol) | (r.delta > DELTA_MAX + tol))),
        "sigma": int(np.sum((r.sigma < r.delta + RAMP_MIN - tol) | (r.sigma > SIGMA_MAX + tol))),
        "q_bar": int(np.sum((r.q_bar < -tol) | (r.q_bar > qh + tol))),
        "stability": int(np.sum(stab > 1 - eps + tol)),
    }


def ieee1547_default(feeder: AbstractFeeder, eps: float = 0.1) -> VoltVarRule:
    """The "Initial weights" rule: IEEE 1547-2018 Category B shape, projected.

    V1..V4 = 0.92, 0.98, 1.02, 1.08 p.u. (`v_ref = 1`, `delta = 0.02`, `sigma = 0.08`),
    `q_bar = q_hat`, then [`neogrid_jax.project_rule`][].
    """
    d, dtype = feeder.n_der, feeder.q_hat.dtype
    # Strongly typed (not weak like `jnp.full(d, 0.02)`), as a trained rule's leaves are:
    # leaves that differ only in weak type compiled the projection twice per feeder.
    rule = VoltVarRule(
        jnp.ones(d, dtype), jnp.full(d, 0.02, dtype), jnp.full(d, 0.08, dtype), feeder.q_hat
    )
    return project_rule(rule, feeder, eps)
