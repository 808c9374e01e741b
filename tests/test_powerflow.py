import logging
import warnings

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pytest
from helpers import central_difference, pandapower_voltages, quiet_pandapower_network
from hypothesis import example, given, settings

import neogrid_jax as ng
from neogrid_jax import internal


@pytest.fixture(scope="module")
def feeder():
    return ng.ieee33()


def test_nominal_check_values(feeder):
    sol = ng.power_flow(feeder, feeder.p_nom, feeder.q_nom)
    assert bool(sol.converged)
    v = np.asarray(sol.v)
    assert abs(100 * np.mean(np.abs(v - 1)) - 5.32) <= 0.01
    assert round(float(v.min()), 4) == 0.9131
    assert feeder.bus_names[int(v.argmin())] + 1 == 18  # paper numbering


def test_agrees_with_pandapower_on_dataset1_scenarios(feeder):
    net = quiet_pandapower_network(pn.case33bw)
    p, q = internal.sample_loads(feeder, 50, seed=7)
    sol = ng.power_flow(feeder, jnp.asarray(p), jnp.asarray(q))
    assert bool(jnp.all(sol.converged))
    ref = np.stack([pandapower_voltages(net, feeder, p[k], q[k]) for k in range(50)])
    assert np.max(np.abs(ref - np.asarray(sol.v))) <= 1e-8


@pytest.mark.parametrize(
    "factory", [lambda: pn.create_cigre_network_mv(with_der="pv_wind"), pn.create_cigre_network_lv]
)
def test_agrees_with_pandapower_on_other_feeders(factory):
    net = quiet_pandapower_network(factory)
    feeder = ng.from_pandapower(net)
    p, q = internal.sample_loads(feeder, 20, seed=1, q_perturbation=None)
    sol = ng.power_flow(feeder, jnp.asarray(p), jnp.asarray(q))
    assert bool(jnp.all(sol.converged))
    ref = np.stack([pandapower_voltages(net, feeder, p[k], q[k]) for k in range(20)])
    assert np.max(np.abs(ref - np.asarray(sol.v))) <= 1e-8


def test_dense_and_tree_agree(feeder):
    p, q = internal.sample_loads(feeder, 50, seed=3)
    a = ng.power_flow(feeder, jnp.asarray(p), jnp.asarray(q), method="dense")
    b = ng.power_flow(feeder, jnp.asarray(p), jnp.asarray(q), method="tree")
    assert np.max(np.abs(np.asarray(a.v - b.v))) <= 1e-10


@pytest.mark.parametrize("method", ["dense", "tree"])
def test_chunk_rows_are_the_scenarios_solved_alone(feeder, method):
    """A batch is solved in chunks, each chunk's scenarios the rows of one loop: every row
    stops on its own test, so it is the scenario solved alone, in as many sweeps and to
    round-off (the vectorised sweep may round differently), and a row that fails (an
    overload) fails alone."""
    p, q = internal.sample_loads(feeder, 10, seed=5)
    p, q = jnp.asarray(p), jnp.asarray(q)
    p = p.at[6].multiply(40.0)  # beyond voltage collapse
    batch = ng.power_flow(feeder, p, q, method=method, chunk_size=4)  # chunks 4, 4, 2
    assert np.asarray(batch.converged).tolist() == [k != 6 for k in range(10)]
    assert np.all(np.isnan(np.asarray(batch.v[6])))
    steps = np.asarray(batch.steps)
    assert len(set(steps[np.arange(10) != 6].tolist())) > 1  # rows of different lengths
    for k in range(10):
        alone = ng.power_flow(feeder, p[k], q[k], method=method)
        np.testing.assert_allclose(np.asarray(batch.v[k]), np.asarray(alone.v), rtol=0, atol=1e-15)
        np.testing.assert_allclose(
            np.asarray(batch.angle[k]), np.asarray(alone.angle), rtol=0, atol=1e-15
        )
        assert int(batch.steps[k]) == int(alone.steps)


def test_top_level_batches_share_one_compiled_block(feeder, caplog):
    """Called with concrete arrays, batches of different sizes beyond one chunk are solved
    in blocks of one shape: one compilation for both (the jitted function alone compiles
    once per batch size). Rows the jitted function solves in whole chunks are equal to
    the bit; its last, shorter chunk (here one row) may round differently (4e-16
    measured with the tree method), in as many sweeps."""
    p, q = internal.sample_loads(feeder, 100, seed=3)
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        a = ng.power_flow(feeder, p[:60], q[:60], method="dense", chunk_size=9)
        b = ng.power_flow(feeder, p, q, method="dense", chunk_size=9)
    compiles = [r for r in caplog.records if "Compiling jit(power_flow)" in r.getMessage()]
    assert len(compiles) == 1, [r.getMessage()[:120] for r in compiles]
    ref = ng.power_flow.__wrapped__(
        feeder, jnp.asarray(p), jnp.asarray(q), method="dense", chunk_size=9
    )
    whole = 100 // 9 * 9
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(ref), strict=True):
        np.testing.assert_array_equal(np.asarray(x)[:whole], np.asarray(y)[:whole])
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(b.steps), np.asarray(ref.steps))
    np.testing.assert_array_equal(np.asarray(a.v), np.asarray(ref.v)[:60])
    assert a.v.shape == (60, feeder.n_bus) and b.steps.shape == (100,)


def test_gradient_matches_finite_differences(feeder):
    w = jnp.linspace(0.5, 1.5, feeder.n_bus)

    def loss(p, q):
        return jnp.sum(w * ng.power_flow(feeder, p, q).v ** 2)

    gp, gq = jax.grad(loss, argnums=(0, 1))(feeder.p_nom, feeder.q_nom)
    for i in (0, 5, 17, 31):
        fd_p = central_difference(lambda p: loss(p, feeder.q_nom), feeder.p_nom, i)
        fd_q = central_difference(lambda q: loss(feeder.p_nom, q), feeder.q_nom, i)
        assert abs(float(gp[i]) - fd_p) <= 1e-6 * max(abs(fd_p), 1e-3)
        assert abs(float(gq[i]) - fd_q) <= 1e-6 * max(abs(fd_q), 1e-3)


def test_batched_gradient_matches_single(feeder):
    p, q = internal.sample_loads(feeder, 3, seed=0)
    p, q = jnp.asarray(p), jnp.asarray(q)
    g = jax.grad(lambda p: jnp.sum(ng.power_flow(feeder, p, q).v))(p)
    g1 = jax.grad(lambda p1: jnp.sum(ng.power_flow(feeder, p1, q[1]).v))(p[1])
    assert np.allclose(np.asarray(g[1]), np.asarray(g1), rtol=1e-9, atol=1e-12)


def test_overload_is_flagged(feeder):
    sol = ng.power_flow(feeder, 8 * feeder.p_nom, 8 * feeder.q_nom)
    assert not bool(sol.converged)
    assert bool(jnp.all(jnp.isnan(sol.v)))


def test_nonfinite_input_is_flagged(feeder):
    p = feeder.p_nom.at[3].set(jnp.nan)
    q = jnp.stack([feeder.q_nom, feeder.q_nom.at[0].set(jnp.inf)])
    sol = ng.power_flow(feeder, jnp.stack([p, feeder.p_nom]), q)
    assert np.asarray(sol.converged).tolist() == [False, False]
    good = ng.power_flow(feeder, jnp.stack([feeder.p_nom, p]), jnp.stack([feeder.q_nom] * 2))
    assert np.asarray(good.converged).tolist() == [True, False]


@pytest.mark.parametrize(
    "p_shape, q_shape", [((31,), (31,)), ((32,), (2, 32)), ((2, 3, 32), (2, 3, 32))]
)
def test_bad_shapes(feeder, p_shape, q_shape):
    with pytest.raises(ValueError, match="`p`"):
        ng.power_flow(feeder, jnp.zeros(p_shape), jnp.zeros(q_shape))


def test_bad_method_dtype_and_tol(feeder):
    with pytest.raises(ValueError, match="method"):
        ng.power_flow(feeder, feeder.p_nom, feeder.q_nom, method="newton")
    with pytest.raises(ValueError, match="floating-point"):
        ng.power_flow(feeder, jnp.zeros(32, dtype=jnp.int32), feeder.q_nom.astype(jnp.int32))
    with pytest.raises(ValueError, match="tol"):
        ng.power_flow(feeder, feeder.p_nom, feeder.q_nom, tol=0.0)
    # float32 cannot meet the default tolerance: said up front, not as 100 % failures.
    p32, q32 = feeder.p_nom.astype(jnp.float32), feeder.q_nom.astype(jnp.float32)
    with pytest.raises(ValueError, match="jax_enable_x64"):
        ng.power_flow(feeder, p32, q32)
    with pytest.raises(ValueError, match="empty batch"):
        ng.power_flow(feeder, jnp.zeros((0, 32)), jnp.zeros((0, 32)))
    with pytest.raises(ValueError, match="one shape"):
        ng.power_flow(feeder, jnp.zeros((3, 32)), jnp.zeros((2, 32)))


def test_non_finite_loads_and_collapsed_voltages_are_flagged(feeder):
    # NaN or inf loads: a `nonfinite` scenario, NaN voltages, never numbers; the others of
    # the batch are solved as usual.
    p = jnp.tile(feeder.p_nom, (3, 1)).at[1, 4].set(jnp.nan).at[2, 0].set(jnp.inf)
    q = jnp.tile(feeder.q_nom, (3, 1))
    sol = ng.power_flow(feeder, p, q)
    assert np.asarray(sol.result == ng.RESULTS.nonfinite).tolist() == [False, True, True]
    assert bool(jnp.all(jnp.isnan(sol.v[1:]))) and bool(jnp.all(jnp.isfinite(sol.v[0])))
    loop = ng.closed_loop("ac", feeder, ng.ieee1547_default(feeder), p, q, throw=False)
    assert np.asarray(loop.result == ng.RESULTS.nonfinite).tolist() == [False, True, True]
    # A solution that converges to a collapsed voltage (at or below 1e-3 p.u.) is
    # `nonphysical`, never a successful answer: here a source held at 1e-4 p.u.
    low = ng.radial_feeder([-1, 0, 1], [0.01] * 3, [0.02] * 3, [0.0] * 3, [0.0] * 3, v0=1e-4)
    sol = ng.power_flow(low, low.p_nom, low.q_nom)
    assert bool(sol.result == ng.RESULTS.nonphysical) and not bool(sol.converged)
    assert bool(jnp.all(jnp.isnan(sol.v)))
    fine = ng.radial_feeder([-1, 0, 1], [0.01] * 3, [0.02] * 3, [0.0] * 3, [0.0] * 3, v0=2e-3)
    assert bool(ng.power_flow(fine, fine.p_nom, fine.q_nom).converged)


def _random_tree_net(parents, r, x, p, q):
    net = pp.create_empty_network(sn_mva=1.0)
    buses = [pp.create_bus(net, vn_kv=12.66) for _ in range(len(parents) + 1)]
    pp.create_ext_grid(net, buses[0], vm_pu=1.0)
    zbase = 12.66**2 / 1.0
    for i, par in enumerate(parents):
        pp.create_line_from_parameters(
            net,
            buses[par + 1],
            buses[i + 1],
            length_km=1.0,
            r_ohm_per_km=r[i] * zbase,
            x_ohm_per_km=x[i] * zbase,
            c_nf_per_km=0.0,
            max_i_ka=10.0,
        )
        pp.create_load(net, buses[i + 1], p_mw=p[i], q_mvar=q[i])
    return net


@st.composite
def trees(draw):
    n = draw(st.integers(2, 25))
    parents = [draw(st.integers(-1, i - 1)) for i in range(n)]
    r = draw(st.lists(st.floats(1e-4, 5e-3), min_size=n, max_size=n))
    x = draw(st.lists(st.floats(1e-4, 5e-3), min_size=n, max_size=n))
    p = draw(st.lists(st.floats(-0.2, 0.5), min_size=n, max_size=n))
    q = draw(st.lists(st.floats(-0.3, 0.3), min_size=n, max_size=n))
    return parents, r, x, p, q


@settings(max_examples=10, deadline=None, derandomize=True)
@given(trees())
@example(tree=([-1, -1], [1e-4, 1e-4], [1e-4, 1e-4], [0.0, 0.0], [0.0, 0.0]))  # stiff lines
def test_random_trees_agree_with_pandapower(tree):
    parents, r, x, p, q = tree
    net = _random_tree_net(parents, r, x, p, q)
    feeder = ng.from_pandapower(net)
    sol = ng.power_flow(feeder, feeder.p_nom, feeder.q_nom)
    assert bool(sol.converged)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, algorithm="nr", tolerance_mva=1e-10, init="flat", max_iteration=50)
    ref = net.res_bus.vm_pu.loc[list(feeder.bus_names)].to_numpy()
    assert np.max(np.abs(ref - np.asarray(sol.v))) <= 1e-8
    # the same tree built directly from its per-unit data
    direct = ng.radial_feeder(parents, r, x, p, q, base_mva=1.0)
    v2 = ng.power_flow(direct, direct.p_nom, direct.q_nom).v
    assert np.max(np.abs(np.asarray(v2) - np.asarray(sol.v))) <= 1e-10
    # an overloaded copy is flagged, never returned as a solution: ten times the power a
    # lossless line of the smallest impedance could carry, at every bus
    scale = 10.0 / float(np.min(np.hypot(r, x)))
    over = ng.power_flow(direct, scale * (jnp.abs(direct.p_nom) + 1), direct.q_nom)
    assert not bool(over.converged)


@pytest.mark.parametrize("name", ["cigre-mv", "cigre-lv"])
def test_reproduce_feeders_agree_with_pandapower(name):
    """The feeders of `neogrid reproduce --feeder cigre-*`, on their dataset-1 recipe."""
    feeder = ng.feeder_by_name(name)
    factory = {
        "cigre-mv": lambda: pn.create_cigre_network_mv(with_der=False),
        "cigre-lv": pn.create_cigre_network_lv,
    }[name]
    net = quiet_pandapower_network(factory)
    p, q = internal.sample_loads(feeder, 30, seed=4, q_scale=ng.der_load_scale(feeder))
    sol = ng.power_flow(feeder, jnp.asarray(p), jnp.asarray(q))
    assert bool(jnp.all(sol.converged))
    ref = np.stack([pandapower_voltages(net, feeder, p[k], q[k]) for k in range(30)])
    assert np.max(np.abs(ref - np.asarray(sol.v))) <= 1e-8
    # the perturbation moved the voltages well beyond the nominal profile
    assert np.ptp(ref, axis=0).max() > 0.02


@pytest.fixture(scope="module")
def big_tree():
    """A random 200-bus radial feeder (above DENSE_MAX_BUSES: `method="auto"` takes the tree method)."""
    rng = np.random.default_rng(11)
    n = 200
    parents = [-1] + [int(rng.integers(0, i)) for i in range(1, n)]
    r, x = rng.uniform(2e-4, 1.2e-3, n), rng.uniform(2e-4, 1.2e-3, n)
    p, q = rng.uniform(-0.01, 0.03, n), rng.uniform(-0.01, 0.015, n)
    net = _random_tree_net(parents, r, x, p, q)
    return net, ng.from_pandapower(net)


def test_tree_agrees_with_pandapower_magnitudes_and_angles(big_tree, feeder):
    net, big = big_tree
    assert big.n_bus > internal.DENSE_MAX_BUSES
    sol = ng.power_flow(big, big.p_nom, big.q_nom)  # auto: the tree method
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, algorithm="nr", tolerance_mva=1e-10, init="flat", max_iteration=50)
    ref = net.res_bus.loc[list(big.bus_names)]
    assert np.max(np.abs(ref.vm_pu.to_numpy() - np.asarray(sol.v))) <= 1e-8
    assert np.max(np.abs(np.deg2rad(ref.va_degree.to_numpy()) - np.asarray(sol.angle))) <= 1e-8
    assert float(np.max(np.abs(np.asarray(sol.angle)))) > 1e-3  # the angles are not trivial
    # IEEE 33 through the tree method explicitly, angles included
    net33 = quiet_pandapower_network(pn.case33bw)
    s33 = ng.power_flow(feeder, feeder.p_nom, feeder.q_nom, method="tree")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net33, algorithm="nr", tolerance_mva=1e-10, init="flat", max_iteration=50)
    ref33 = net33.res_bus.loc[list(feeder.bus_names)]
    assert np.max(np.abs(ref33.vm_pu.to_numpy() - np.asarray(s33.v))) <= 1e-8
    assert np.max(np.abs(np.deg2rad(ref33.va_degree.to_numpy()) - np.asarray(s33.angle))) <= 1e-8


def test_tree_gradient_matches_finite_differences(big_tree):
    _, big = big_tree
    w = jnp.linspace(0.5, 1.5, big.n_bus)

    @jax.jit
    def loss(p, q):
        sol = ng.power_flow(big, p, q, method="tree")
        return jnp.sum(w * sol.v**2) + jnp.sum(jnp.sin(sol.angle))

    gp, gq = jax.grad(loss, argnums=(0, 1))(big.p_nom, big.q_nom)
    # h = 1e-4 MW (the loads are 10-30 kW): with h = 1e-6 the loss's rounding (about 200
    # x 1e-16, over 2h) alone is 1e-6 of the smallest derivatives; here the worst relative
    # error is about 7e-9, with or without XLA's backend optimizations
    for i in (0, 57, 123, 199):
        fd_p = central_difference(lambda p: loss(p, big.q_nom), big.p_nom, i, h=1e-4)
        fd_q = central_difference(lambda q: loss(big.p_nom, q), big.q_nom, i, h=1e-4)
        assert abs(float(gp[i]) - fd_p) <= 1e-7 * max(abs(fd_p), 1e-3)
        assert abs(float(gq[i]) - fd_q) <= 1e-7 * max(abs(fd_q), 1e-3)


def test_block_tree_transposed_solve_and_its_gradients():
    """`BlockTree.solve_transpose` against a dense `Y^T` solve on a random tree of 3 x 3
    complex blocks (not symmetric); `solve`'s vector-Jacobian product (the transposed
    solve) against reverse mode through the sweeps, and, with the blocks themselves
    differentiated, against finite differences. The tree is small, so its sweeps are one
    `scan` over padded levels (rolled); the levels written out one by one (unrolled) give
    the same solves."""
    rng = np.random.default_rng(0)
    n, k = 40, 3
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    order, ptr = internal.levels(parent)
    inv = np.empty(n, dtype=int)
    inv[order] = np.arange(n)
    par = np.array([inv[parent[i]] if parent[i] >= 0 else -1 for i in order])

    def cplx(*shape):
        return rng.normal(size=shape) + 1j * rng.normal(size=shape)

    diag, up, low = cplx(n, k, k) + 6 * np.eye(k), cplx(n, k, k), cplx(n, k, k)
    up[par < 0], low[par < 0] = 0, 0
    tree = internal.BlockTree(jnp.asarray(diag), jnp.asarray(up), jnp.asarray(low), par, ptr)
    y = np.zeros((n * k, n * k), dtype=complex)
    for b in range(n):
        y[b * k : (b + 1) * k, b * k : (b + 1) * k] = diag[b]
        if par[b] >= 0:
            a = par[b]
            y[b * k : (b + 1) * k, a * k : (a + 1) * k] = up[b]
            y[a * k : (a + 1) * k, b * k : (b + 1) * k] = low[b]
    r, g = cplx(n, k), cplx(n, k)
    unrolled = internal.BlockTree(
        jnp.asarray(diag), jnp.asarray(up), jnp.asarray(low), par, ptr, rolled=False
    )
    assert tree.rolled and not unrolled.rolled
    with pytest.raises(ValueError, match="`rolled` must be"):
        internal.BlockTree(
            jnp.asarray(diag), jnp.asarray(up), jnp.asarray(low), par, ptr, rolled="yes"
        )
    assert tree.dinv.shape == (len(ptr) - 1, np.diff(ptr).max(), k, k)  # levels x widest
    for t in (unrolled, tree):  # the default (rolled) last: the reverse passes below use it
        solve, sweeps, solve_t = (
            jax.jit(lambda x, f=f: f(x))  # compiled, not op by op
            for f in (t.solve, t._sweeps, t.solve_transpose)
        )
        assert (
            np.max(
                np.abs(np.asarray(solve(jnp.asarray(r))).ravel() - np.linalg.solve(y, r.ravel()))
            )
            <= 1e-12
        )
        assert (
            np.max(
                np.abs(
                    np.asarray(solve_t(jnp.asarray(g))).ravel() - np.linalg.solve(y.T, g.ravel())
                )
            )
            <= 1e-12
        )
    _, vjp = jax.vjp(solve, jnp.asarray(r))
    _, vjp_sweeps = jax.vjp(sweeps, jnp.asarray(r))
    assert float(jnp.max(jnp.abs(vjp(jnp.asarray(g))[0] - vjp_sweeps(jnp.asarray(g))[0]))) <= 1e-12

    @jax.jit  # one compilation for the gradient's 8 finite-difference evaluations
    def loss(d):
        t = internal.BlockTree(
            jax.lax.complex(d, jnp.asarray(diag.imag)), jnp.asarray(up), jnp.asarray(low), par, ptr
        )
        return jnp.sum(jnp.abs(t.solve(jnp.asarray(r))) ** 2)

    d0 = jnp.asarray(diag.real)
    grad = jax.grad(loss)(d0)
    for i in (0, 17, 200, 359):
        # h = 1e-5: the difference's roundoff is about eps |loss| / h (4e-9 at h = 1e-6,
        # the tolerance's size on one machine), its truncation about h^2
        fd = central_difference(loss, d0, i, h=1e-5)
        assert abs(float(grad.ravel()[i]) - fd) <= 1e-6 * max(abs(fd), 1e-3)
