"""What the tests and benchmarks may reach beyond the public API (as optimistix and lineax
keep an `internal` module): building blocks, constants, and the job's modules (for
monkeypatching a stage). Nothing here is promised to stay; user code should use
`neogrid_jax` itself.
"""

from . import (
    _cli as cli,  # noqa: F401
    _io as io,  # noqa: F401
)
from ._cli import main as main
from ._data import sample_loads as sample_loads
from ._grids import (  # noqa: F401
    der_limits as der_limits,
    opendss as opendss,
    opendss_engine as opendss_engine,
    opendss_year as opendss_year,
    packaged as packaged,
    pandapower as pandapower,
    pandapower_profiles as pandapower_profiles,
    simbench as simbench,
)
from ._grids.catalogue import FEEDERS as FEEDERS
from ._grids.der_limits import (
    IEEE33_MEAN_BUS_MVA as IEEE33_MEAN_BUS_MVA,
    VAR_PER_LOAD_MVA as VAR_PER_LOAD_MVA,
)
from ._grids.multiphase import branch_sites as branch_sites, bus_tree as bus_tree
from ._grids.packaged import IEEE33_ALT_DER_BUSES as IEEE33_ALT_DER_BUSES
from ._grids.simbench import simbench_net as simbench_net
from ._grids.tree import BlockTree as BlockTree, levels as levels, spanning_tree as spanning_tree
from ._highs import HighsLP as HighsLP
from ._io import (
    atomic_savez as atomic_savez,
    atomic_write_bytes as atomic_write_bytes,
    atomic_write_text as atomic_write_text,
    read_npz as read_npz,
)
from ._job import cache as cache, reporting as reporting, reproduce as reproduce, spec as spec  # noqa: F401
from ._job.cache import StageCache as StageCache
from ._job.plots import new_figure as new_figure, save_figure as save_figure
from ._job.spec import RULE_KEYS as RULE_KEYS, Target as Target, settings_for as settings_for
from ._powerflow.linear import der_x as der_x
from ._powerflow.multiphase import (
    _node_injections as node_injections,  # noqa: F401
    zbus_3ph as zbus_3ph,
)
from ._powerflow.radial import DENSE_MAX_BUSES as DENSE_MAX_BUSES, radial_map as radial_map
from ._rules import (
    _project_delta_sigma as project_delta_sigma,  # noqa: F401
    stability_row_sums as stability_row_sums,
)
from ._surrogates import _box_bounds as box_bounds, der_response as der_response  # noqa: F401
from ._tool_loops import (
    _pandapower_der_net as pandapower_der_net,  # noqa: F401
    level_scenarios as level_scenarios,
)
from ._vvo import fast_path as fast_path, milp as milp  # noqa: F401
from ._vvo.relu import ReluNet as ReluNet
