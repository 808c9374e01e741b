"""The topology-aware ReLU surrogate: its tree maps, partition, fit, MILP embedding, files."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, optimized

import neogrid_jax as ng
from neogrid_jax import internal
from neogrid_jax._tree_mlp import from_blocks, path_sum, subtree_sum, to_blocks


def _random_tree(n, seed, roots=2):
    rng = np.random.default_rng(seed)
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    parent[rng.choice(np.arange(1, n), roots - 1, replace=False)] = -1
    return parent


def _path_matrix(parent):
    n = parent.size
    t = np.zeros((n, n))
    for i in range(n):
        j = i
        while j >= 0:
            t[i, j] = 1.0
            j = parent[j]
    return t


def _copies(feeder, k):
    """`k` copies of a radial feeder, each fed by the slack: k times the independent loads."""
    par = np.asarray(feeder.parent_static)
    n = par.size
    parent = np.concatenate([np.where(par < 0, -1, par + c * n) for c in range(k)])
    tile = lambda a: np.tile(np.asarray(a), k)  # noqa: E731
    return ng.radial_feeder(
        parent,
        tile(feeder.r),
        tile(feeder.x),
        tile(feeder.p_nom),
        tile(feeder.q_nom),
        base_mva=feeder.base_mva,
        der_buses=np.concatenate([np.asarray(feeder.der_buses) + c * n for c in range(k)]),
        name=f"{feeder.name} x{k}",
    )


@pytest.fixture(scope="module")
def ieee33_data():
    feeder = ng.ieee33()
    data = ng.make_dataset(feeder, 1500, seed=0)
    return feeder, data.split(1200)


@pytest.fixture(scope="module")
def tree33(ieee33_data):
    feeder, (train, _) = ieee33_data
    with optimized():  # a training loop: the optimized program repays its compile
        return ng.fit_tree_mlp(
            train,
            feeder,
            key=jax.random.PRNGKey(0),
            block_size=12,
            hidden=8,
            steps=600,
            learning_rate=3e-3,
        )


def test_tree_maps_match_the_path_matrix():
    parent = _random_tree(60, 0, roots=3)
    blocks = ng.tree_partition(parent, 7)
    t = ng.TreeIndex.build(parent, blocks)
    tm = _path_matrix(parent)
    x = np.random.default_rng(1).standard_normal((4, 2, 60))
    assert np.max(np.abs(np.asarray(path_sum(jnp.asarray(x), t)) - x @ tm.T)) < 1e-13
    assert np.max(np.abs(np.asarray(subtree_sum(jnp.asarray(x), t)) - x @ tm)) < 1e-13
    # each map's custom gradient is its transpose's: against the dense path matrix
    w = np.random.default_rng(2).standard_normal(x.shape)
    for f, dense in ((path_sum, x @ tm.T), (subtree_sum, x @ tm)):
        g = jax.grad(lambda a, f=f: jnp.sum(jnp.sin(f(a, t)) * w))(jnp.asarray(x))
        m = tm if f is path_sum else tm.T
        assert np.max(np.abs(np.asarray(g) - (np.cos(dense) * w) @ m)) < 1e-12
    xb = to_blocks(jnp.asarray(x), t)
    assert np.array_equal(np.asarray(from_blocks(xb, t)), x)
    g = jax.grad(lambda a: jnp.sum(to_blocks(a, t) ** 2))(jnp.asarray(x))
    assert np.allclose(np.asarray(g), 2 * x, atol=0)  # each bus in one slot: padding dropped


@pytest.mark.parametrize("block_size", [1, 3, 8, 100])
def test_partition_covers_every_bus_once(block_size):
    parent = _random_tree(80, 3, roots=4)
    blocks = ng.tree_partition(parent, block_size)
    flat = np.concatenate(blocks)
    assert np.array_equal(np.sort(flat), np.arange(80))
    assert max(b.size for b in blocks) <= block_size
    if block_size >= 80:
        assert len(blocks) == 1  # a small grid (or a single LV grid) is one block
    # each block is closed upwards within itself: a bus's parent is in its block, or the
    # bus is the top of one of the block's parts
    for b in blocks:
        tops = [j for j in b if parent[j] not in b]
        assert all(parent[j] < 0 or parent[j] not in set(b.tolist()) for j in tops)
    assert ng.tree_partition(np.array([-1]), 4)[0].tolist() == [0]  # a grid with one bus


def test_partition_on_ieee33():
    blocks = ng.tree_partition(ng.feeder_tree(ng.ieee33()), 12)
    assert sorted(np.concatenate(blocks).tolist()) == list(range(32))
    assert all(b.size <= 12 for b in blocks) and len(blocks) >= 3


def test_fit_beats_least_squares_and_contains_it(ieee33_data, tree33):
    feeder, (train, test) = ieee33_data
    ls = ng.fit_least_squares(train)
    mse = lambda m, d: float(np.mean((np.asarray(m(d.p, d.q)) - np.asarray(d.v)) ** 2))  # noqa: E731
    assert mse(tree33, test) < 0.5 * mse(ls, test)
    assert mse(tree33, train) <= mse(ls, train)
    # the linear part is the least-squares fit, exactly
    assert np.array_equal(np.asarray(tree33.linear.W), np.asarray(ls.W))
    # with the correction's output weights at zero the model is its linear part
    off = eqx.tree_at(lambda m: m.w2, tree33, jnp.zeros_like(tree33.w2))
    assert np.max(np.abs(np.asarray(off(test.p, test.q)) - np.asarray(ls(test.p, test.q)))) < 1e-14
    n = tree33.n_parameters()
    assert n["correction"] == sum(b.size * 3 * 8 for b in tree33.partition()) + tree33.n_units


def test_never_worse_than_its_linear_part(ieee33_data):
    """A step that ruins the correction (learning rate 10^3) is switched off: the model is
    then its linear part on the training data."""
    feeder, (train, _) = ieee33_data
    bad = ng.fit_tree_mlp(
        train,
        feeder,
        key=jax.random.PRNGKey(1),
        block_size=12,
        hidden=4,
        steps=2,
        learning_rate=1e3,
        final_learning_rate=1e3,
    )
    assert not np.any(np.asarray(bad.w2))
    ls = ng.fit_least_squares(train)
    assert (
        np.max(np.abs(np.asarray(bad(train.p, train.q)) - np.asarray(ls(train.p, train.q)))) < 1e-14
    )


def test_each_block_sees_its_own_buses_flows(tree33):
    """Block k's units depend on the flows P_j, Q_j of its own buses j, and on no other."""
    n = tree33.n_bus
    z = jnp.asarray(np.random.default_rng(0).uniform(0, 1, 2 * n))
    jac = np.asarray(jax.jacrev(tree33.pre_activations)(z))  # (blocks, hidden, 2N)
    for k, buses in enumerate(tree33.partition()):
        seen = np.nonzero(np.any(jac[k] != 0, axis=0))[0]
        assert seen.tolist() == sorted([*buses.tolist(), *(buses + n).tolist()])


def test_gradient_against_finite_differences(tree33, ieee33_data):
    _, (_, test) = ieee33_data
    p0, q0 = np.asarray(test.p[0]), np.asarray(test.q[0])
    w = np.linspace(-1, 1, 32)
    f = lambda x: jnp.sum(w * tree33(x[:32], x[32:]))  # noqa: E731
    x0 = jnp.asarray(np.concatenate([p0, q0]))
    g = np.asarray(jax.grad(f)(x0))
    for i in (0, 5, 17, 31, 32 + 3, 32 + 24):
        fd = central_difference(lambda x: f(jnp.asarray(x)), np.asarray(x0), i, h=1e-6)
        assert abs(g[i] - fd) < 1e-7 * max(1.0, abs(fd)), (i, g[i], fd)


def test_der_response_is_the_model(tree33, ieee33_data):
    feeder, (_, test) = ieee33_data
    der = jnp.asarray(feeder.der_buses)
    prepare, step = internal.der_response(tree33, der)
    p, q = test.p[3], test.q[3]
    dq = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, der.size))
    full = tree33(p, q.at[der].add(dq))[der]
    assert np.max(np.abs(np.asarray(step(prepare(p, q), dq) - full))) < 1e-13


def _embedding_error(model, feeder, test, *, scenarios, points, seed):
    """The largest gap between the MILP embedding's voltages and the model's, at random
    points of the VVO box around the first `scenarios` rows of `test`."""
    net = internal.ReluNet(model, feeder)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    der = np.asarray(feeder.der_buses)
    worst = 0.0
    for i in range(scenarios):
        p, q = np.asarray(test.p[i]), np.asarray(test.q[i])
        z0 = net.z0(p, q)
        for _ in range(points):
            qg = rng.uniform(lo, hi)
            qn = q.copy()
            qn[der] -= qg
            v = np.asarray(model(jnp.asarray(p), jnp.asarray(qn)))
            worst = max(worst, float(np.max(np.abs(net.voltages(z0, qg) - v))))
    return worst, net


def test_milp_embedding_equals_the_forward_pass(tree33, ieee33_data):
    feeder, (_, test) = ieee33_data
    worst, net = _embedding_error(tree33, feeder, test, scenarios=4, points=5, seed=4)
    assert worst < 1e-9
    # the embedding without its linear term is not the model (what the test guards)
    assert np.max(np.abs(net.g)) > 1e-3


def test_vvo_fast_path_agrees_with_the_plain_milp(tree33, ieee33_data):
    feeder, (_, test) = ieee33_data
    fast = ng.vvo_problem(tree33, feeder)
    plain = ng.vvo_problem(tree33, feeder, incumbent=False, tighten_rounds=0)
    for i in range(3):
        p, q = np.asarray(test.p[i]), np.asarray(test.q[i])
        a, b = fast.solve(p, q), plain.solve(p, q)  # each verified against the model
        assert not a.fallback
        assert abs(a.objective - b.objective) < 1e-7 * (1 + b.objective)
        assert a.n_binary <= b.n_binary


def test_save_load_round_trip(tmp_path, tree33, ieee33_data):
    feeder, _ = ieee33_data
    ng.save_model(tmp_path / "tree.npz", tree33)
    back = ng.load_model(tmp_path / "tree.npz", feeder)
    assert isinstance(back, ng.TreeMLP)
    for a, b in zip(jax.tree_util.tree_leaves(tree33), jax.tree_util.tree_leaves(back)):
        assert np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(a, b)
    with pytest.raises(ValueError, match="feeder hash"):
        ng.load_model(tmp_path / "tree.npz", ng.cigre_mv())


def test_bad_inputs_name_the_argument(ieee33_data):
    feeder, (train, _) = ieee33_data
    key = jax.random.PRNGKey(0)
    fit = lambda **kw: ng.fit_tree_mlp(train, feeder, key=key, steps=1, **kw)  # noqa: E731
    with pytest.raises(ValueError, match="`partition` misses buses \\[31\\]"):
        fit(partition=[np.arange(31)])
    with pytest.raises(ValueError, match="`partition` repeats buses \\[3\\]"):
        fit(partition=[np.arange(4), np.arange(3, 32)])
    with pytest.raises(ValueError, match="`block_size` must be a positive integer"):
        fit(block_size=0)
    with pytest.raises(ValueError, match="`hidden` \\(units per block\\)"):
        fit(hidden=0)
    other = ng.make_dataset(ng.cigre_mv(), 50, seed=0)
    with pytest.raises(ValueError, match="`linear` was made for another feeder"):
        fit(linear=ng.fit_least_squares(other))
    with pytest.raises(ValueError, match="`feeder` has 32 buses but `train` has 14"):
        ng.fit_tree_mlp(other, feeder, key=key, steps=1)
    # a partition by hand, one block per lateral of the tree, is taken as given
    blocks = [np.arange(0, 17), np.arange(17, 32)]
    m = fit(partition=blocks, hidden=2)
    assert [b.tolist() for b in m.partition()] == [b.tolist() for b in blocks]


def test_multiphase_tree(ieee13):
    parent = ng.feeder_tree(ieee13)
    assert parent.size == ieee13.n_bus
    names = ieee13.port_names
    blocks = ng.tree_partition(parent, 8)
    assert np.array_equal(np.sort(np.concatenate(blocks)), np.arange(ieee13.n_bus))
    # a port's parent is a port of another bus, of the same phase where that bus has it
    phase = lambda k: names[k].split(".")[1:]  # noqa: E731
    bus = lambda k: names[k].split(".")[0]  # noqa: E731
    for k, p in enumerate(parent):
        if p >= 0:
            assert bus(p) != bus(k)
    same = sum(phase(p) == phase(k) for k, p in enumerate(parent) if p >= 0)
    assert same >= 0.8 * int(np.sum(parent >= 0))
    # the default blocks hold whole buses (a bus's phases together), at most 8 ports each
    # unless one bus has more
    parts = ng.feeder_partition(ieee13, 8)
    assert np.array_equal(np.sort(np.concatenate(parts)), np.arange(ieee13.n_bus))
    block_of = {int(k): i for i, b in enumerate(parts) for k in b}
    for k in range(ieee13.n_bus):
        for j in range(ieee13.n_bus):
            if bus(j) == bus(k):
                assert block_of[j] == block_of[k], (names[j], names[k])
    ports = {
        b: sum(bus(k) == b for k in range(ieee13.n_bus)) for b in map(bus, range(ieee13.n_bus))
    }
    for b in parts:
        assert b.size <= max(8, max(ports[bus(int(k))] for k in b))
    assert len(parts) > 1


def test_weighted_partition():
    # a path 0-1-2-3-4 with weights 3, 1, 1, 1, 3: blocks of weight at most 4
    parent = np.array([-1, 0, 1, 2, 3])
    blocks = ng.tree_partition(parent, 4, weights=np.array([3, 1, 1, 1, 3]))
    w = np.array([3, 1, 1, 1, 3])
    assert all(w[b].sum() <= 4 for b in blocks)
    assert np.array_equal(np.sort(np.concatenate(blocks)), np.arange(5))
    # unit weights are the default
    assert [b.tolist() for b in ng.tree_partition(parent, 2, weights=np.ones(5, int))] == [
        b.tolist() for b in ng.tree_partition(parent, 2)
    ]
    with pytest.raises(ValueError, match="`weights` must be 5 non-negative integers"):
        ng.tree_partition(parent, 4, weights=np.array([1, 1, -1, 1, 1]))


@pytest.mark.optimized
def test_beats_least_squares_where_the_dense_network_cannot():
    """Four copies of IEEE 33 on one slack: 128 buses with independent loads, so least
    squares spans 256 input directions, more than the dense network's 64 units. The dense
    network is worse than least squares there; the topology-aware one is better."""
    feeder = _copies(ng.ieee33(), 4)
    train, test = ng.make_dataset(feeder, 1500, seed=0).split(1200)
    ls = ng.fit_least_squares(train)
    key = jax.random.PRNGKey(0)
    dense = ng.fit_mlp(train, hidden=64, key=key, steps=400, batch_size=256)
    tree = ng.fit_tree_mlp(
        train, feeder, key=key, linear=ls, block_size=32, hidden=8, steps=500, learning_rate=3e-3
    )
    mse = {
        k: float(np.mean((np.asarray(m(test.p, test.q)) - np.asarray(test.v)) ** 2))
        for k, m in (("ls", ls), ("dense", dense), ("tree", tree))
    }
    # measured: the dense network 5.96x least squares' MSE, least squares 2.47x the
    # topology-aware network's
    assert mse["dense"] > 2 * mse["ls"] and mse["ls"] > 2 * mse["tree"], mse


@pytest.mark.optimized
def test_a_grid_with_one_bus():
    feeder = ng.radial_feeder([-1], [0.01], [0.02], [0.5], [0.2], der_buses=[0])
    train = ng.make_dataset(feeder, 300, seed=0)
    m = ng.fit_tree_mlp(train, feeder, key=jax.random.PRNGKey(0), hidden=4, steps=200)
    assert m.n_blocks == 1 and m.partition()[0].tolist() == [0]
    ls = ng.fit_least_squares(train)
    err = lambda f: float(np.mean((np.asarray(f(train.p, train.q)) - np.asarray(train.v)) ** 2))  # noqa: E731
    assert err(m) <= err(ls)
    sol = ng.solve_vvo(m, feeder, np.asarray(train.p[0]), np.asarray(train.q[0]))
    assert sol.status == "optimal"


# ---- the fit with fixed hinges ---------------------------------------------------------------


@pytest.fixture(scope="module")
def hinges33(ieee33_data):
    feeder, (train, _) = ieee33_data
    with optimized():
        return ng.fit_tree_hinges(train, feeder, knots=2, iterations=100)


def _sse(model, data):
    return float(np.sum((np.asarray(model(data.p, data.q)) - np.asarray(data.v)) ** 2))


def test_hinges_recover_an_exact_branch_linear_map():
    """Voltages made by a known LinDistFlow tree form `v = 1 + T (c + a P + b Q)`: the
    fitted linear part is that map, to the solver's precision (a closed form)."""
    feeder = ng.ieee33()
    parent = np.asarray(feeder.parent_static)
    t = _path_matrix(parent)
    rng = np.random.default_rng(0)
    a, b, c = -rng.uniform(0.01, 0.05, 32), -rng.uniform(0.01, 0.05, 32), rng.normal(0, 1e-3, 32)
    p = rng.uniform(0, 1, (400, 32)) * np.asarray(feeder.p_nom)
    q = rng.uniform(-1, 1, (400, 32)) * np.asarray(feeder.q_nom)
    v = 1.0 + (c + (p @ t) * a + (q @ t) * b) @ t.T  # P = T^T p per row: p @ T
    train = ng.Dataset(
        jnp.asarray(p), jnp.asarray(q), jnp.asarray(v), feeder.name, feeder.fingerprint(), 0, ()
    )
    m = ng.fit_tree_hinges(train, feeder, knots=1, iterations=200, tol=1e-12, ridge=0.0)
    w_true = np.concatenate([t @ np.diag(a) @ t.T, t @ np.diag(b) @ t.T], axis=1)
    assert np.max(np.abs(np.asarray(m.linear.W) - w_true)) < 1e-8 * np.max(np.abs(w_true))
    assert np.max(np.abs(np.asarray(m.linear.b) - (1.0 + t @ c))) < 1e-9
    x_new = rng.uniform(0, 1, (5, 32)) * np.asarray(feeder.p_nom)
    q_new = rng.uniform(-1, 1, (5, 32)) * np.asarray(feeder.q_nom)
    v_new = 1.0 + (c + (x_new @ t) * a + (q_new @ t) * b) @ t.T
    assert np.max(np.abs(np.asarray(m.linear(x_new, q_new)) - v_new)) < 1e-9


@pytest.mark.optimized
def test_hinges_output_layer_is_the_least_squares_solution(ieee33_data, hinges33):
    """The conjugate-gradient output weights against numpy's least squares on the explicit
    design matrix (a second solver): the same training error to 1e-6."""
    feeder, (train, _) = ieee33_data
    m = hinges33
    x = jnp.concatenate([train.p, train.q], axis=1)
    h = jax.nn.relu(m.pre_activations(m.scaled_flows(x)))  # (rows, blocks, hidden)
    k = m.w2.size
    basis = jnp.eye(k).reshape(k, *m.w2.shape)
    design = jax.vmap(lambda w: eqx.tree_at(lambda mm: mm.w2, m, w).corrections(h))(basis)
    design = np.asarray(design).reshape(k, -1).T  # (rows * N, k)
    r = (np.asarray(train.v) - np.asarray(m.linear(train.p, train.q))).reshape(-1)
    w, *_ = np.linalg.lstsq(design, r, rcond=None)
    best = float(np.sum((design @ w - r) ** 2))
    ours = _sse(m, train)
    assert ours <= best * (1 + 1e-6) and best < 0.8 * float(np.sum(r**2))


@pytest.mark.optimized
def test_hinges_never_worse_than_their_linear_part(ieee33_data, hinges33):
    feeder, (train, test) = ieee33_data
    assert _sse(hinges33, train) < _sse(hinges33.linear, train)
    ls = ng.fit_least_squares(train)
    on_ls = ng.fit_tree_hinges(train, feeder, knots=2, iterations=100, linear=ls)
    assert on_ls.linear is ls or np.array_equal(on_ls.linear.W, ls.W)
    assert _sse(on_ls, train) < _sse(ls, train) and _sse(on_ls, test) < _sse(ls, test)
    # the units: one block per bus, each unit on its own bus's flows only
    assert hinges33.n_blocks == 32 and hinges33.hidden == 8
    assert [b.tolist() for b in hinges33.partition()] == [[j] for j in range(32)]


def test_hinges_milp_embedding_and_files(tmp_path, ieee33_data, hinges33):
    feeder, (_, test) = ieee33_data
    worst, _ = _embedding_error(hinges33, feeder, test, scenarios=3, points=4, seed=5)
    assert worst < 1e-9
    sol = ng.solve_vvo(hinges33, feeder, np.asarray(test.p[0]), np.asarray(test.q[0]))
    assert sol.status == "optimal" and not sol.fallback
    ng.save_model(tmp_path / "h.npz", hinges33)
    back = ng.load_model(tmp_path / "h.npz", feeder)
    for a, b in zip(jax.tree_util.tree_leaves(hinges33), jax.tree_util.tree_leaves(back)):
        assert np.array_equal(a, b)


def test_hinges_bad_inputs_name_the_argument(ieee33_data):
    feeder, (train, _) = ieee33_data
    with pytest.raises(ValueError, match="`knots` \\(kinks per direction\\)"):
        ng.fit_tree_hinges(train, feeder, knots=0)
    with pytest.raises(ValueError, match="`iterations` must be a positive integer"):
        ng.fit_tree_hinges(train, feeder, iterations=0)
    other = ng.make_dataset(ng.cigre_mv(), 50, seed=0)
    with pytest.raises(ValueError, match="`linear` was made for another feeder"):
        ng.fit_tree_hinges(train, feeder, linear=ng.fit_least_squares(other))
