"""A missing optional dependency says which extra to install, in one line, the same words everywhere
(``vehjax.extras.needs_extra``): ``plotting needs matplotlib: pip install 'vehjax[plot]'``. A package
is made missing by ``sys.modules[name] = None`` (its import then raises ModuleNotFoundError), in a
subprocess for imports at a module's top, in this process for those inside a function."""

import ast
import json
import os
import re
import subprocess
import sys
import tomllib
import types
from importlib import import_module
from pathlib import Path

import pytest

from vehjax.extras import needs_extra

ROOT = Path(__file__).resolve().parents[1]
EXTRA = {  # the optional packages the code imports -> the extra that installs them
    "gymnasium": "train",
    "optax": "train",
    "stable_baselines3": "train",
    "torch": "train",
    "tqdm": "train",
    "rich": "train",
    "matplotlib": "plot",
    "PIL": "plot",  # (pillow: a dependency of matplotlib)
    "sympy": "symbolic",
    "mkdocs": "docs",
}
# optional imports without a guard of their own: the package is there whenever the code is reached
COVERED = {
    ("envs/render.py", "Renderer.draw"): "after Renderer.__init__'s",
    ("envs/render.py", "Renderer.show"): "after Renderer.__init__'s",
    ("envs/render.py", "Renderer.close"): "after Renderer.__init__'s",
    ("train/ppo.py", "_road_scaled_reward_class"): "called by make_env, after its",
    ("train/ppo.py", "make_algo"): "its env is make_env's SB3 VecEnv",
    ("train/ppo.py", "imitate"): "its algo is an SB3 model (SB3 needs torch)",
}


def message(reason: str, extra: str) -> str:
    return f"{reason}: pip install 'vehjax[{extra}]'"


def test_needs_extra_is_one_line_naming_the_extra():
    with pytest.raises(ModuleNotFoundError) as err, needs_extra("plot", "plotting needs matplotlib"):
        import vehjax_no_such_module  # noqa: F401
    assert str(err.value) == "plotting needs matplotlib: pip install 'vehjax[plot]'"  # vehjax simulate --plot's
    assert err.value.name == "vehjax_no_such_module" and err.value.__suppress_context__


def _optional_imports(path: Path):
    """``(scope, package, extra of the needs_extra block around it or None)`` of every import of an
    optional package in a module (scope: ``Class.function``, "" at the top)."""
    found = []

    def visit(node, scope, guard):
        for child in ast.iter_child_nodes(node):
            inner_scope, inner_guard = scope, guard
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                inner_scope = f"{scope}.{child.name}" if scope else child.name
            if isinstance(child, ast.With):
                for item in child.items:
                    call = item.context_expr
                    if isinstance(call, ast.Call) and getattr(call.func, "id", None) == "needs_extra":
                        inner_guard = call.args[0].value
            if isinstance(child, ast.Import):
                found.extend((scope, a.name.split(".")[0], guard) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and not child.level:
                found.append((scope, child.module.split(".")[0], guard))
            visit(child, inner_scope, inner_guard)

    visit(ast.parse(path.read_text(), str(path)), "", None)
    return [f for f in found if f[1] in EXTRA]


def test_every_optional_import_names_its_extra():
    """Each import of an optional package is in a ``needs_extra`` block of that package's extra, or
    is reached only where the package is there: gymnasium by way of ``envs``, whose ``__init__``
    imports it first, and the ``COVERED`` ones."""
    unguarded, seen = [], set()
    for path in sorted(p for package in ("vehjax", "envs", "train") for p in (ROOT / package).rglob("*.py")):
        name = path.relative_to(ROOT).as_posix()
        imports_envs = name.startswith("envs/") or re.search(r"^(from|import) envs\b", path.read_text(), re.M)
        for scope, package, guard in _optional_imports(path):
            seen.add(package)
            if guard is not None:
                assert guard == EXTRA[package], f"{name}: {scope}: {package} is in {EXTRA[package]!r}, not {guard!r}"
            elif not ((package == "gymnasium" and imports_envs) or (name, scope) in COVERED):
                unguarded.append(f"{name}: {scope or 'module'}: {package}")
    assert unguarded == []
    assert {"gymnasium", "stable_baselines3", "torch", "optax", "tqdm", "matplotlib", "PIL", "sympy"} <= seen


def test_the_extras_named_install_the_packages():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for package, extra in EXTRA.items():
        wanted = {"PIL": "matplotlib"}.get(package, package).replace("_", "-")  # pip's names
        assert any(re.match(rf"{wanted}\b", req.replace("_", "-")) for req in extras[extra]), (package, extra)


# -- imports at a module's top: a fresh interpreter without the package --------------------------

PROBE = """
import importlib, json
for name in sys.argv[1:]:
    try:
        importlib.import_module(name)
        print(json.dumps([name, None]))
    except ImportError as err:
        print(json.dumps([name, f"{type(err).__name__}: {err}"]))
"""
ENVS = message("the CabRide environments need gymnasium", "train")


def without(packages: list[str], *argv: str, code: str = PROBE) -> subprocess.CompletedProcess:
    """``python -c code *argv`` with ``packages`` not importable (``PROBE``: imports the modules named
    in ``argv``, printing each one's error)."""
    block = f"import sys; sys.modules.update(dict.fromkeys({packages!r}))\n"
    return subprocess.run(
        [sys.executable, "-c", block + code, *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )


@pytest.mark.parametrize(
    ("package", "expected"),
    [
        ("gymnasium", {"envs": ENVS, "envs.cabride": ENVS, "train.evaluate": ENVS}),
        ("stable_baselines3", {"envs.sb3": message("the SB3 adapter needs stable_baselines3", "train")}),
        (
            "optax",
            {
                "train.optim": message("gradient fitting needs optax", "train"),
                "train.fit_gain": message("gradient fitting needs optax", "train"),
                "train.mpc": message("the MPC controller needs optax", "train"),
                "train.shac": message("SHAC training needs optax", "train"),
            },
        ),
    ],
)
def test_importing_without_the_extra_names_it(package, expected):
    proc = without([package], *expected)
    assert proc.returncode == 0, proc.stderr
    got = dict(json.loads(line) for line in proc.stdout.splitlines())
    assert got == {name: f"ModuleNotFoundError: {text}" for name, text in expected.items()}


def test_import_envs_without_gymnasium_ends_in_one_line():
    proc = without(["gymnasium"], code="import envs")
    assert proc.returncode == 1
    assert proc.stderr.splitlines()[-1] == f"ModuleNotFoundError: {ENVS}"
    assert proc.stderr.count("Traceback") == 1  # (no "during handling of the above exception")


@pytest.mark.parametrize("package", ["matplotlib", "PIL"])
def test_render_command_without_plot_is_one_line_exit_2(package, tmp_path):
    run = "import runpy; runpy.run_module('envs.render', run_name='__main__', alter_sys=True)"
    proc = without([package], str(tmp_path / "frame.png"), code=run)
    assert proc.returncode == 2
    assert proc.stderr == f"python -m envs.render: error: {message('rendering needs matplotlib', 'plot')}\n"
    assert proc.stdout == "" and not list(tmp_path.iterdir())


# -- imports inside a function: this process, the package hidden for the test -------------------


def hide(monkeypatch, package: str) -> None:
    """``package`` and its loaded submodules unimportable until the test ends."""
    for name in {package, *(n for n in sys.modules if n.startswith(package + "."))}:
        monkeypatch.setitem(sys.modules, name, None)


CALLS = [  # (package hidden, module:function whose call reaches its import, its arguments, what needs it)
    ("matplotlib", "vehjax.plot:frf_figure", lambda t: ([1.0], [1.0], "road.fl", "cab.az", t / "f.png"), "plotting"),
    ("matplotlib", "envs.render:Renderer", lambda t: (None, None, None), "rendering"),
    ("matplotlib", "train.curves:figure", lambda t: ([], t / "c.png"), "plotting"),
    ("matplotlib", "train.evaluate:plots", lambda t: (None, None, None, t, None), "plotting"),
    ("stable_baselines3", "train.policy_files:trained_ppo", lambda t: (t, None, (1,)), "loading a PPO policy"),
    ("stable_baselines3", "train.evaluate:LearnedPolicy", lambda t: (t / "p.zip",), "evaluating a policy file"),
    ("stable_baselines3", "train.ppo:make_env", lambda t: ({}, 0), "PPO and SAC training"),
    ("stable_baselines3", "train.shac:save_sb3", lambda t: (t, *[None] * 4, 0.99, None, 0), "saving policy.zip"),
    ("stable_baselines3", "train.__main__:main", lambda t: (["--out", str(t / "run")],), "training"),
    ("torch", "train.shac:load_start", lambda t: (t, None), "--init-from"),
    ("torch", "train.bench:bench_learn", lambda t: (types.SimpleNamespace(quick=False),), "the training benchmark"),
]


@pytest.mark.parametrize(("package", "target", "args", "what"), CALLS, ids=[c[1] for c in CALLS])
def test_calling_without_the_extra_names_it(package, target, args, what, monkeypatch, tmp_path):
    module, function = target.split(":")
    function = getattr(import_module(module), function)
    hide(monkeypatch, package)
    with pytest.raises(ModuleNotFoundError) as err:
        function(*args(tmp_path))
    assert str(err.value) == message(f"{what} needs {package}", EXTRA[package])
