"""The `vehjax` command line: matrices and modes, text and JSON, errors."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

import vehjax
from vehjax.cli import main


def run_json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_matrices_json_matches_assemble(capsys):
    out = run_json(capsys, ["matrices", "cabframe12", "--json"])
    model = vehjax.load_model("cabframe12")
    assert out["dofs"] == list(model.dofs)
    for name, A in zip("MCK", vehjax.assemble(model)):
        np.testing.assert_array_equal(np.array(out[name]), A)


def test_modes_json_schema_and_order(capsys):
    out = run_json(capsys, ["modes", "truck48", "--json"])
    keys = {"dofs", "mode", "natural_frequency_hz", "mode_shapes", "damped_frequency_hz", "damping_ratio", "energy"}
    assert set(out) == keys and out["mode"] == list(range(1, 49))
    f = np.array(out["natural_frequency_hz"])
    assert len(f) == 48 and np.all(np.diff(f) >= 0)
    assert np.array(out["mode_shapes"]).shape == (48, 48) and np.array(out["energy"]).shape == (48, 48)
    np.testing.assert_allclose(f, vehjax.modes(vehjax.load_model("truck48")).natural_frequency_hz)


def test_modes_table(capsys):
    assert main(["modes", "cab6"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:4] == ["mode", "f_n", "[Hz]", "f_d"]
    assert len(lines) == 7 and "% cab." in lines[1]
    result = vehjax.modes(vehjax.load_model("cab6"))
    for n in range(1, 7):  # one numbering: the table's mode n is the API's describe(n)
        assert lines[n].split()[0] == str(n) and lines[n].endswith(result.describe(n))


def test_eom_json_gives_each_rows_text_and_latex(capsys):
    assert main(["eom", "cab6", "--dof", "cab.z", "--dof", "cab.roll"]) == 0
    text = capsys.readouterr().out.splitlines()
    assert main(["eom", "cab6", "--dof", "cab.z", "--dof", "cab.roll", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["symbolic"] is False and [e["dof"] for e in out["equations"]] == ["cab.z", "cab.roll"]
    assert [e["text"] for e in out["equations"]] == text
    assert all(e["latex"].startswith("\\begin{align*}") for e in out["equations"])


def test_model_file_path(tmp_path, capsys):
    path = tmp_path / "my cab.toml"
    shutil.copy(_preset_path("cab6"), path)
    out = run_json(capsys, ["matrices", str(path), "--json"])
    assert len(out["dofs"]) == 6


def _preset_path(name):
    from importlib import resources

    return str(resources.files("vehjax") / "presets" / f"{name}.toml")


def test_error_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[body]]\nname = "cab"\nmass = -1\ncg = [0, 0, 0]\ninertia = [1, 1, 1]\n')
    assert main(["modes", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.toml" in err and "body[0] 'cab'" in err and "mass" in err


@pytest.mark.skipif(shutil.which("vehjax") is None, reason="console script not installed")
def test_console_script_runs_modes_truck48():
    proc = subprocess.run(["vehjax", "modes", "truck48"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "rigid-body mode" in proc.stdout and len(proc.stdout.splitlines()) == 49
    proc = subprocess.run(
        [sys.executable, "-m", "vehjax", "modes", "no_such_model"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


# every `python -m` entry point of the repository (and the `vehjax` script)
ENTRY_POINTS = [
    "vehjax",
    "vehjax.bench",
    "envs.render",
    "train",
    "train.evaluate",
    "train.fit_gain",
    "train.tune_baselines",
    "train.bench",
    "train.curves",
]


@pytest.mark.parametrize("module", ENTRY_POINTS)
def test_help_runs_nothing(module, tmp_path):
    """``--help`` prints its usage and exits 0 at once, writing nothing (no episode, no file)."""
    proc = subprocess.run(
        [sys.executable, "-m", module, "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: ") and not proc.stderr, proc.stderr
    assert not list(tmp_path.iterdir())


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"vehjax {vehjax.__version__} (jax ")


def test_a_closed_pipe_ends_quietly():
    """``vehjax matrices truck48 | head -1``: the reader stops early; no error, no traceback."""
    proc = subprocess.Popen(["vehjax", "matrices", "truck48"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout.readline().startswith(b"M (48x48)")
    proc.stdout.close()
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 141 and err == b"", err


@pytest.mark.slow
def test_compile_cache_directory_and_switch(tmp_path):
    """``vehjax`` commands cache their compilations in $VEHJAX_CACHE_DIR; VEHJAX_COMPILE_CACHE=0
    turns that off (vehjax.compile_cache; the start-up time it saves is a benchmark row)."""
    import os

    cache = tmp_path / "cache"
    env = {**os.environ, "VEHJAX_CACHE_DIR": str(cache), "VEHJAX_COMPILE_CACHE": "1"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = ["vehjax", "simulate", "truck48", "--road", "C", "--speed", "60", "--duration", "1"]
    off = subprocess.run(cmd, env={**env, "VEHJAX_COMPILE_CACHE": "0"}, capture_output=True, text=True, timeout=300)
    assert off.returncode == 0, off.stderr
    assert not cache.exists()
    on = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert on.returncode == 0, on.stderr
    assert on.stdout == off.stdout
    assert len(list(cache.iterdir())) > 0


@pytest.mark.parametrize(
    ("module", "default"),
    [("train.fit_gain", "runs/lqg_fitted.json"), ("train.tune_baselines", "runs/tuned_baselines.json")],
)
def test_tools_write_under_runs_by_default(module, default):
    """By default the tools write beside the runs, never over the files the repository ships."""
    proc = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
    assert f"default {default}" in " ".join(proc.stdout.split()), proc.stdout
