# ruff: noqa: I001  (imports in pipeline order on purpose: this file is the table of contents)
"""mvem_jax: the Hendricks mean value engine model and its control loop, in JAX.

Read in pipeline order: parameters and state -> sub-models -> vector field ->
faults and sensors -> steady states -> integration of one sample -> open-loop
simulation -> feed-forward table, PID, throttle schedules -> closed loop -> files.
Library code never flips JAX's global config: float64 is the caller's choice.

Conventions (dtypes):

- Library code never changes JAX's global configuration. Without
  `jax.config.update("jax_enable_x64", True)` JAX computes in float32; the `mvem-fdi`
  command line, the experiments and the tests turn x64 on first. Turn it on before
  creating any array: keys, schedules and noise drawn under float32 differ from the
  same key's draws under float64 (a RAS trace included).
- An entry point computes in the dtype of its inputs: `jnp.result_type` of the
  parameters and the input traces (e.g. float32 `EngineParams` and throttle give a float32
  trajectory even with x64 on). Python floats and lists follow the default float dtype.
- No array is created at import: the paper's gains (`PAPER_GAINS`, `paper_gains()`) are
  built on first use in the dtype current then, so x64 turned on after `import mvem_jax`
  still gives float64 gains beside a float64 feed-forward table.
- Saved datasets and JSON hold float64 values as written (`repr`), whatever the
  computation's dtype.
"""

from ._params import PARAM_NAMES as PARAM_NAMES
from ._params import EngineParams as EngineParams
from ._params import replace_params as replace_params
from ._fleet import PHYSICAL_RANGES as PHYSICAL_RANGES
from ._fleet import fleet_size as fleet_size
from ._fleet import params_axes as params_axes
from ._fleet import sample_fleet as sample_fleet
from ._state import EngineState as EngineState
from ._state import Inputs as Inputs
from ._state import ModelOptions as ModelOptions
from . import _submodels as submodels  # noqa: F401  (one function per physical term)
from ._vector_field import Flows as Flows
from ._vector_field import flows as flows
from ._vector_field import vector_field as vector_field
from ._faults import FAULT_NAMES as FAULT_NAMES
from ._faults import PAPER_MAGNITUDES as PAPER_MAGNITUDES
from ._faults import MAGNITUDE_RANGE as MAGNITUDE_RANGE
from ._faults import FaultSet as FaultSet
from ._faults import fault_index as fault_index
from ._faults import make_faults as make_faults
from ._faults import no_faults as no_faults
from ._measurement import OUTPUT_NAMES as OUTPUT_NAMES
from ._measurement import OUTPUT_UNITS as OUTPUT_UNITS
from ._measurement import measure as measure
from ._measurement import true_outputs as true_outputs
from ._sensors import SensorOptions as SensorOptions
from ._steady import SteadyState as SteadyState
from ._steady import steady_state as steady_state
from ._linearize import LinearModel as LinearModel
from ._linearize import linearize as linearize
from ._integrate import ACCURATE as ACCURATE
from ._integrate import FusedRK4 as FusedRK4
from ._expint import ExpRK4 as ExpRK4
from ._integrate import Integrator as Integrator
from ._integrate import integrate_sample as integrate_sample
from ._trajectory import Trajectory as Trajectory
from ._simulate import simulate as simulate
from ._feedforward import PAPER_TABLE2_FUEL as PAPER_TABLE2_FUEL
from ._feedforward import TABLE_ANGLES_DEG as TABLE_ANGLES_DEG
from ._feedforward import FeedForwardTable as FeedForwardTable
from ._feedforward import calibrate_feedforward as calibrate_feedforward
from ._feedforward import paper_table as paper_table
from ._pid import paper_gains as paper_gains
from ._pid import PIDGains as PIDGains
from ._pid import PIDTerms as PIDTerms
from ._pid import pid_init as pid_init
from ._pid import pid_update as pid_update
from ._schedules import DEFAULT_PRBS_AMPLITUDE_KG_S as DEFAULT_PRBS_AMPLITUDE_KG_S
from ._schedules import Schedule as Schedule
from ._schedules import from_trace as from_trace
from ._schedules import make_schedule as make_schedule
from ._schedules import prbs as prbs
from ._schedules import random_amplitude_sequence as random_amplitude_sequence
from ._schedules import staircase as staircase
from ._tuning import fopdt_step_fit as fopdt_step_fit
from ._tuning import tune_pid as tune_pid
from ._closed_loop import Controller as Controller
from ._closed_loop import default_controller as default_controller
from ._closed_loop import simulate_closed_loop as simulate_closed_loop
from ._batched import simulate_closed_loop_batch as simulate_closed_loop_batch
from ._fit._api import FitResult as FitResult
from ._fit._api import fit_parameters as fit_parameters
from ._fit._data import read_log as read_log
from ._io import atomic_write as atomic_write
from ._io import atomic_write_all as atomic_write_all
from ._io import read_dataset as read_dataset
from ._io import read_inputs_csv as read_inputs_csv
from ._io import write_dataset as write_dataset
from ._io import write_json as write_json
from ._io import save_figure as save_figure
from ._io import output_dir as output_dir



def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mvem-fdi")
    except PackageNotFoundError:  # a checkout that is not installed
        return "0.0.0+unknown"


__version__ = _package_version()


def __getattr__(name: str):
    if name == "PAPER_GAINS":  # lazy, so that no array's dtype is fixed at import
        return paper_gains()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
