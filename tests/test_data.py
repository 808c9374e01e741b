import numpy as np
import pytest

import neogrid_jax as ng
from neogrid_jax import internal


@pytest.fixture(scope="module")
def feeder():
    return ng.ieee33()


def test_same_seed_same_bytes(feeder):
    a = ng.make_dataset(feeder, 64, seed=3)
    b = ng.make_dataset(feeder, 64, seed=3)
    c = ng.make_dataset(feeder, 64, seed=4)
    for x, y in ((a.p, b.p), (a.q, b.q), (a.v, b.v)):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    assert not np.array_equal(np.asarray(a.p), np.asarray(c.p))


def test_recipe_ranges(feeder):
    d1 = ng.make_dataset(feeder, 500, seed=0)
    d2 = ng.make_dataset(feeder, 500, seed=0, q_perturbation=None)
    ratio = np.asarray(d2.p) / np.asarray(feeder.p_nom)
    assert ratio.min() >= 0.9 and ratio.max() <= 1.1
    dq = np.asarray(d1.q) - np.asarray(feeder.q_nom)
    qn = 0.1 * float(feeder.q_nom.max())
    assert dq.min() >= -0.8 - qn and dq.max() <= 0.2 + qn
    assert dq.min() < -0.7  # the perturbation is really there


def test_save_load_round_trip(feeder, tmp_path):
    d = ng.make_dataset(feeder, 20, seed=1)
    d.save(tmp_path / "d.npz")
    e = ng.load_dataset(tmp_path / "d.npz", feeder)
    assert np.array_equal(np.asarray(d.v), np.asarray(e.v)) and e.recipe == d.recipe
    assert e.seed == 1 and e.feeder_hash == feeder.fingerprint()


def test_wrong_feeder_rejected(feeder, tmp_path):
    d = ng.make_dataset(feeder, 5, seed=1)
    d.save(tmp_path / "d.npz")
    with pytest.raises(ValueError, match="made for feeder"):
        ng.load_dataset(tmp_path / "d.npz", ng.ieee33(q_max=0.3))


def test_truncated_and_corrupted_files(feeder, tmp_path):
    d = ng.make_dataset(feeder, 5, seed=1)
    path = tmp_path / "d.npz"
    d.save(path)
    raw = path.read_bytes()
    (tmp_path / "t.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated or corrupted"):
        ng.load_dataset(tmp_path / "t.npz")
    # same metadata, different array contents -> digest mismatch
    import json

    meta = json.loads(str(np.load(path)["__meta__"]))
    np.savez(
        tmp_path / "c.npz",
        __meta__=np.array(json.dumps(meta)),
        p=np.asarray(d.p) + 1,
        q=np.asarray(d.q),
        v=np.asarray(d.v),
    )
    with pytest.raises(ValueError, match="corrupted"):
        ng.load_dataset(tmp_path / "c.npz")
    with pytest.raises(FileNotFoundError):
        ng.load_dataset(tmp_path / "missing.npz")


def test_split(feeder):
    d = ng.make_dataset(feeder, 10, seed=0)
    tr, te = d.split(0.8)
    assert len(tr) == 8 and len(te) == 2
    assert np.array_equal(np.asarray(te.p), np.asarray(d.p[8:]))
    with pytest.raises(ValueError, match="non-empty"):
        d.split(10)


def test_bad_arguments(feeder):
    with pytest.raises(ValueError, match="n_samples"):
        ng.make_dataset(feeder, 0)
    heavy = ng.radial_feeder([-1, 0], [0.05, 0.05], [0.05, 0.05], [20.0, 20.0], [5.0, 5.0])
    with pytest.raises(ValueError, match="did not converge"):
        ng.make_dataset(heavy, 3, q_perturbation=None)
    with pytest.raises(ValueError, match="q_perturbation"):
        ng.make_dataset(feeder, 3, q_perturbation=(0.2, -0.8))


def test_q_scale_errors_and_effect():
    feeder = ng.ieee33()
    n = feeder.n_bus
    for bad in (np.ones(n - 1), -np.ones(n), np.full(n, np.nan)):
        with pytest.raises(ValueError, match="q_scale"):
            internal.sample_loads(feeder, 2, seed=0, q_scale=bad)
    with pytest.raises(ValueError, match="q_scale"):  # checked even without a perturbation
        internal.sample_loads(feeder, 2, seed=0, q_perturbation=None, q_scale=np.ones(3))
    _, q1 = internal.sample_loads(feeder, 4, seed=0)
    _, q0 = internal.sample_loads(feeder, 4, seed=0, q_scale=np.zeros(n))
    _, q2 = internal.sample_loads(feeder, 4, seed=0, q_scale=np.full(n, 2.0))
    np.testing.assert_allclose(q2 - q0, 2 * (q1 - q0))  # the perturbation scales linearly


def test_der_load_scale_and_var_ratio_errors():
    with pytest.raises(ValueError, match="feeder"):
        ng.der_load_scale("ieee33")
    with pytest.raises(ValueError, match="var_per_load"):
        ng.cigre_mv(var_per_load="large")
