"""The project's layout as tests: no import cycle between its modules, no private name of ``envs``
used outside it."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vehjax", "envs", "train", "bench")


def _modules() -> dict[str, Path]:
    """Every module of the project's packages by dotted name (a package by its ``__init__``)."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that module ``name`` imports, anywhere in it (functions included: a
    deferred import is still a dependency). The implicit import of a parent package (``import a.b``
    runs ``a/__init__``) is not an edge: it would join every package to the submodules that import
    their siblings, which Python allows while the package initialises."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            # `from pkg import mod` imports pkg.mod when mod is a module, else pkg itself
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:  # `import a.b.c` depends on the deepest project module named
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles():
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert graph["envs.core._dynamics"] >= {"vehjax.simulate"}, "the walker finds no imports: it is broken"
    assert _cycles(graph) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


PRIVATE_ENVS_NAME = re.compile(
    r"\benvs(?:\.\w+)*\.(_[A-Za-z0-9]\w*)"  # envs.core._correct, envs.cabride._Compiled
    r"|\bfrom\s+envs(?:\.\w+)*\s+import\s+\([^)]*?\b(_[A-Za-z0-9]\w*)"  # from envs.core import (..., _x)
    r"|\bfrom\s+envs(?:\.\w+)*\s+import\s+[^\n(]*?\b(_[A-Za-z0-9]\w*)"  # from envs.core import a, _x
    r"|\b(?:core|cabride|policies|sb3|render)\.(_[A-Za-z0-9]\w*)"  # after `from envs import core`
    r"|\.(_fn|_state|_draw|_rngs|_sampler|_needs_reset|_reset_where|_renderer)\b"  # the shells' private members
    r"|\bspec_\b"
)


def _project_files():
    """The repository's tracked files (README, docs, tests, code), else every file but caches."""
    import subprocess

    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        return [ROOT / line for line in out.splitlines()]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", "runs", ".venv", "build"}
        return [p for p in ROOT.rglob("*") if not skip & set(p.relative_to(ROOT).parts)]


def test_no_private_envs_names_outside_envs():
    """Outside ``envs/`` (tests, training, the library, README and docs), nothing reaches into the
    environment's private members."""
    files = [p for p in _project_files() if p.suffix in (".py", ".md") and p.is_file()]
    files = [p for p in files if p.relative_to(ROOT).parts[0] != "envs" and p.name != Path(__file__).name]
    assert any(p.name == "README.md" for p in files) and any(p.parts[-2] == "train" for p in files)
    offenders = []
    for path in files:
        text = path.read_text()
        for m in PRIVATE_ENVS_NAME.finditer(text):
            line = text[text.rfind("\n", 0, m.start()) + 1 : text.find("\n", m.start())]
            if not line.lstrip().startswith("#"):
                offenders.append(f"{path.relative_to(ROOT)}: {line.strip()}")
    assert offenders == []


def test_private_name_pattern_catches_the_old_uses():
    for line in (
        "env.unwrapped._fn.params",
        "base.venv.spec_",
        "v._state.road",
        "from envs.core import _correct",
        "envs.cabride._Compiled",
        "self.venv._rngs = x",
        "v._draw(ended)",
    ):
        assert PRIVATE_ENVS_NAME.search(line), line
    for line in (
        "env.unwrapped.params",
        "venv.core_spec",
        "from envs.core import step",
        "envs.__file__",
        "from envs.core import (\n    step,\n)\nx = _local",
    ):
        assert not PRIVATE_ENVS_NAME.search(line), line


def test_layers_import_downwards():
    """The library imports nothing of the environments, training or the benchmark (but its entry
    point); the environments nothing of training; the benchmark's own rows nothing of either;
    nothing imports the training script ``train.__main__``."""
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert "envs.core" in graph["train.evaluate"] and "vehjax.simulate" in graph["vehjax.control"]
    assert [name for name, deps in graph.items() if "train.__main__" in deps] == []
    for name, deps in graph.items():
        top = name.split(".")[0]
        above = {"vehjax": ("envs", "train", "bench"), "envs": ("train",), "train": (), "bench": ("envs", "train")}[top]
        if name == "vehjax.bench":  # (the entry point python -m vehjax.bench, forwarding to the bench package)
            above = ("envs", "train")
        assert not {d for d in deps if d.split(".")[0] in above}, name


MAX_FUNCTION_LINES = 100  # the model-file parser (vehjax/modelfile.py) is the exception: one grammar
MAX_MAIN_LINES = 80  # train/__main__.py's main: a dispatcher


def _function_lengths():
    """``(module path, qualified name, lines)`` of every function and method of the packages."""
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            stack = [(tree, "")]
            while stack:
                node, prefix = stack.pop()
                for child in ast.iter_child_nodes(node):
                    if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                        name = f"{prefix}{child.name}"
                        if not isinstance(child, ast.ClassDef):
                            yield path.relative_to(ROOT).as_posix(), name, child.end_lineno - child.lineno + 1
                        stack.append((child, f"{name}."))


def test_no_function_is_longer_than_a_screenful_or_two():
    lengths = list(_function_lengths())
    assert len(lengths) > 500, "the walker finds no functions: it is broken"
    long = [f"{path}:{name} ({n} lines)" for path, name, n in lengths if n > MAX_FUNCTION_LINES]
    long = [entry for entry in long if not entry.startswith("vehjax/modelfile.py:")]
    assert long == [], f"functions over {MAX_FUNCTION_LINES} lines: split them by idea"
    (main,) = [n for path, name, n in lengths if path == "train/__main__.py" and name == "main"]
    assert main < MAX_MAIN_LINES
