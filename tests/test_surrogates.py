import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import jax_compile_log

import neogrid_jax as ng
from neogrid_jax._surrogates import _lstsq


def _dataset(p, q, v, name="toy"):
    return ng.Dataset(jnp.asarray(p), jnp.asarray(q), jnp.asarray(v), name, "h", 0, ())


def test_lindistflow_three_bus_by_hand():
    # slack -(z0)- 0 -(z1)- 1 ; 0 -(z2)- 2 ; base 1 MVA
    f = ng.radial_feeder([-1, 0, 0], [0.01, 0.02, 0.03], [0.02, 0.01, 0.04], [0, 0, 0], [0, 0, 0])
    m = ng.LinDistFlow(f)
    p = jnp.array([0.1, 0.2, 0.3])
    q = jnp.array([0.05, -0.1, 0.2])
    # v_i = 1 - sum_j R_ij p_j - X_ij q_j with R, X the common-path sums
    v0 = 1 - 0.01 * 0.6 - 0.02 * 0.15
    v1 = v0 - 0.02 * 0.2 - 0.01 * (-0.1)
    v2 = v0 - 0.03 * 0.3 - 0.04 * 0.2
    assert np.allclose(np.asarray(m(p, q)), [v0, v1, v2], atol=1e-15)
    assert m(jnp.stack([p, p]), jnp.stack([q, q])).shape == (2, 3)


def test_least_squares_recovers_affine_map():
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(200, 4)), rng.normal(size=(200, 4))
    w = rng.normal(size=(4, 8))
    b = rng.normal(size=4)
    v = np.concatenate([p, q], 1) @ w.T + b
    ls = ng.fit_least_squares(_dataset(p, q, v))
    assert np.allclose(np.asarray(ls.W), w, atol=1e-10)
    assert np.allclose(np.asarray(ls.b), b, atol=1e-10)


def test_least_squares_with_fewer_samples_than_inputs():
    """A grid of thousands of buses has more inputs (2N) than samples; its loads lie in a
    low-dimensional subspace (a year's few profile types). The minimum-norm fit is then
    exact there: on held-out points of the same subspace it recovers the affine map."""
    rng = np.random.default_rng(2)
    basis = rng.normal(size=(6, 40))  # 20 buses, inputs [p; q] in a 6-dimensional subspace
    w = rng.normal(size=(20, 40))
    b = rng.normal(size=20)

    def points(k):
        x = rng.normal(size=(k, 6)) @ basis
        return x[:, :20], x[:, 20:], x @ w.T + b

    train = _dataset(*points(15))  # 15 samples < 41 unknowns per output
    before = np.array(train.p), np.array(train.q)
    ls = ng.fit_least_squares(train)
    p, q, v = points(100)
    assert np.max(np.abs(np.asarray(ls(jnp.asarray(p), jnp.asarray(q))) - v)) < 1e-8
    # the fit scales its own copy of the design in place, never the caller's data, and
    # gives the scaled minimum-norm solution of numpy to the bit
    np.testing.assert_array_equal(train.p, before[0])
    np.testing.assert_array_equal(train.q, before[1])
    a = np.concatenate([*before, np.ones((15, 1))], axis=1)
    scale = np.where(np.ptp(a, 0) > 0, np.ptp(a, 0), np.maximum(np.abs(a).max(0), 1.0))
    y = np.asarray(train.v)
    ref = np.linalg.lstsq(a / scale, y, rcond=1e-10)[0] / scale[:, None]
    np.testing.assert_array_equal(np.asarray(ls.W), ref[:-1].T)
    kept = a.copy()
    np.testing.assert_array_equal(_lstsq(a, y), ref)
    np.testing.assert_array_equal(a, kept)  # not overwritten unless asked


@pytest.fixture(scope="module")
def smooth_data():
    rng = np.random.default_rng(1)
    p, q = rng.uniform(-1, 1, size=(3000, 3)), rng.uniform(-1, 1, size=(3000, 3))
    v = np.stack([np.sin(p[:, 0]) + q[:, 1] ** 2, p[:, 1] * q[:, 2], np.abs(p[:, 2])], 1)
    return _dataset(p, q, v)


def test_mlp_fits_a_small_smooth_map(smooth_data):
    tr, te = smooth_data.split(0.8)
    nn = ng.fit_mlp(tr, hidden=32, key=jax.random.PRNGKey(0), steps=4000, progress=False)
    mse = float(jnp.mean((nn(te.p, te.q) - te.v) ** 2))
    ls = ng.fit_least_squares(tr)
    mse_ls = float(jnp.mean((ls(te.p, te.q) - te.v) ** 2))
    assert mse < 0.05 * mse_ls and mse < 2e-3
    # the same call again: the same model, from the same compiled chunk (nothing traced)
    with jax_compile_log() as messages:
        again = ng.fit_mlp(tr, hidden=32, key=jax.random.PRNGKey(0), steps=4000, progress=False)
    assert all(np.array_equal(a, b) for a, b in zip(nn.weights, again.weights))
    assert not [m for m in messages if "chunk" in m], messages


def test_affine_relu_equivalence(smooth_data):
    nn = ng.fit_mlp(smooth_data, hidden=16, key=jax.random.PRNGKey(1), steps=200, progress=False)
    w1, b1, w2, b2 = nn.affine_relu()
    x = jnp.concatenate([smooth_data.p, smooth_data.q], -1)
    direct = jax.nn.relu(x @ w1.T + b1) @ w2.T + b2
    assert float(jnp.max(jnp.abs(direct - nn(smooth_data.p, smooth_data.q)))) <= 1e-12
    deep = ng.fit_mlp(
        smooth_data, hidden=(8, 8), key=jax.random.PRNGKey(1), steps=10, progress=False
    )
    with pytest.raises(ValueError, match="one hidden layer"):
        deep.affine_relu()


def test_models_are_jittable_vmappable_differentiable(smooth_data):
    nn = ng.fit_mlp(smooth_data, hidden=8, key=jax.random.PRNGKey(2), steps=10, progress=False)
    ls = ng.fit_least_squares(smooth_data)
    for m in (nn, ls):
        p, q = smooth_data.p[:5], smooth_data.q[:5]
        a = eqx.filter_jit(lambda m, p, q: m(p, q))(m, p, q)
        b = jax.vmap(m)(p, q)
        assert np.allclose(np.asarray(a), np.asarray(b))
        g = jax.grad(lambda q, m=m, p=p: jnp.sum(m(p[0], q)))(q[0])
        assert g.shape == (3,)


@pytest.mark.parametrize("kind", ["lin", "ls", "mlp"])
def test_save_load_round_trip_bit_exact(kind, smooth_data, tmp_path):
    if kind == "lin":
        m = ng.LinDistFlow(ng.radial_feeder([-1, 0, 1], [0.1] * 3, [0.1] * 3, [0] * 3, [0] * 3))
    elif kind == "ls":
        m = ng.fit_least_squares(smooth_data)
    else:
        m = ng.fit_mlp(
            smooth_data, hidden=(8, 4), key=jax.random.PRNGKey(0), steps=10, progress=False
        )
    ng.save_model(tmp_path / "m.npz", m)
    back = ng.load_model(tmp_path / "m.npz")
    assert type(back) is type(m)
    for a, b in zip(jax.tree.leaves(m), jax.tree.leaves(back)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_load_model_errors(smooth_data, tmp_path):
    m = ng.fit_least_squares(smooth_data)
    path = tmp_path / "m.npz"
    ng.save_model(path, m)
    raw = path.read_bytes()
    (tmp_path / "t.npz").write_bytes(raw[:100])
    with pytest.raises(ValueError, match="truncated or corrupted"):
        ng.load_model(tmp_path / "t.npz")
    with pytest.raises(ValueError, match="feeder"):
        ng.load_model(path, ng.ieee33())
    # a valid .npz with altered data and the old metadata: the digest catches it
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["leaves"] = arrays["leaves"].copy()
    arrays["leaves"][-8:] ^= 1
    np.savez(tmp_path / "c.npz", **arrays)
    with pytest.raises(ValueError, match="digest"):
        ng.load_model(tmp_path / "c.npz")
    with pytest.raises(ValueError, match="save"):
        ng.save_model(tmp_path / "x.npz", object())


def test_bad_inputs(smooth_data):
    nn = ng.fit_least_squares(smooth_data)
    with pytest.raises(ValueError, match="shape"):
        nn(jnp.zeros(4), jnp.zeros(4))
    bad = _dataset(np.full((50, 3), np.nan), np.zeros((50, 3)), np.zeros((50, 3)))
    with pytest.raises(ValueError, match="NaN"):
        ng.fit_least_squares(bad)
    with pytest.raises(ValueError, match="NaN"):
        ng.fit_mlp(bad, key=jax.random.PRNGKey(0), steps=1, progress=False)
    empty = smooth_data.subset(slice(0, 0))
    with pytest.raises(ValueError, match="empty"):
        ng.fit_mlp(empty, key=jax.random.PRNGKey(0), steps=1, progress=False)
    with pytest.raises(ValueError, match="empty"):
        ng.surrogate_table({"ls": nn}, empty)


def test_surrogate_table_on_ieee33():
    f = ng.ieee33()
    d = ng.make_dataset(f, 1200, seed=0)
    tr, te = d.split(1000)
    table = ng.surrogate_table(
        {"LinDistFlow": ng.LinDistFlow(f), "LS": ng.fit_least_squares(tr)}, te
    )
    rows = dict(table.rows)
    assert rows["LS"][0] < rows["LinDistFlow"][0] < 1e-3
    assert "| LS |" in table.markdown()


def test_top_svd_matches_the_full_svd():
    """The NN's least-squares start on a grid of thousands of buses takes its top
    directions from a randomised range finder instead of a full SVD: the same triplets."""
    from neogrid_jax._surrogates import _top_svd

    rng = np.random.default_rng(1)
    spectrum = np.diag(np.logspace(0, -3, 30))
    a = rng.standard_normal((300, 30)) @ spectrum @ rng.standard_normal((30, 500))
    a += 1e-6 * rng.standard_normal(a.shape)
    u, s, vt = _top_svd(a, 16)
    uf, sf, vtf = np.linalg.svd(a, full_matrices=False)
    assert np.max(np.abs(s - sf[:16])) <= 1e-12 * sf[0]
    # the same directions up to sign, and the same rank-16 part
    assert np.max(np.abs(np.abs(np.sum(vt * vtf[:16], axis=1)) - 1)) <= 1e-10
    assert np.max(np.abs((u * s) @ vt - (uf[:, :16] * sf[:16]) @ vtf[:16])) <= 1e-10


def test_der_response_is_the_model_at_the_der_buses(smooth_data):
    """Each surrogate's closed-loop map on the DER buses (what `closed_loop` iterates)
    against the full model at those buses, for the affine, ReLU and generic forms."""
    from neogrid_jax._surrogates import der_response

    feeder = ng.ieee33()
    rng = np.random.default_rng(3)
    n = feeder.n_bus
    der = feeder.der_buses
    data = _dataset(
        rng.uniform(-0.1, 0.1, (200, n)),
        rng.uniform(-0.1, 0.1, (200, n)),
        rng.uniform(0.95, 1.05, (200, n)),
    )
    models = {
        "lindistflow": ng.LinDistFlow(feeder),
        "least squares": ng.fit_least_squares(data),
        "mlp": ng.fit_mlp(data, hidden=16, key=jax.random.PRNGKey(0), steps=20, progress=False),
        "deep mlp": ng.fit_mlp(
            data, hidden=(8, 6), key=jax.random.PRNGKey(0), steps=20, progress=False
        ),
    }
    models["a plain callable"] = lambda p, q: models["mlp"](p, q) ** 2
    p, q = jnp.asarray(data.p[0]), jnp.asarray(data.q[0])
    dq = jnp.asarray(rng.uniform(-0.5, 0.5, der.shape[0]))
    for name, m in models.items():
        prepare, step = der_response(m, der)
        got = step(prepare(p, q), dq)
        want = m(p, q.at[der].add(dq))[der]
        assert float(jnp.max(jnp.abs(got - want))) <= 1e-12, name


def test_row_space_least_squares_is_numpys_minimum_norm_solution(monkeypatch):
    """The least-squares fit through a low-rank design's row space (what a whole grid's
    year gives: few profile shapes, thousands of columns) against numpy's SVD-based
    minimum-norm `lstsq`, to 1e-10; a design of full rank is left to numpy."""
    from neogrid_jax import _surrogates

    rng = np.random.default_rng(5)
    m, n, r = 900, 700, 60
    a = rng.standard_normal((m, r)) @ rng.standard_normal((r, n)) * np.exp(rng.uniform(-3, 3, n))
    a[:, :40] = 0.0  # buses without loads
    a = np.concatenate([a, np.ones((m, 1))], axis=1)
    y = rng.standard_normal((m, 5))
    ref = np.linalg.lstsq(a, y, rcond=None)[0]
    got = _surrogates._row_space_lstsq(a, y)
    assert np.max(np.abs(got - ref)) <= 1e-10 * np.max(np.abs(ref))
    assert _surrogates._row_space_lstsq(rng.standard_normal((m, n)), y) is None
    # through fit_least_squares, with the size threshold lowered
    data = _dataset(a[:, : n // 2], a[:, n // 2 : n], a[:, :n] @ rng.standard_normal((n, n // 2)))
    plain = ng.fit_least_squares(data)
    monkeypatch.setattr(_surrogates, "ROW_SPACE_MIN_COLS", 10)
    lowrank = ng.fit_least_squares(data)
    assert float(jnp.max(jnp.abs(lowrank.W - plain.W))) <= 1e-10 * float(jnp.max(jnp.abs(plain.W)))
    assert float(jnp.max(jnp.abs(lowrank.b - plain.b))) <= 1e-10 * (
        1 + float(jnp.max(jnp.abs(plain.b)))
    )
