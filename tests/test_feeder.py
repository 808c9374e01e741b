import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pytest
from helpers import quiet_pandapower_network

import neogrid_jax as ng


def test_ieee33_defaults():
    f = ng.ieee33()
    assert f.n_bus == 32 and f.n_der == 32
    assert np.isclose(float(np.sum(f.p_nom)), 3.715) and np.isclose(float(np.sum(f.q_nom)), 2.3)
    assert np.allclose(f.q_min, -0.1) and np.allclose(f.q_max, 0.6) and np.allclose(f.q_hat, 0.6)
    alt = ng.ieee33(der_buses="paper8")
    assert np.asarray(alt.der_buses).tolist() == [3, 7, 11, 15, 17, 21, 24, 31]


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
