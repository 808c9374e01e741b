"""pandapower's own volt-var control (`DERController`), as the library drives it: a
controller per DER on a curve of the rule, with a convergence test that is absolute."""

from __future__ import annotations

import functools

import numpy as np


@functools.cache
def _absolute_der_controller():
    """pandapower's `DERController` with an absolute convergence test (see
    `AbsoluteDERController`), made at the first use so that importing this module does not
    import pandapower."""
    from pandapower.control import DERController

    class AbsoluteDERController(DERController):
        """A pandapower `DERController` that has converged only where every target is
        within `max_q_error` MVAr and `max_p_error` MW of its element's value.

        pandapower's own test is `np.allclose(target, value, atol=max_q_error)`, whose
        default relative tolerance (1e-5 of the value) dominates any `max_q_error` below
        about 1e-5 of the vars: a loop stops 1e-8..1e-7 p.u. short of its equilibrium. This
        class is importable as `neogrid_jax._grids.pandapower_control.AbsoluteDERController`
        (and, for networks saved by earlier releases, `neogrid_jax._vvc.AbsoluteDERController`),
        so that
        `pandapower.from_json` finds it where neogrid-jax is installed (pandapower 3.5.6
        does not restore a `DERController`'s Q model from JSON, this one's or its own).
        """

        def is_converged(self, net):
            self._determine_target_powers(net)
            dq = np.abs(np.asarray(self.target_q_mvar, float) - np.asarray(self.q_mvar, float))
            dp = np.abs(np.asarray(self.target_p_mw, float) - np.asarray(self.p_mw, float))
            return bool(np.all(dq <= self.max_q_error) and np.all(dp <= self.max_p_error))

    AbsoluteDERController.__module__ = __name__
    AbsoluteDERController.__qualname__ = "AbsoluteDERController"
    return AbsoluteDERController


def __getattr__(name: str):
    # `AbsoluteDERController` is made on first use (it subclasses a pandapower class), and
    # looked up here by name when pandapower loads a network that holds one.
    if name == "AbsoluteDERController":
        return _absolute_der_controller()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def add_der_controller(
    net,
    sgens,
    v_points,
    q_points,
    *,
    damping: float,
    max_q_error: float,
    absolute: bool = True,
    **options,
):
    """One pandapower `DERController` on the static generators `sgens`: a `QModelQVCurve`
    through the curve points (`v_points` p.u., `q_points` per unit of the generators'
    rating), `damping`, `max_q_error` MVAr (and 1e-10 MW), the convergence test absolute
    (`AbsoluteDERController`) unless `absolute=False`; `options` the controller's others
    (`data_source`, `p_profile`, `profile_scale`, `order`)."""
    from pandapower.control.controller.DERController import QModelQVCurve, QVCurve

    if absolute:
        controller = _absolute_der_controller()
    else:
        from pandapower.control import DERController as controller
    curve = QVCurve(vm_points_pu=list(v_points), q_points_pu=list(q_points))
    return controller(
        net,
        list(sgens),
        q_model=QModelQVCurve(curve),
        damping_coef=damping,
        max_q_error=max_q_error,
        max_p_error=1e-10,
        **options,
    )
