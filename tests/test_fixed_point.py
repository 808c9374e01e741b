import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
from helpers import central_difference

import neogrid_jax as ng

N = 8


def _problem(seed=0, contraction=0.9):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    w = jax.random.normal(k1, (N, N))
    w = contraction * w / jnp.linalg.norm(w, 2)
    u = jax.random.normal(k2, (N, 3))
    return w, u


def tanh_map(x, args):
    w, u, a = args
    return jnp.tanh(w @ x + u @ a)


def affine_map(x, args):
    a_mat, b = args
    return a_mat @ x + b


A0 = jnp.array([0.3, -0.2, 0.5])


@pytest.mark.parametrize("solver", [ng.Anderson(), ng.Picard()])
def test_value_tanh(solver):
    w, u = _problem()
    sol = ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, A0), solver=solver)
    assert bool(sol.result == ng.RESULTS.successful)
    assert float(jnp.max(jnp.abs(tanh_map(sol.value, (w, u, A0)) - sol.value))) <= 1e-10


@pytest.mark.parametrize("solver", [ng.Anderson(), ng.Picard()])
def test_value_and_gradient_affine_closed_form(solver):
    w, _ = _problem(1, 0.8)
    b = jnp.linspace(-1.0, 1.0, N)
    exact = jnp.linalg.solve(jnp.eye(N) - w, b)
    sol = ng.fixed_point(affine_map, jnp.zeros(N), (w, b), solver=solver)
    assert float(jnp.max(jnp.abs(sol.value - exact))) <= 1e-10
    c = jnp.arange(1.0, N + 1)
    grad_b = jax.grad(lambda b: c @ ng.fixed_point(affine_map, jnp.zeros(N), (w, b)).value)(b)
    exact_grad = jnp.linalg.solve((jnp.eye(N) - w).T, c)
    assert float(jnp.max(jnp.abs(grad_b - exact_grad) / jnp.abs(exact_grad))) <= 1e-6


def _tanh_loss(a, w, u, solver=None):
    x = ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, a), solver=solver).value
    return jnp.sum(x**2) + jnp.sum(jnp.sin(x))


def test_gradient_tanh_closed_form_fd_and_unrolled():
    w, u = _problem()
    g = jax.grad(_tanh_loss)(A0, w, u)
    # closed form: dx/da = (I - D W)^-1 D U
    x = ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, A0)).value
    d = jnp.diag(1 - jnp.tanh(w @ x + u @ A0) ** 2)
    dx = jnp.linalg.solve(jnp.eye(N) - d @ w, d @ u)
    closed = (2 * x + jnp.cos(x)) @ dx
    assert np.allclose(np.asarray(g), np.asarray(closed), rtol=1e-6)
    for i in range(3):
        fd = central_difference(lambda a: _tanh_loss(a, w, u), A0, i)
        assert abs(float(g[i]) - fd) <= 1e-6 * abs(fd)

    def unrolled(a):
        x = jnp.zeros(N)
        for _ in range(400):
            x = tanh_map(x, (w, u, a))
        return jnp.sum(x**2) + jnp.sum(jnp.sin(x))

    assert np.allclose(np.asarray(jax.grad(unrolled)(A0)), np.asarray(g), rtol=1e-8)


def test_gradient_through_closure_and_jit():
    w, u = _problem()

    @jax.jit
    def loss(s):
        fn = lambda x, _: jnp.tanh(s * (w @ x) + u @ A0)
        return jnp.sum(ng.fixed_point(fn, jnp.zeros(N), None).value)

    fd = central_difference(loss, jnp.asarray(1.0), 0)
    assert abs(float(jax.grad(loss)(1.0)) - fd) <= 1e-6 * abs(fd)


def test_anderson_needs_fewer_evaluations_on_slow_contraction():
    w, _ = _problem(2, 0.95)
    w = 0.5 * (w + w.T)  # symmetric, spectral radius ~0.95 at most
    w = 0.95 * w / jnp.max(jnp.abs(jnp.linalg.eigvalsh(w)))
    b = jnp.ones(N)
    a = ng.fixed_point(affine_map, jnp.zeros(N), (w, b), solver=ng.Anderson())
    p = ng.fixed_point(affine_map, jnp.zeros(N), (w, b), solver=ng.Picard(max_steps=5000))
    ratio = int(p.stats.steps) / int(a.stats.steps)
    print(f"Picard/Anderson evaluations: {int(p.stats.steps)}/{int(a.stats.steps)} = {ratio:.1f}")
    assert ratio >= 3


def test_matches_optimistix():
    w, u = _problem(3)
    ours = ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, A0)).value
    theirs = optx.fixed_point(
        tanh_map,
        optx.FixedPointIteration(rtol=1e-12, atol=1e-12),
        jnp.zeros(N),
        (w, u, A0),
        max_steps=10_000,
    ).value
    assert float(jnp.max(jnp.abs(ours - theirs))) <= 1e-10


def test_vmap_reports_per_sample_codes():
    def fn(x, c):
        return c * x + 1.0

    # c = -1 oscillates (0, 1, 0, ...) and never converges; c = 1.5 runs off to infinity.
    cs = jnp.array([0.5, -1.0, 0.9, 1.5])
    sols = jax.vmap(
        lambda c: ng.fixed_point(fn, jnp.zeros(2), c, solver=ng.Picard(max_steps=300), throw=False)
    )(cs)
    assert np.asarray(sols.result == ng.RESULTS.successful).tolist() == [True, False, True, False]
    assert np.asarray(sols.result == ng.RESULTS.max_steps_reached).tolist() == [
        False,
        True,
        False,
        False,
    ]
    assert np.asarray(sols.result == ng.RESULTS.diverged).tolist() == [False, False, False, True]
    assert int(sols.stats.steps[1]) == 300 and int(sols.stats.steps[0]) < 300
    assert int(sols.stats.steps[3]) < 100  # divergence is detected early, not at max_steps


# Maps without a fixed point: x - fn(x) never vanishes (scalar and vector, nonlinear).
def _drift(x, _):
    return x - 1.0 - 0.1 * jnp.sin(x)  # x - fn(x) = 1 + 0.1 sin(x) >= 0.9


def _tanh_push(x, args):
    w, _, _ = args
    return x + 1.0 + 0.5 * jnp.tanh(w @ x)  # every entry of fn(x) - x is >= 0.5


def _shift(x, _):
    return x + jnp.arange(1.0, x.size + 1)


NO_FIXED_POINT = [
    ("drift", _drift, jnp.zeros(1)),
    ("drift-vector", _drift, jnp.linspace(-1.0, 1.0, 5)),
    ("tanh-push", _tanh_push, jnp.zeros(N)),
    ("shift", _shift, jnp.zeros(4)),
]


# The code each solver reports: Anderson's extrapolation runs off on the drifts (diverged,
# within a few dozen steps); Picard only creeps, so it runs out of steps.
DIVERGES = {("Anderson", "drift"), ("Anderson", "drift-vector")}


@pytest.mark.parametrize("solver", [ng.Anderson(), ng.Picard(max_steps=500)])
@pytest.mark.parametrize("name, fn, x0", NO_FIXED_POINT, ids=[c[0] for c in NO_FIXED_POINT])
def test_no_fixed_point_is_never_successful(solver, name, fn, x0):
    w, u = _problem()
    args = (w, u, A0)
    sol = ng.fixed_point(fn, x0, args, solver=solver, throw=False)
    if (type(solver).__name__, name) in DIVERGES:
        assert bool(sol.result == ng.RESULTS.diverged), name
        assert int(sol.stats.steps) < 100  # said early, not at max_steps
    else:
        assert bool(sol.result == ng.RESULTS.max_steps_reached), name
        assert int(sol.stats.steps) == solver.max_steps
    # the last residual, measured independently, is far from the tolerance
    x = sol.value
    assert float(jnp.max(jnp.abs(fn(x, args) - x))) > 0.1
    with pytest.raises(eqx.EquinoxRuntimeError, match="diverged|max_steps"):
        jax.block_until_ready(ng.fixed_point(fn, x0, args, solver=solver).value)


def test_reported_fixed_points_are_fixed_points_in_absolute_terms():
    """The iterate's own size never loosens the test (the 1.3e10 case of the old rule)."""
    for fn, x0 in ((_drift, jnp.zeros(1)), (_shift, jnp.zeros(3))):
        sol = ng.fixed_point(fn, x0, None, throw=False)
        assert not bool(sol.result == ng.RESULTS.successful)
        assert float(sol.stats.residual) > 0.5


def _mixed(x, a):
    # a = 1: no fixed point; a = 0: a contraction with fixed point near 0.2
    good = 0.5 * jnp.tanh(x) + 0.2
    return a * _drift(x, None) + (1 - a) * good


@pytest.mark.parametrize("solver", [ng.Anderson(), ng.Picard(max_steps=400)])
def test_bad_samples_inside_vmap_and_grad(solver):
    a = jnp.array([0.0, 1.0, 0.0])
    x0 = jnp.zeros((3, 2))

    def solve(x0, a, throw):
        return ng.fixed_point(_mixed, x0, a, solver=solver, throw=throw)

    sols = jax.vmap(lambda x, a: solve(x, a, False))(x0, a)
    assert np.asarray(sols.result == ng.RESULTS.successful).tolist() == [True, False, True]
    single = solve(jnp.zeros(2), jnp.asarray(0.0), True).value
    assert np.allclose(np.asarray(sols.value[0]), np.asarray(single), atol=1e-12)
    with pytest.raises(eqx.EquinoxRuntimeError):
        jax.block_until_ready(jax.vmap(lambda x, a: solve(x, a, True).value)(x0, a))

    # gradients: NaN for the sample without a fixed point, exact for the others
    def loss(a, throw):
        return jnp.sum(jax.vmap(lambda x, a: solve(x, a, throw).value)(x0, a) ** 2)

    g = jax.grad(lambda a: loss(a, False))(a)
    assert bool(jnp.isnan(g[1])) and bool(jnp.all(jnp.isfinite(g[jnp.array([0, 2])])))
    fd = central_difference(
        lambda s: jnp.sum(solve(jnp.zeros(2), s, True).value ** 2), jnp.asarray(0.0), 0
    )
    assert abs(float(g[0]) - fd) <= 1e-6 * abs(fd)
    with pytest.raises(eqx.EquinoxRuntimeError):
        jax.block_until_ready(jax.grad(lambda a: loss(a, True))(a))


def test_nan_reports_nonfinite_and_throw_raises():
    w, u = _problem()
    bad = (w, u, A0.at[0].set(jnp.nan))
    sol = ng.fixed_point(tanh_map, jnp.zeros(N), bad, throw=False)
    assert bool(sol.result == ng.RESULTS.nonfinite)
    with pytest.raises(eqx.EquinoxRuntimeError, match="non-finite"):
        jax.block_until_ready(ng.fixed_point(tanh_map, jnp.zeros(N), bad).value)
    with pytest.raises(eqx.EquinoxRuntimeError, match="max_steps"):
        jax.block_until_ready(
            ng.fixed_point(lambda x, _: 1 - x, jnp.zeros(2), None, solver=ng.Picard()).value
        )


def test_failed_adjoint_never_returns_a_gradient():
    # forward converges (from the fixed point itself), adjoint cannot (J = 1.5 I).
    fn = lambda x, a: jnp.where(jnp.abs(x - a) < 1e-300, x, a + 1.5 * (x - a))
    loss = lambda a, throw: jnp.sum(
        ng.fixed_point(fn, a, a, solver=ng.Picard(max_steps=50), throw=throw).value
    )
    g = jax.grad(lambda a: loss(a, False))(jnp.ones(2))
    assert bool(jnp.all(jnp.isnan(g)))
    with pytest.raises(eqx.EquinoxRuntimeError):
        jax.block_until_ready(jax.grad(lambda a: loss(a, True))(jnp.ones(2)))


def test_adjoint_stats_are_reported():
    w, u = _problem()
    x = ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, A0)).value
    grads, adj = ng.fixed_point_vjp(tanh_map, x, (w, u, A0), 2 * x)
    assert bool(adj.result == ng.RESULTS.successful) and int(adj.stats.steps) > 0
    g = jax.grad(lambda a: jnp.sum(ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, a)).value ** 2))(
        A0
    )
    assert np.allclose(np.asarray(grads[2]), np.asarray(g), rtol=1e-8)


def test_singular_gram_never_nan():
    # a map that converges in one step makes the residual history exactly collinear/zero
    sol = ng.fixed_point(lambda x, b: 0.0 * x + b, jnp.zeros(3), jnp.ones(3))
    assert bool(sol.result == ng.RESULTS.successful)
    assert np.allclose(np.asarray(sol.value), 1.0)
    lin = ng.fixed_point(
        lambda x, b: 0.5 * x + b, jnp.zeros(3), jnp.ones(3), solver=ng.Anderson(history=8)
    )
    assert np.allclose(np.asarray(lin.value), 2.0)


def test_structural_errors():
    with pytest.raises(ValueError, match="same structure"):
        ng.fixed_point(lambda x, a: (x, x), jnp.zeros(2), None)
    with pytest.raises(ValueError, match="shapes"):
        ng.fixed_point(lambda x, a: jnp.zeros(3), jnp.zeros(2), None)
    with pytest.raises(ValueError, match="solver"):
        ng.fixed_point(lambda x, a: x, jnp.zeros(2), None, solver="anderson")
    with pytest.raises(ValueError, match="adjoint_solver"):
        ng.fixed_point(lambda x, a: x, jnp.zeros(2), None, adjoint_solver="gmres")
    with pytest.raises(ValueError, match="floating"):
        ng.fixed_point(lambda x, a: x, jnp.zeros(2, dtype=jnp.int32), None)
    with pytest.raises(ValueError, match="divergence"):
        ng.Anderson(divergence=0.5)
    with pytest.raises(ValueError, match="history"):
        ng.Anderson(history=0)
    with pytest.raises(ValueError, match="damping"):
        ng.Picard(damping=1.5)


@pytest.mark.parametrize("solver", [ng.Anderson(), ng.Picard()])
def test_optimistix_fixed_point_with_our_solvers(solver):
    w, u = _problem(3)
    args = (w, u, A0)
    ours = ng.fixed_point(tanh_map, jnp.zeros(N), args, solver=solver)
    theirs = optx.fixed_point(tanh_map, solver, jnp.zeros(N), args, max_steps=solver.max_steps)
    assert bool(theirs.result == optx.RESULTS.successful)
    # the same iteration under optimistix's loop: same iterate, same number of steps
    assert float(jnp.max(jnp.abs(ours.value - theirs.value))) <= 1e-14
    assert int(theirs.stats["num_steps"]) == int(ours.stats.steps)
    g_ours = jax.grad(
        lambda a: jnp.sum(
            ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, a), solver=solver).value ** 2
        )
    )(A0)
    g_optx = jax.grad(
        lambda a: jnp.sum(optx.fixed_point(tanh_map, solver, jnp.zeros(N), (w, u, a)).value ** 2)
    )(A0)
    assert np.allclose(np.asarray(g_ours), np.asarray(g_optx), rtol=1e-8)
    # a map without a fixed point is a failure in optimistix's codes too
    bad = optx.fixed_point(_drift, solver, jnp.zeros(1), max_steps=300, throw=False)
    assert not bool(bad.result == optx.RESULTS.successful)
    # pytree iterates work through optimistix as well
    tree = optx.fixed_point(
        lambda y, _: {"a": 0.5 * y["a"] + 1.0, "b": jnp.cos(y["b"])},
        solver,
        {"a": jnp.zeros(2), "b": jnp.zeros(())},
    )
    assert np.allclose(np.asarray(tree.value["a"]), 2.0)
    assert abs(float(tree.value["b"]) - 0.7390851332151607) <= 1e-9


@pytest.mark.parametrize(
    "adjoint", [lx.GMRES(rtol=1e-13, atol=1e-13), lx.LU()], ids=["gmres", "lu"]
)
def test_lineax_adjoint_matches_the_fixed_point_adjoint(adjoint):
    w, u = _problem()

    def loss(a, adj):
        x = ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, a), adjoint_solver=adj).value
        return jnp.sum(x**2) + jnp.sum(jnp.sin(x))

    g_ref = jax.grad(lambda a: loss(a, None))(A0)
    g_lx = jax.grad(lambda a: loss(a, adjoint))(A0)
    assert np.allclose(np.asarray(g_lx), np.asarray(g_ref), rtol=1e-8)
    x = ng.fixed_point(tanh_map, jnp.zeros(N), (w, u, A0)).value
    grads, adj = ng.fixed_point_vjp(tanh_map, x, (w, u, A0), 2 * x, solver=adjoint)
    assert bool(adj.result == ng.RESULTS.successful) and float(adj.stats.residual) <= 1e-10
    grads_fp, _ = ng.fixed_point_vjp(tanh_map, x, (w, u, A0), 2 * x)
    assert np.allclose(np.asarray(grads[2]), np.asarray(grads_fp[2]), rtol=1e-8)
    # a singular adjoint system (J = I) is reported, never a number
    fn = lambda x, a: x + 0.0 * a
    _, bad = ng.fixed_point_vjp(fn, jnp.ones(2), jnp.ones(2), jnp.ones(2), solver=adjoint)
    assert not bool(bad.result == ng.RESULTS.successful)


@pytest.mark.parametrize("solver", [ng.Anderson(history=3), ng.Picard(), ng.Anderson(mixing=0.7)])
def test_batched_rows_match_vmap(solver):
    # Rows that converge at different speeds (different contractions), one with a NaN start
    # and one that oscillates forever: each row keeps its own value, code and step count.
    w, u = _problem(2, 0.9)
    scales = jnp.array([0.2, 0.5, 0.95, 0.7, 0.9])
    a = jnp.stack([0.1 * A0 * (1 + i) for i in range(5)])

    def fn(x, args):
        s, a = args
        return s * jnp.tanh(x @ w.T + a @ u.T)

    x0 = jnp.zeros((5, N)).at[3, 0].set(jnp.nan)
    rows = ng.fixed_point(
        lambda x, args: fn(x, args),
        x0,
        (scales[:, None], a),
        solver=solver,
        throw=False,
        batched=True,
    )
    each = jax.vmap(lambda x, s, a: ng.fixed_point(fn, x, (s, a), solver=solver, throw=False))(
        x0, scales[:, None], a
    )
    ok = [True, True, True, False, True]
    assert np.asarray(rows.result == ng.RESULTS.successful).tolist() == ok
    assert np.asarray(rows.result == each.result).all()
    assert np.asarray(rows.result == ng.RESULTS.nonfinite).tolist()[3]
    np.testing.assert_array_equal(np.asarray(rows.stats.steps), np.asarray(each.stats.steps))
    good = np.asarray(ok)
    np.testing.assert_allclose(
        np.asarray(rows.value)[good], np.asarray(each.value)[good], rtol=0, atol=1e-12
    )
    steps = np.asarray(rows.stats.steps)
    assert steps[0] < steps[2]  # the fast row stopped early, its value kept
    res = fn(rows.value, (scales[:, None], a)) - rows.value
    assert float(jnp.max(jnp.abs(res[good]))) <= 1e-9

    def loss(a, batched):
        if batched:
            v = ng.fixed_point(
                fn, jnp.zeros((5, N)), (scales[:, None], a), solver=solver, batched=True
            ).value
        else:
            v = jax.vmap(
                lambda s, a: ng.fixed_point(fn, jnp.zeros(N), (s, a), solver=solver).value
            )(scales[:, None], a)
        return jnp.sum(v**2 + jnp.sin(v))

    g_rows, g_each = jax.grad(lambda a: loss(a, True))(a), jax.grad(lambda a: loss(a, False))(a)
    np.testing.assert_allclose(np.asarray(g_rows), np.asarray(g_each), rtol=1e-8, atol=1e-12)
    fd = central_difference(lambda t: loss(a.at[2, 1].set(t), False), a[2, 1], 0)
    assert abs(float(g_rows[2, 1]) - fd) <= 1e-6 * abs(fd)


def test_batched_failures_raise_and_poison_the_gradient():
    def fn(x, c):
        return c[:, None] * x + 1.0

    c = jnp.array([0.5, -1.0, 0.3])  # the middle row oscillates and never converges
    solver = ng.Picard(max_steps=200)
    sol = ng.fixed_point(fn, jnp.zeros((3, 2)), c, solver=solver, throw=False, batched=True)
    assert np.asarray(sol.result == ng.RESULTS.max_steps_reached).tolist() == [False, True, False]
    assert np.asarray(sol.stats.steps).tolist()[1] == 200
    np.testing.assert_allclose(
        np.asarray(sol.value)[[0, 2]], [[2.0, 2.0], [1 / 0.7, 1 / 0.7]], rtol=1e-8
    )
    with pytest.raises(eqx.EquinoxRuntimeError, match="max_steps"):
        jax.block_until_ready(
            ng.fixed_point(fn, jnp.zeros((3, 2)), c, solver=solver, batched=True).value
        )
    g = jax.grad(
        lambda c: jnp.sum(
            ng.fixed_point(fn, jnp.zeros((3, 2)), c, solver=solver, throw=False, batched=True).value
        )
    )(c)
    assert bool(jnp.all(jnp.isnan(g)))  # one failed row: never a silent number
    with pytest.raises(ValueError, match="leading"):
        ng.fixed_point(
            lambda x, _: x, {"a": jnp.zeros((3, 2)), "b": jnp.zeros((4, 2))}, None, batched=True
        )
    with pytest.raises(ValueError, match="rows"):
        ng.Anderson().run_rows(lambda x: x, jnp.zeros(3))
    with pytest.raises(ValueError, match="batched"):
        ng.fixed_point(lambda x, _: x, jnp.zeros((3, 2)), None, batched="yes")
