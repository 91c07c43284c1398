"""The layout's contracts, read from the source: no import circle in the packages, the
command layer uses only public library names, files stay small, the text speaks only of
the code, and importing the packages starts no JAX backend."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mvem_jax", "fdi")
COMMANDS = ROOT / "fdi" / "commands"


def _modules():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            yield ".".join(parts), path, is_pkg


def _imports(name: str, path: Path, is_pkg: bool):
    """Every module that `name` imports (module level and inside functions), resolved."""
    package = name if is_pkg else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


def _graph():
    mods = {name: (path, is_pkg) for name, path, is_pkg in _modules()}
    graph = {}
    for name, (path, is_pkg) in mods.items():
        graph[name] = {m for m in _imports(name, path, is_pkg) if m in mods and m != name}
    return graph


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def _without_packages(graph):
    # a package's __init__ re-exports its children, and children import siblings through
    # relative names that resolve to the package: those edges are not circles of logic
    return {v: {w for w in ws if not (v.startswith(w + ".") or w.startswith(v + "."))
                and not _is_init(w)} for v, ws in graph.items()}


def _is_init(name):
    return (ROOT / Path(*name.split(".")) / "__init__.py").exists()


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_in_the_packages():
    assert _cycles(_without_packages(_graph())) == []


def _private(mod: str) -> bool:
    return any(part.startswith("_") and not part.startswith("__") for part in mod.split(".")[1:])


def test_commands_use_public_library_names_and_no_sibling_command():
    bad = []
    for name, path, is_pkg in _modules():
        if not name.startswith("fdi.commands"):
            continue
        here = name.split(".")[:3]  # fdi.commands.<command>
        for mod in _imports(name, path, is_pkg):
            top = mod.split(".")[0]
            if top in PACKAGES and not mod.startswith("fdi.commands") and _private(mod):
                bad.append(f"{name} imports the private {mod}")
            if mod.startswith("fdi.commands.") and len(here) == 3:
                other = mod.split(".")[2]
                if other not in (here[2], "_argtypes", "_runtime", "_files") and not (
                        here[2] in ("cli", "__main__") and not other.startswith("_")):
                    bad.append(f"{name} imports the sibling command module {mod}")
    assert bad == []


def test_no_file_in_the_packages_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for _, p, _ in _modules()
            if (n := len(p.read_text().splitlines())) > 500}
    assert long == {}


_HISTORY = re.compile(r"(?<!Diffrax )(?<!Equinox )\b(issue|Issue) ?#?\d+|\(issue \d+\)"
                      r"|\bwas prototyped\b|\bof before\b|\bsession \d+\b"
                      r"|\bthe (models|detection) work\b")


def test_no_issue_numbers_or_process_history_in_shipped_text():
    files = ([p for _, p, _ in _modules()] + sorted((ROOT / "experiments").rglob("*.toml"))
             + sorted((ROOT / "tests").rglob("*.py")))
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p in files
            for i, line in enumerate(p.read_text().splitlines(), 1) if _HISTORY.search(line)]
    assert hits == []


def test_help_output_has_no_issue_numbers():
    out = subprocess.run([sys.executable, "-m", "fdi.commands", "--help"], capture_output=True,
                         text=True, cwd=ROOT, check=True).stdout
    assert "usage" in out and not _HISTORY.search(out)


@pytest.mark.parametrize("stmt", ["import mvem_jax", "import fdi", "import fdi.commands"])
def test_import_starts_no_jax_backend(stmt):
    code = (f"{stmt}\nimport jax._src.xla_bridge as xb\n"
            "print(len(getattr(xb, '_backends', {}) or {}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout.strip()
    assert out == "0"
