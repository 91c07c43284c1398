"""The studies and figure scripts, run from a checkout (`python -m experiments.<name>`).

- `closed_loop_figures`: the paper's closed-loop figures.
- `rbf_model`: Table 5 (RLS and gradient-trained RBF models) and its figures.
- `diff_diagnosis`: fault signatures by autodiff and fault-size estimation.
- `open_loop_timing`: open-loop solver timings.
- `fit_params`: parameter recovery from perturbed starts, noise-free and noisy.
- `peers`: checks against peers' code (SysIdentPy, the Fault Diagnosis Toolbox,
  python-control).

The product's commands (`mvem-fdi` and what it runs) live in the installed package
`fdi.commands`.
"""
