"""`mvem-fdi reproduce`: the paper's pipeline end to end (`main`), and its report and
figures (`_report`)."""

from ._main import main as main
