"""The figures the README and the documentation show are the ones `python -m
experiments.figures` makes today: each has a record in `docs/figures.json` with the file's
SHA-256, and the record's settings (training configuration, integrator, engine parameters,
PID gains, the design sweep) are the current defaults, for the mode (quick or full) it
says it ran in."""

import json
import re
from pathlib import Path

import pytest

from experiments import figures

ROOT = Path(__file__).resolve().parents[1]
RECORD = json.loads((ROOT / "docs" / figures.RECORD).read_text())
_IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+\.png)\)")


def shown_images() -> set[Path]:
    """Every PNG that a Markdown page of the README or the docs embeds, as a path."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return {(page.parent / m).resolve() for page in pages
            for m in _IMAGE.findall(page.read_text())}


def test_every_shown_figure_is_recorded():
    shown = shown_images()
    assert shown, "no figure found: the pattern no longer matches the pages"
    for path in shown:
        assert path.parent == (ROOT / "docs").resolve(), path
        assert path.is_file(), path
        assert path.name in RECORD["figures"], f"{path.name} has no record in figures.json"
    assert set(RECORD["figures"]) == set(figures.FIGURES)


@pytest.mark.parametrize("name", figures.FIGURES)
def test_record_matches_the_file_and_the_current_defaults(name):
    rec = RECORD["figures"][name]
    assert rec["sha256"] == figures.sha256(ROOT / "docs" / name), \
        f"docs/{name} is not the file its record describes: rerun {RECORD['command']}"
    want = figures.expected_settings(name, rec["quick"])
    for key, value in want.items():
        assert rec[key] == value, (f"docs/{name} was made with other {key} than today's "
                                   f"defaults: rerun {RECORD['command']}")
    assert ("--quick" in rec["command"]) == rec["quick"] == ("--quick" in RECORD["command"])
    assert RECORD["version"]


def test_expected_settings_see_a_changed_default(monkeypatch):
    """The comparison is not vacuous: a changed training default, integrator or sweep
    setting changes what a record must say."""
    before = figures.expected_settings("fig25_filtered_errors.png", False)
    monkeypatch.setattr(figures, "reproduce_config",
                        lambda quick: figures.fdi.TrainConfig(n_calibration=500))
    assert figures.expected_settings("fig25_filtered_errors.png", False) != before
    d0 = figures.expected_settings("detector_design.png", True)
    monkeypatch.setattr(figures.design, "N_SAMPLES", figures.design.N_SAMPLES + 1)
    assert figures.expected_settings("detector_design.png", True)["protocol"] != d0["protocol"]
    with pytest.raises(ValueError, match="name must be one of"):
        figures.expected_settings("other.png", False)
