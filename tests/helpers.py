"""Shared test helpers: independent references (pandapower) and finite differences."""

from __future__ import annotations

import contextlib
import copy
import logging
import warnings

import numpy as np


def pandapower_voltages(net, feeder, p, q, tolerance_mva=1e-10):
    """Run pandapower Newton at net loads (p, q) given in feeder order; |v| in feeder order.

    All loads and static generators are replaced by one load per feeder bus.
    """
    import pandapower as pp

    net = copy.deepcopy(net)
    net.load.drop(net.load.index, inplace=True)
    net.sgen.drop(net.sgen.index, inplace=True)
    for i, b in enumerate(feeder.bus_names):
        pp.create_load(net, bus=b, p_mw=float(p[i]), q_mvar=float(q[i]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, algorithm="nr", tolerance_mva=tolerance_mva, init="flat", max_iteration=50)
    return net.res_bus.vm_pu.loc[list(feeder.bus_names)].to_numpy()


@contextlib.contextmanager
def optimized():
    """Compile with XLA's optimizations inside the block (the suite compiles without them,
    see conftest.py): for the few tests whose run time is a long loop of one program (a
    network trained for hundreds of steps), where the optimized program's speed (about 3x
    here) repays its longer compile. The numbers are the same to rounding; both settings
    pass the suite."""
    import jax

    before = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)


def central_difference(f, x, i, h=1e-6):
    e = np.zeros_like(np.asarray(x))
    e.flat[i] = h
    return (float(f(x + e)) - float(f(x - e))) / (2 * h)


_NETWORKS: dict = {}


def quiet_pandapower_network(factory, *args, **kwargs):
    """`factory(*args, **kwargs)`, a pandapower network, without its warnings: a fresh copy
    of the one built at the first call (building one takes up to a second, a copy 20 ms),
    so that a test may change or solve it."""
    key = (factory, args, tuple(sorted(kwargs.items())))
    if key not in _NETWORKS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _NETWORKS[key] = factory(*args, **kwargs)
    return copy.deepcopy(_NETWORKS[key])


def opendss_ports(path, feeder, **scenario):
    """OpenDSS's own complex voltages (V) at the feeder's ports, node to ground or between
    two phases, for one scenario of `ng.opendss_voltages` (frozen taps, tolerance 1e-12)."""
    import neogrid_jax as ng

    names, v = ng.opendss_voltages(path, taps=feeder.taps, **scenario)
    pos = {n: i for i, n in enumerate(names)}
    v = v[[pos[n] for n in feeder.node_names]]
    a, b = np.asarray(feeder.port_a), np.asarray(feeder.port_b)
    return v[a] - np.where(b >= 0, v[np.maximum(b, 0)], 0.0)


@contextlib.contextmanager
def jax_compile_log():
    """The messages JAX logs (tracing, lowering, compiling) inside the block, as a list."""
    import jax

    messages = []
    handler = logging.Handler()
    handler.emit = lambda record: messages.append(record.getMessage())
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield messages
    finally:
        logger.removeHandler(handler)
