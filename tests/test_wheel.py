"""A non-editable install, as an index would serve it: the wheel holds every data file the code
reads beside its modules, and the README's console examples run from that install (in a fresh
virtual environment that sees this one's dependencies but not its checkout)."""

import os
import shutil
import subprocess
import sys
import venv
import zipfile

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
def wheel(tmp_path_factory):
    """The wheel of the work tree's tracked files, built in a copy of them (an in-tree build would
    reuse the checkout's ``build/``, whose stale modules would go into the wheel)."""
    source, dist = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("dist")
    for name in tracked():
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(dist), str(source)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    (path,) = dist.glob("vehjax-*.whl")
    return path


@pytest.mark.slow
def test_the_wheel_holds_every_data_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    data = tracked_data_files()
    assert "train/lqg_fitted.json" in data and "vehjax/presets/truck48.toml" in data
    missing = [f for f in data if f not in names]
    assert not missing, f"not in the wheel: {missing}"


@pytest.mark.slow
def test_front_page_runs_from_the_wheel(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.create(env_dir, system_site_packages=True, with_pip=True)
    bin_dir = env_dir / "bin"
    subprocess.run(
        [bin_dir / "python", "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)],
        check=True,
        capture_output=True,
        timeout=600,
    )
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
