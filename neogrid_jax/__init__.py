"""neogrid-jax: exact power flow, neural surrogates, VVO and DEQ-trained VVC in JAX."""

import importlib.metadata

from ._data import (
    Dataset as Dataset,
    Scenarios as Scenarios,
    load_dataset as load_dataset,
    make_dataset as make_dataset,
    multiphase_dataset as multiphase_dataset,
    profile_dataset as profile_dataset,
    scenario_dataset as scenario_dataset,
)
from ._devices import use_every_core as use_every_core
from ._errors import OutputError as OutputError, SolveError as SolveError, VVOError as VVOError
from ._field import (
    export_settings as export_settings,
    invcontrol_script as invcontrol_script,
    read_settings as read_settings,
    settings_columns as settings_columns,
    settings_header as settings_header,
    settings_table as settings_table,
    to_pandapower as to_pandapower,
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
from ._forecast import (
    Forecast as Forecast,
    forecast as forecast,
    synthetic_forecast as synthetic_forecast,
)
from ._grids.base import AbstractFeeder as AbstractFeeder
from ._grids.catalogue import (
    Grid as Grid,
    feeder_by_name as feeder_by_name,
    grid_by_name as grid_by_name,
)
from ._grids.der_limits import (
    der_load_scale as der_load_scale,
    load_scaled_limits as load_scaled_limits,
    sgen_feeder as sgen_feeder,
)
from ._grids.multiphase import MultiphaseFeeder as MultiphaseFeeder, replicate as replicate
from ._grids.opendss import (
    circuit_path as circuit_path,
    from_opendss as from_opendss,
    ieee13 as ieee13,
    ieee34 as ieee34,
    ieee37 as ieee37,
    ieee123 as ieee123,
)
from ._grids.opendss_engine import opendss_voltages as opendss_voltages
from ._grids.opendss_year import profiles_from_opendss as profiles_from_opendss
from ._grids.packaged import cigre_lv as cigre_lv, cigre_mv as cigre_mv, ieee33 as ieee33
from ._grids.pandapower import (
    from_pandapower as from_pandapower,
    pandapower_bus_map as pandapower_bus_map,
)
from ._grids.pandapower_profiles import (
    profiles_from_pandapower as profiles_from_pandapower,
    read_profile_table as read_profile_table,
    save_profile_table as save_profile_table,
)
from ._grids.radial import Feeder as Feeder, radial_feeder as radial_feeder
from ._grids.simbench import simbench as simbench
from ._metrics import (
    Table as Table,
    deviation_stats as deviation_stats,
    deviation_table as deviation_table,
    surrogate_table as surrogate_table,
)
from ._powerflow.base import (
    ExactPowerFlow as ExactPowerFlow,
    exact_power_flow as exact_power_flow,
    exact_voltages as exact_voltages,
    power_flow_map as power_flow_map,
)
from ._powerflow.linear import (
    LinDistFlow as LinDistFlow,
    LinearModel as LinearModel,
    MultiphaseLinear as MultiphaseLinear,
    linear_model as linear_model,
    linear_model_3ph as linear_model_3ph,
)
from ._powerflow.multiphase import (
    ExactMultiphase as ExactMultiphase,
    MultiphaseSolution as MultiphaseSolution,
    power_flow_3ph as power_flow_3ph,
)
from ._powerflow.radial import PowerFlowSolution as PowerFlowSolution, power_flow as power_flow
from ._profiles import (
    ProfileFactors as ProfileFactors,
    Profiles as Profiles,
    load_profiles as load_profiles,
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
    fit_least_squares as fit_least_squares,
    fit_mlp as fit_mlp,
)
from ._tool_loops import (
    opendss_loop as opendss_loop,
    opendss_year_loop as opendss_year_loop,
    pandapower_closed_loop as pandapower_closed_loop,
    pandapower_loop as pandapower_loop,
)
from ._tree_mlp import (
    TreeIndex as TreeIndex,
    TreeMLP as TreeMLP,
    feeder_partition as feeder_partition,
    feeder_tree as feeder_tree,
    fit_tree_hinges as fit_tree_hinges,
    fit_tree_mlp as fit_tree_mlp,
    tree_partition as tree_partition,
)
from ._vvc import (
    ClosedLoopSolution as ClosedLoopSolution,
    active_constraints as active_constraints,
    closed_loop as closed_loop,
    evaluate_vvc as evaluate_vvc,
    train_vvc as train_vvc,
    unrolled_loop as unrolled_loop,
    vvc_loss as vvc_loss,
)
from ._vvo.batch import (
    evaluate_vvo as evaluate_vvo,
    solve_vvo_batch as solve_vvo_batch,
    vvo_method as vvo_method,
)
from ._vvo.exact import ExactVVO as ExactVVO, vvo_reference as vvo_reference
from ._vvo.milp import (
    LinearVVO as LinearVVO,
    ReluVVO as ReluVVO,
    VVOProblem as VVOProblem,
    solve_vvo as solve_vvo,
    vvo_problem as vvo_problem,
)
from ._vvo.solution import (
    AbstractVVO as AbstractVVO,
    VVOSolution as VVOSolution,
    verify_vvo as verify_vvo,
)
from ._vvo.stochastic import (
    ExactStochasticVVO as ExactStochasticVVO,
    StochasticSolution as StochasticSolution,
    StochasticVVO as StochasticVVO,
)
from ._vvo.uncertain import evaluate_uncertainty as evaluate_uncertainty

try:
    __version__ = importlib.metadata.version("neogrid-jax")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover - source checkout
    __version__ = "0.0.0+unknown"

del importlib  # the version lookup only: not part of the public namespace
