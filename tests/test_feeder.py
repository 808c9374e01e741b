import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pytest
from helpers import quiet_pandapower_network

import neogrid_jax as ng
from neogrid_jax import internal


def test_ieee33_defaults():
    f = ng.ieee33()
    assert f.n_bus == 32 and f.n_der == 32
    assert np.isclose(float(np.sum(f.p_nom)), 3.715) and np.isclose(float(np.sum(f.q_nom)), 2.3)
    assert np.allclose(f.q_min, -0.1) and np.allclose(f.q_max, 0.6) and np.allclose(f.q_hat, 0.6)
    alt = ng.ieee33(der_buses="paper8")
    assert np.asarray(alt.der_buses).tolist() == [3, 7, 11, 15, 17, 21, 24, 31]


@pytest.mark.parametrize("name", ["ieee33", "cigre-mv", "cigre-lv"])
def test_packaged_networks_are_pandapowers_own(name, tmp_path):
    """The feeder data that ships with the package (read without importing pandapower) is
    pandapower's own network, imported from its constructor now, to the bit; and
    `write_packaged_networks` writes those files."""
    pdp = internal.packaged
    stored, live = pdp._packaged_network(name), pdp.pandapower_packaged(name)
    assert stored.bus_map == live.bus_map
    assert stored.fields.keys() == live.fields.keys()
    for key, value in live.fields.items():
        if isinstance(value, np.ndarray):
            assert stored.fields[key].dtype == value.dtype, key
            np.testing.assert_array_equal(stored.fields[key], value, err_msg=key)
        else:
            assert stored.fields[key] == (tuple(value) if key == "bus_names" else value), key
    paths = pdp.write_packaged_networks(tmp_path)
    for path in paths:
        (meta, arrays), (meta0, arrays0) = (
            internal.read_npz(f, "network") for f in (path, pdp.PACKAGED_NETWORKS / path.name)
        )
        del meta["source"], meta0["source"]  # the pandapower releases that wrote them
        assert meta == meta0 and arrays.keys() == arrays0.keys()
        for key in arrays:
            np.testing.assert_array_equal(arrays[key], arrays0[key], err_msg=key)


def test_lindistflow_sensitivities_three_bus():
    # slack - 0 - 1, and 2 hanging from 0
    f = ng.radial_feeder(
        [-1, 0, 0], [0.1, 0.2, 0.3], [0.01, 0.02, 0.03], [0, 0, 0], [0, 0, 0], base_mva=2.0
    )
    expected_r = np.array([[0.1, 0.1, 0.1], [0.1, 0.3, 0.1], [0.1, 0.1, 0.4]]) / 2.0
    assert np.allclose(np.asarray(f.R), expected_r)
    assert np.allclose(np.asarray(f.X), expected_r / 10)


def test_meshed_network_rejected():
    net = quiet_pandapower_network(pn.case33bw)
    net.line.loc[net.line.index[-1], "in_service"] = True
    with pytest.raises(ValueError, match="meshed"):
        ng.from_pandapower(net)


def test_two_slacks_rejected():
    net = quiet_pandapower_network(pn.case33bw)
    pp.create_ext_grid(net, 10)
    with pytest.raises(ValueError, match="slack"):
        ng.from_pandapower(net)


def test_disconnected_bus_rejected():
    net = quiet_pandapower_network(pn.case33bw)
    b = pp.create_bus(net, vn_kv=12.66)
    pp.create_load(net, b, p_mw=0.1)
    with pytest.raises(ValueError, match="not connected"):
        ng.from_pandapower(net)


def test_unknown_der_rejected():
    with pytest.raises(ValueError, match="der_buses"):
        ng.ieee33(der_buses=[0])  # the slack
    with pytest.raises(ValueError, match="der_buses"):
        ng.ieee33(der_buses=[99])


def test_inverted_limits_rejected():
    with pytest.raises(ValueError, match="Inverted"):
        ng.ieee33(q_min=0.5, q_max=0.1)
    with pytest.raises(ValueError, match="finite"):
        ng.ieee33(q_max=np.inf)


@pytest.mark.parametrize("value", [-0.1, np.nan, np.inf])
def test_bad_impedance_rejected(value):
    net = quiet_pandapower_network(pn.case33bw)
    net.line.loc[3, "r_ohm_per_km"] = value
    with pytest.raises(ValueError, match="impedance|finite"):
        ng.from_pandapower(net)
    with pytest.raises(ValueError, match="impedance"):
        ng.radial_feeder([-1, 0], [0.1, value], [0.1, 0.1], [0, 0], [0, 0])


def test_radial_feeder_rejects_cycles():
    with pytest.raises(ValueError):
        ng.radial_feeder([1, 0], [0.1, 0.1], [0.1, 0.1], [0, 0], [0, 0])


def test_fingerprint_changes_with_data():
    a, b = ng.ieee33(), ng.ieee33(q_max=0.5)
    assert a.fingerprint() == ng.ieee33().fingerprint() != b.fingerprint()


def test_load_scaled_feeders():
    base = ng.ieee33()
    s33 = np.abs(np.asarray(base.p_nom) + 1j * np.asarray(base.q_nom))
    assert np.isclose(s33.mean(), internal.IEEE33_MEAN_BUS_MVA, rtol=1e-12)
    for name, n_bus, n_der in (("cigre-mv", 14, 11), ("cigre-lv", 40, 13)):
        f = ng.feeder_by_name(name)
        assert (f.n_bus, f.n_der) == (n_bus, n_der)
        d = np.asarray(f.der_buses)
        s = np.abs(np.asarray(f.p_nom) + 1j * np.asarray(f.q_nom))[d]
        np.testing.assert_allclose(np.asarray(f.q_hat), internal.VAR_PER_LOAD_MVA * s)
        np.testing.assert_allclose(np.asarray(f.q_max), np.asarray(f.q_hat))
        np.testing.assert_allclose(np.asarray(f.q_min), -np.asarray(f.q_hat) / 6)
        scale = ng.der_load_scale(f)
        assert np.all(scale[np.setdiff1d(np.arange(n_bus), d)] == 0)
        np.testing.assert_allclose(scale[d], s / internal.IEEE33_MEAN_BUS_MVA)
    with pytest.raises(ValueError, match="known feeders"):
        ng.feeder_by_name("ieee8500")


def test_load_scaled_limits_rejects_unloaded_der_bus():
    net = quiet_pandapower_network(pn.create_cigre_network_mv, with_der=False)
    with pytest.raises(ValueError, match="carry no load"):
        ng.load_scaled_limits(net, [2, 3], name="x")  # bus 2 has no load
    with pytest.raises(ValueError, match="var_per_load"):
        ng.load_scaled_limits(net, [3], var_per_load=0.0, name="x")


def test_stability_row_sums_match_dense():
    from neogrid_jax.internal import stability_row_sums

    for f in (ng.ieee33(), ng.ieee33(der_buses="paper8"), ng.cigre_lv()):
        d = np.asarray(f.der_buses)
        dense = np.abs(np.asarray(f.X)[d][:, d]).sum(axis=1)
        np.testing.assert_allclose(np.asarray(stability_row_sums(f)), dense, rtol=1e-12)


def test_der_x_is_the_dense_models_der_block():
    """`der_x` (the DER rows of the path matrix) against the (N, N) LinDistFlow `X`, with
    the DERs in the feeder's order (not sorted), and the spectral radius it gives."""
    from neogrid_jax.internal import der_x

    for f in (ng.ieee33(), ng.ieee33(der_buses=[20, 3, 31, 7]), ng.cigre_lv()):
        d = np.asarray(f.der_buses)
        dense = np.asarray(ng.LinDistFlow(f).X)[d][:, d]
        np.testing.assert_array_equal(np.asarray(der_x(f)), dense)
        rule = ng.ieee1547_default(f)
        rho = np.max(np.abs(np.linalg.eigvals(np.asarray(rule.alpha)[:, None] * dense)))
        np.testing.assert_allclose(float(ng.spectral_radius(rule, f)), rho, rtol=1e-12)


def test_phase_shifting_transformer_series_impedance():
    """CIGRE MV's 110/20 kV transformers (Dyn, 30 degrees): r, x are the trafo's own."""
    f = ng.cigre_mv()
    net = quiet_pandapower_network(pn.create_cigre_network_mv, with_der=False)
    t = net.trafo.iloc[0]
    z = t.vk_percent / 100 * f.base_mva / t.sn_mva
    r = t.vkr_percent / 100 * f.base_mva / t.sn_mva
    for b in (1, 12):  # the two transformer secondaries
        i = f.bus_names.index(b)
        assert np.isclose(float(f.r[i]), r, rtol=1e-6)
        assert np.isclose(float(f.x[i]), np.sqrt(z**2 - r**2), rtol=1e-6)
    # LinDistFlow's nominal error is then 1.1 % (cable charging, v0 = 1.03), not the
    # 4.4 % the phase-rotated impedance -1 / Y[i, p] gave.
    v = np.asarray(ng.power_flow(f, f.p_nom, f.q_nom).v)
    lin = np.asarray(ng.LinDistFlow(f)(f.p_nom, f.q_nom))
    assert np.max(np.abs(v - lin)) < 0.015


def test_unsupported_elements_rejected():
    net = quiet_pandapower_network(pn.case33bw)
    with_gen = quiet_pandapower_network(pn.case33bw)
    pp.create_gen(with_gen, 5, p_mw=0.1, vm_pu=1.0)
    with pytest.raises(ValueError, match="Voltage-controlled generators"):
        ng.from_pandapower(with_gen)
    vdep = quiet_pandapower_network(pn.case33bw)
    vdep.load["const_z_p_percent"] = 0.0
    vdep.load.loc[vdep.load.index[0], "const_z_p_percent"] = 50.0
    with pytest.raises(ValueError, match="Voltage-dependent loads"):
        ng.from_pandapower(vdep)
    t3 = quiet_pandapower_network(pn.case33bw)
    hv, mv, lv = (pp.create_bus(t3, vn_kv=v) for v in (110.0, 12.66, 0.4))
    pp.create_transformer3w(t3, hv, mv, lv, std_type="63/25/38 MVA 110/20/10 kV")
    with pytest.raises(ValueError, match="Three-winding"):
        ng.from_pandapower(t3)
    assert ng.from_pandapower(net).n_bus == 32
