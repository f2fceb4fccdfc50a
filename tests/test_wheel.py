"""A non-editable install, as an index would serve it: the wheel holds every data file the code
reads beside its modules and the licence, and the README's console examples run from that install
(in a fresh virtual environment that sees this one's dependencies but not its checkout), as do the
tests that run the console script, with the environment's python and its bin/ not on PATH."""

import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest
from test_readme import ROOT, examples, run_console

PACKAGES = ("vehjax", "envs", "train")


def tracked() -> list[str]:
    """The repository's tracked files (paths relative to its root)."""
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return out.splitlines()


def tracked_data_files() -> list[str]:
    """The tracked files under the packages that are not Python modules."""
    return [f for f in tracked() if f.split("/")[0] in PACKAGES and not f.endswith(".py")]


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """``(wheel, build output)``: the wheel of the work tree's tracked files, built in a copy of them
    (an in-tree build would reuse the checkout's ``build/``, whose stale modules would go into the
    wheel)."""
    source, dist = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("dist")
    for name in tracked():
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    proc = subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(dist), str(source)],
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
    )
    (path,) = dist.glob("vehjax-*.whl")
    return path, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def wheel(build):
    return build[0]


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory):
    """The bin/ of a fresh virtual environment with the wheel installed. It sees this environment's
    packages, by a .pth file of this interpreter's import path less the checkout (the base
    interpreter's, which ``system_site_packages`` gives, need not have them), but not its checkout."""
    env_dir = tmp_path_factory.mktemp("venv")
    venv.create(env_dir)  # (no pip of its own: this environment's installs the wheel)
    (site_packages,) = env_dir.glob("lib/python*/site-packages")
    ours = [p for p in sys.path if p and Path(p).is_dir() and not Path(p).resolve().is_relative_to(ROOT)]
    (site_packages / "this-environment.pth").write_text("".join(f"{p}\n" for p in ours))
    bin_dir = env_dir / "bin"
    subprocess.run(
        [bin_dir / "python", "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    return bin_dir


@pytest.mark.slow
def test_the_wheel_holds_every_data_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    data = tracked_data_files()
    assert "train/lqg_fitted.json" in data and "vehjax/presets/truck48.toml" in data
    missing = [f for f in data if f not in names]
    assert not missing, f"not in the wheel: {missing}"


@pytest.mark.slow
def test_the_wheel_carries_the_licence_and_the_build_warns_of_none(build):
    wheel, output = build
    warned = [line for line in output.splitlines() if "licen" in line.lower() and not line.startswith("adding ")]
    assert warned == [], output  # (a licence table, a license-files pattern matching no file)
    info = "-".join(wheel.name.split("-")[:2]) + ".dist-info"  # vehjax-<version>.dist-info
    with zipfile.ZipFile(wheel) as files:
        assert files.read(f"{info}/licenses/LICENSE") == (ROOT / "LICENSE").read_bytes()
        metadata = files.read(f"{info}/METADATA").decode().splitlines()
    assert "License-Expression: MIT" in metadata and "License-File: LICENSE" in metadata


@pytest.mark.slow
def test_front_page_runs_from_the_wheel(installed, tmp_path):
    bin_dir, env_dir = installed, installed.parent
    work = tmp_path / "work"  # away from the checkout, so nothing is imported from it
    work.mkdir()
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "VEHJAX_CACHE_DIR": str(tmp_path)}
    where = subprocess.run(
        [bin_dir / "python", "-c", "import vehjax, train; print(vehjax.__file__, train.__file__)"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert str(ROOT) not in where and str(env_dir) in where, where
    for param in examples("readme-console", [ROOT / "README.md"]):
        run_console(param.values[0]["code"], cwd=work, env=env)
    shipped = "from train import common; print(common.LQG_FITTED.exists(), common.TUNED_BASELINES.exists())"
    out = subprocess.run([bin_dir / "python", "-c", shipped], cwd=work, env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["True", "True"], out.stderr


@pytest.mark.slow
def test_the_console_tests_pass_without_activating(installed, tmp_path):
    """The README's test command run with the environment's python, not activated: the tests that
    run ``vehjax`` (by name, in a shell: the README's examples) find it beside that python."""
    tests = [
        "test_cli.py::test_console_script_runs_modes_truck48",
        "test_cli.py::test_a_closed_pipe_ends_quietly",
        "test_readme.py::test_console_example_prints_what_it_shows",
    ]
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env.update(PATH="/usr/bin:/bin", VEHJAX_CACHE_DIR=str(tmp_path))  # no vehjax script on it
    proc = subprocess.run(
        [installed / "python", "-m", "pytest", "-q", "-p", "no:cacheprovider", *(f"{ROOT}/tests/{t}" for t in tests)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "passed" in proc.stdout and "skipped" not in proc.stdout, proc.stdout
