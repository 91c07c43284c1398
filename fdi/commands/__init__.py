"""fdi.commands: the `mvem-fdi` command line and the product's commands behind it.

Installed with the package (unlike the checkout's `experiments/` folder, which holds the
studies and figure scripts and is run from a checkout), so that `mvem-fdi ...` and
`python -m fdi.commands ...` work wherever the package is installed and no folder of the
user's own can shadow them. Read in pipeline order:

- `cli`: the parser, `calibrate`, `simulate`; `main` is the console script.
- `reproduce` (+ `_report`): the paper end to end (`mvem-fdi reproduce`).
- `design`: detector design on held-out data (`mvem-fdi design`).
- `fit`: parameter fitting (`mvem-fdi fit`).
- `sweep/`: batch fault-scenario sweeps (`mvem-fdi sweep`) on `fdi.sweep`: `_schema` and
  `_config` (the TOML, its checks and `resolve`), `_run` (the detector and the run),
  `_dist` (several processes), `_out` and `_figures` (CSV, summary.json, figures).
- `robustness`: the nominal detector against the one adapted online on each engine, over
  fleets of increasing dispersion and plant mismatch (`mvem-fdi robustness`).
- `bench/` (a package: `_setup`, `_rollout`, `_accuracy`, `_sections`, `_report`, `_gpu`,
  `_numpy_mvem`): the benchmark suite (`mvem-fdi bench`).
- `_runtime` (the process-wide JAX set-up: float64, compilation cache, host devices) and
  `_argtypes` (checked argument types), shared by the commands.

Importing `fdi.commands` changes no JAX configuration; `main` does (through
`_runtime.configure`) before anything creates an array.
"""

