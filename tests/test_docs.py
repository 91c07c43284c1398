"""Every ```python block of the documentation runs (each page's blocks in order, in one
namespace, as a reader would paste them); every `mvem-fdi`/`python -m experiments.*`
command in a ```bash block parses (`--help`); `mkdocs build --strict` passes when MkDocs
is installed (the `docs` extra)."""

import re
import runpy
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "python" in p.read_text() or "bash" in
               p.read_text())
_BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(page: Path, lang: str) -> list[str]:
    return [code for kind, code in _BLOCK.findall(page.read_text()) if kind == lang]


PY_PAGES = [p for p in PAGES if blocks(p, "python")]


# pages whose blocks train models run in the slow set (minutes on 2 busy cores), and the
# closed-loop and simulation pages (15-20 s of compiles each; their APIs are tested by
# test_closed_loop and test_engine)
_SLOW = {"training.md", "detection.md", "fitting.md", "closed_loop.md", "simulate.md"}


@pytest.mark.parametrize("page", [pytest.param(p, marks=pytest.mark.slow) if p.name in _SLOW
                                  else p for p in PY_PAGES],
                         ids=[str(p.relative_to(DOCS)) for p in PY_PAGES])
def test_python_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "__docs__"}
    for i, code in enumerate(blocks(page, "python")):
        try:
            exec(compile(code, f"{page.name}[block {i}]", "exec"), ns)
        except Exception as e:  # the failing block named in the message
            raise AssertionError(f"{page.relative_to(DOCS)} block {i} failed: {e!r}") from e


STUDY_PACKAGES = ("experiments", "fdi.commands")


def _commands():
    out = []
    for page in PAGES:
        for code in blocks(page, "bash"):
            for line in code.replace("\\\n", " ").splitlines():
                line = line.split("#")[0].strip()
                for part in line.split("&&"):
                    words = shlex.split(part)
                    if words[:1] == ["mvem-fdi"] and len(words) > 1:
                        out.append((page.name, ["fdi.commands", words[1]]))
                    elif words[:2] == ["python", "-m"] and words[2].startswith(STUDY_PACKAGES):
                        out.append((page.name, [words[2]]))
                    elif words[:1] == ["python"] and words[1].startswith("examples/"):
                        out.append((page.name, ["runpy", words[1]]))
    return sorted(set((p, tuple(c)) for p, c in out))


CMDS = _commands()


def test_the_pages_hold_commands():
    assert len(CMDS) >= 5 and len(PY_PAGES) >= 6


@pytest.mark.parametrize("page,cmd", CMDS, ids=[" ".join(c) for _, c in CMDS])
def test_bash_commands_parse(page, cmd, capsys, monkeypatch):
    """In-process, as `python -m MODULE [SUB] --help` would run it (no JAX start-up per
    command; `tests/test_layout.py` starts the command line in a fresh process)."""
    if cmd[0] == "runpy":  # an example script: it exists (tests/test_examples.py runs it)
        assert (ROOT / cmd[1]).is_file(), cmd
        return
    monkeypatch.setattr(sys, "argv", [cmd[0], *cmd[1:], "--help"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_module(cmd[0], run_name="__main__", alter_sys=True)
    assert exit_.value.code in (0, None), (page, cmd, capsys.readouterr().err[-2000:])
    assert "usage" in capsys.readouterr().out.lower()


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    exe = shutil.which("mkdocs") or str(Path(sys.executable).with_name("mkdocs"))
    r = subprocess.run([exe, "build", "--strict", "-d", str(tmp_path / "site")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300,
                       env={"PYTHONPATH": str(ROOT), "PATH": str(Path(exe).parent) +
                            ":/usr/bin:/bin", "NO_MKDOCS_2_WARNING": "1"})
    assert r.returncode == 0, r.stderr[-4000:]
    api = (tmp_path / "site" / "api" / "mvem_jax" / "index.html").read_text()
    assert 'id="mvem_jax.simulate_closed_loop"' in api
    assert 'id="fdi.fit_rls"' in (tmp_path / "site" / "api" / "fdi" / "index.html").read_text()
