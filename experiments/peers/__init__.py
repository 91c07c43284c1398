"""Runs against peers' code: SysIdentPy, the Fault Diagnosis Toolbox and python-control
(`python -m experiments.peers [--quick] [--seed N] --out DIR`; see `_run`)."""

from ._run import cli as cli
from ._run import main as main

__all__ = ["cli", "main"]
