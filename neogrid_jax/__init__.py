"""neogrid-jax: exact power flow, neural surrogates, VVO and DEQ-trained VVC in JAX."""

import importlib.metadata

from ._data import (
    Dataset as Dataset,
    load_dataset as load_dataset,
    make_dataset as make_dataset,
    multiphase_dataset as multiphase_dataset,
    profile_dataset as profile_dataset,
)
from ._feeder import (
    Feeder as Feeder,
    cigre_lv as cigre_lv,
    cigre_mv as cigre_mv,
    der_load_scale as der_load_scale,
    feeder_by_name as feeder_by_name,
    from_pandapower as from_pandapower,
    ieee33 as ieee33,
    load_scaled_limits as load_scaled_limits,
    pandapower_bus_map as pandapower_bus_map,
    radial_feeder as radial_feeder,
)
from ._fixed_point import (
    RESULTS as RESULTS,
    AbstractFixedPointSolver as AbstractFixedPointSolver,
    Anderson as Anderson,
    FixedPointSolution as FixedPointSolution,
    FixedPointStats as FixedPointStats,
    Picard as Picard,
    fixed_point as fixed_point,
    fixed_point_vjp as fixed_point_vjp,
)
from ._metrics import (
    SolveError as SolveError,
    Table as Table,
    deviation_stats as deviation_stats,
    deviation_table as deviation_table,
    surrogate_table as surrogate_table,
)
from ._multiphase import (
    ExactMultiphase as ExactMultiphase,
    MultiphaseLinear as MultiphaseLinear,
    MultiphaseSolution as MultiphaseSolution,
    exact_voltages as exact_voltages,
    linear_model_3ph as linear_model_3ph,
    opendss_voltages as opendss_voltages,
    power_flow_3ph as power_flow_3ph,
)
from ._opendss import (
    MultiphaseFeeder as MultiphaseFeeder,
    circuit_path as circuit_path,
    from_opendss as from_opendss,
    ieee13 as ieee13,
    ieee34 as ieee34,
    ieee37 as ieee37,
    ieee123 as ieee123,
    replicate as replicate,
)
from ._powerflow import (
    ExactPowerFlow as ExactPowerFlow,
    PowerFlowSolution as PowerFlowSolution,
    power_flow as power_flow,
)
from ._profiles import (
    Profiles as Profiles,
    load_profiles as load_profiles,
    profiles_from_pandapower as profiles_from_pandapower,
    simbench as simbench,
)
from ._rules import (
    VoltVarRule as VoltVarRule,
    check_rule as check_rule,
    ieee1547_default as ieee1547_default,
    project_rule as project_rule,
    spectral_radius as spectral_radius,
)
from ._serialise import load_model as load_model, save_model as save_model
from ._sharding import (
    batch_sharding as batch_sharding,
    default_mesh as default_mesh,
    gather as gather,
    shard_batch as shard_batch,
)
from ._surrogates import (
    MLP as MLP,
    LeastSquares as LeastSquares,
    LinDistFlow as LinDistFlow,
    fit_least_squares as fit_least_squares,
    fit_mlp as fit_mlp,
)
from ._vvc import (
    ClosedLoopSolution as ClosedLoopSolution,
    active_constraints as active_constraints,
    closed_loop as closed_loop,
    evaluate_vvc as evaluate_vvc,
    pandapower_closed_loop as pandapower_closed_loop,
    train_vvc as train_vvc,
    unrolled_loop as unrolled_loop,
    vvc_loss as vvc_loss,
)
from ._vvo import (
    ExactVVO as ExactVVO,
    VVOError as VVOError,
    VVOProblem as VVOProblem,
    VVOSolution as VVOSolution,
    evaluate_vvo as evaluate_vvo,
    solve_vvo as solve_vvo,
    solve_vvo_batch as solve_vvo_batch,
    verify_vvo as verify_vvo,
    vvo_reference as vvo_reference,
)

try:
    __version__ = importlib.metadata.version("neogrid-jax")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover - source checkout
    __version__ = "0.0.0+unknown"
