"""The per-port pipeline on multiphase feeders: datasets, the linear model, VVO, the closed
loop, training and evaluation, on IEEE 13 (ports = nodes to ground) and IEEE 37 (a delta
feeder: every port and DER line to line), each against an independent reference (OpenDSS,
the power flow run at the DERs' own injections, or the documented recipe redone here).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import opendss_ports

import neogrid_jax as ng


def _recipe(feeder, n, seed, load_spread=0.5, pv_ratio=1.0, random_vars=True):
    """`multiphase_dataset`'s recipe, written out from its docstring: each load branch
    draws from the port across its two nodes if there is one, else from its first node's
    port to ground."""
    ports = {}
    for k, (a, b) in enumerate(zip(np.asarray(feeder.port_a), np.asarray(feeder.port_b))):
        ports[(int(a), int(b))] = ports[(int(b), int(a))] = k
    s0 = np.zeros(feeder.n_port, complex)
    for a, b, s in zip(
        np.asarray(feeder.load_a), np.asarray(feeder.load_b), np.asarray(feeder.load_s)
    ):
        s0[ports.get((int(a), int(b)), ports.get((int(a), -1)))] += s / 1e6
    rng = np.random.default_rng(seed)
    p = s0.real * rng.uniform(-load_spread, load_spread, (n, feeder.n_port))
    q = s0.imag * rng.uniform(-load_spread, load_spread, (n, feeder.n_port))
    der = np.asarray(feeder.der_port)
    p[:, der] -= rng.uniform(0.0, pv_ratio, (n, der.size)) * np.abs(s0[der])
    if random_vars:
        q[:, der] -= rng.uniform(np.asarray(feeder.q_min), np.asarray(feeder.q_max), (n, der.size))
    return p, q, s0


def _net_as_opendss_injections(feeder, p, q, der_q=None):
    """One scenario's per-port net loads (and DER vars) as OpenDSS single-phase
    injections at the port and DER sites (`opendss_voltages`' `der` argument)."""
    names = list(feeder.port_names)
    inj_p, inj_q = -np.asarray(p), -np.asarray(q)
    if der_q is not None:
        names += list(feeder.der_names)
        inj_p = np.concatenate([inj_p, np.zeros(feeder.n_der)])
        inj_q = np.concatenate([inj_q, np.asarray(der_q)])
    keep = (inj_p != 0) | (inj_q != 0)
    return dict(der=[n for n, k in zip(names, keep) if k], der_p=inj_p[keep], der_q=inj_q[keep])


@pytest.mark.parametrize("name", ["ieee13", "ieee37"])
def test_dataset_follows_its_recipe_with_exact_voltages(name):
    feeder = getattr(ng, name)()
    data = ng.multiphase_dataset(feeder, 6, seed=11)
    p, q, s0 = _recipe(feeder, 6, 11)
    np.testing.assert_array_equal(np.asarray(data.p), p)
    np.testing.assert_array_equal(np.asarray(data.q), q)
    assert dict(data.recipe)["load_spread"] == 0.5 and data.feeder_hash == feeder.fingerprint()
    # every load branch counted once; the spread and the PV really move the ports
    np.testing.assert_allclose(s0.sum(), np.asarray(feeder.load_s).sum() / 1e6, rtol=1e-12)
    assert np.max(np.abs(p)) > 0.1 * np.max(np.abs(s0.real))
    off = ng.multiphase_dataset(feeder, 6, seed=11, random_vars=False)
    assert not np.allclose(np.asarray(off.q), q)
    # voltages: OpenDSS's, with the net loads as single-phase loads at the ports
    for row in (0, 5):
        ref = opendss_ports(
            ng.circuit_path(name), feeder, **_net_as_opendss_injections(feeder, p[row], q[row])
        )
        np.testing.assert_allclose(
            np.asarray(data.v[row]), np.abs(ref) / feeder.port_base, rtol=1e-8
        )


@pytest.mark.parametrize("name", ["ieee13", "ieee37"])
def test_closed_loop_is_the_power_flow_at_its_own_vars(name):
    # The defect of old on IEEE 37: the loop added line-to-line vars as node-to-ground
    # loads (2.4e-2 p.u. away from the power flow at the loop's own vars). Now the two
    # agree, node to ground or line to line, and OpenDSS with the same vars agrees too.
    ieee37 = getattr(ng, name)()
    data = ng.multiphase_dataset(ieee37, 3, seed=2)
    rule = ng.ieee1547_default(ieee37)
    sol = ng.closed_loop("ac", ieee37, rule, data.p, data.q)
    assert bool(jnp.all(sol.converged)) and float(jnp.max(jnp.abs(sol.q_g))) > 1e-3
    np.testing.assert_allclose(
        np.asarray(sol.q_g), np.asarray(rule(sol.v[:, ieee37.der_port])), atol=1e-14
    )
    check = ng.power_flow_3ph(ieee37, None, jnp.zeros_like(sol.q_g), sol.q_g, data.p, data.q)
    np.testing.assert_allclose(np.asarray(check.v), np.asarray(sol.v), atol=1e-9)
    ref = opendss_ports(
        ng.circuit_path(name),
        ieee37,
        **_net_as_opendss_injections(ieee37, data.p[0], data.q[0], sol.q_g[0]),
    )
    np.testing.assert_allclose(np.asarray(sol.v[0]), np.abs(ref) / ieee37.port_base, atol=1e-9)
    # the surrogate loop on the same ports: the linear model's own equilibrium
    lin = ng.MultiphaseLinear(ieee37)
    eq = ng.closed_loop(lin, ieee37, rule, data.p, data.q)
    der = ieee37.der_port
    np.testing.assert_allclose(
        np.asarray(lin(data.p, data.q.at[:, der].add(-eq.q_g))), np.asarray(eq.v), atol=1e-10
    )


def test_line_to_line_vvo_setpoints_are_evaluated_at_their_sites(ieee37):
    # VVO on the linear model (an LP): verified against the model, within the limits, and
    # its exact voltages in Table 2 are the power flow with the setpoints injected at the
    # DERs' own line-to-line sites.
    data = ng.multiphase_dataset(ieee37, 2, seed=5, random_vars=False)
    lin = ng.MultiphaseLinear(ieee37)
    table, details = ng.evaluate_vvo(ieee37, {"lin": lin}, data.p, data.q, reference=False)
    q_g = details["lin"]["q_g"]
    assert np.all(q_g <= np.asarray(ieee37.q_max) + 1e-9)
    assert np.all(q_g >= np.asarray(ieee37.q_min) - 1e-9)
    assert float(np.max(np.abs(q_g))) > 1e-3  # the DERs act
    direct = ng.power_flow_3ph(ieee37, None, np.zeros_like(q_g), q_g, data.p, data.q)
    np.testing.assert_allclose(details["lin"]["v"], np.asarray(direct.v), atol=1e-10)
    mean = table.column("mean |v-1| (%)")
    assert mean["lin"] < mean["No correction"]


def test_line_to_line_training_and_evaluation(ieee37):
    # The DEQ gradient on the exact loop at line-to-line ports against finite differences,
    # a short training run that lowers the loss, and Table 3's voltages equal the loop's.
    import equinox as eqx

    data = ng.multiphase_dataset(ieee37, 4, seed=6, random_vars=False)
    base = ng.ieee1547_default(ieee37)
    rule = ng.VoltVarRule(base.v_ref + 0.01, base.delta + 0.005, base.sigma, 0.8 * base.q_bar)
    loss = jax.jit(lambda r: ng.vvc_loss("ac", ieee37, r, data.p, data.q))
    g = jax.grad(loss)(rule)
    checked = 0
    for field in ("v_ref", "q_bar"):
        for i in (0, 2):
            arr = getattr(rule, field)
            h = 1e-6
            plus = eqx.tree_at(lambda r, f=field: getattr(r, f), rule, arr.at[i].add(h))
            minus = eqx.tree_at(lambda r, f=field: getattr(r, f), rule, arr.at[i].add(-h))
            fd = (float(loss(plus)) - float(loss(minus))) / (2 * h)
            got = float(getattr(g, field)[i])
            assert abs(got - fd) <= 1e-5 * max(abs(fd), 1e-4), (field, i, got, fd)
            checked += abs(fd) > 1e-4
    assert checked >= 2  # the derivatives checked are not all zero
    lin = ng.MultiphaseLinear(ieee37)
    trained, hist = ng.train_vvc(
        lin, ieee37, data, epochs=3, batch_size=4, key=jax.random.PRNGKey(0), progress=False
    )
    assert hist["loss"][-1] < hist["loss"][0]
    assert not any(ng.check_rule(trained, ieee37).values())
    table, volts = ng.evaluate_vvc(ieee37, {"default": base, "trained": trained}, data)
    loop = ng.closed_loop("ac", ieee37, trained, data.p, data.q)
    np.testing.assert_array_equal(volts["trained"], np.asarray(loop.v))
    none = ng.power_flow_3ph(ieee37, net_p=data.p, net_q=data.q)
    np.testing.assert_array_equal(volts["No correction"], np.asarray(none.v))


def test_vvo_on_a_multiphase_feeder_in_worker_processes(ieee13):
    # The linear model's VVO is an LP; worker processes rebuild the multiphase feeder from
    # its fields (ports included) and give the same verified answers.
    data = ng.multiphase_dataset(ieee13, 2, seed=5)
    linear = ng.MultiphaseLinear(ieee13)
    serial = ng.solve_vvo_batch(linear, ieee13, data.p, data.q, workers=1)
    parallel = ng.solve_vvo_batch(linear, ieee13, data.p, data.q, workers=2)
    for a, b in zip(serial, parallel):
        assert a.status == b.status == "optimal"
        np.testing.assert_allclose(np.asarray(a.q_g), np.asarray(b.q_g), atol=1e-9)
        assert np.all(np.asarray(a.q_g) <= np.asarray(ieee13.q_max) + 1e-9)
        assert np.all(np.asarray(a.q_g) >= np.asarray(ieee13.q_min) - 1e-9)
