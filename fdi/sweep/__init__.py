# ruff: noqa: I001  (imports in pipeline order on purpose: this file is the table of contents)
"""Batch fault-scenario sweeps in compiled, sharded chunks: the grid, the plants, the kernel,
the host and mesh helpers, the driver `run_sweep` with its sinks and the streaming summary."""

# --- the grid (fault x magnitude x onset x schedule x seed)
from ._grid import FaultAxis as FaultAxis
from ._grid import ScheduleAxis as ScheduleAxis
from ._grid import SweepSpec as SweepSpec
from ._grid import ScenarioGrid as ScenarioGrid
from ._grid import make_grid as make_grid
from ._grid import take as take
from ._grid import pad_chunk as pad_chunk
from ._grid import ROC_SCALES as ROC_SCALES
from ._grid import ROLLOUTS as ROLLOUTS
from ._grid import SCHEDULE_KINDS as SCHEDULE_KINDS

# --- the plants (a fleet of engines, the plant's model and sensors)
from ._engine import EngineSpec as EngineSpec
from ._engine import DISTRIBUTIONS as DISTRIBUTIONS
from ._engine import ENGINE_STREAM as ENGINE_STREAM
from ._engine import draw_engines as draw_engines
from ._engine import plant_params as plant_params
from ._engine import sensor_options as sensor_options
from ._engine import param_columns as param_columns
from ._engine import param_values as param_values

# --- the kernel (simulate, diagnose, score one chunk)
from ._kernel import ScenarioResult as ScenarioResult
from ._kernel import scenario_inputs as scenario_inputs
from ._kernel import simulate_one as simulate_one
from ._kernel import simulate_chunk as simulate_chunk
from ._kernel import score_one as score_one
from ._kernel import sweep_kernel as sweep_kernel
from ._kernel import result_schema as result_schema
from ._kernel import to_host as to_host
from ._kernel import empty_results as empty_results

# --- host and mesh helpers
from ._host import padded_chunk_size as padded_chunk_size
from ._host import my_chunks as my_chunks
from ._host import cast_floats as cast_floats
from ._host import bytes_per_scenario as bytes_per_scenario
from ._host import available_memory_bytes as available_memory_bytes
from ._host import local_mesh as local_mesh

# --- the driver and its sinks
from ._run import SweepKernel as SweepKernel
from ._run import SweepRun as SweepRun
from ._run import iter_chunks as iter_chunks
from ._run import run_sweep as run_sweep
from ._store import ChunkStore as ChunkStore
from ._store import ResumeMismatchError as ResumeMismatchError
from ._store import iter_results as iter_results

# --- the summary
from ._summary import SummaryAccumulator as SummaryAccumulator
from ._summary import summarise as summarise
from ._summary import protocol as protocol
from ._summary import mdf_value as mdf_value
from ._summary import mag_key as mag_key
