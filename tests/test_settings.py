"""The trainers' typed settings, their one resolver (environment, profile, resume), the path-keyed
checkpoints, and the layout the trainers keep (one networks module, short functions). Nothing here
compiles a simulator: the trainers themselves are tests/test_shac.py's and tests/test_train.py's."""

from __future__ import annotations

import ast
import json
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from train import checkpoints, ppo, shac
from train.common import LQG_FITTED, LQG_FITTED_FLEET, fitted_weights
from train.settings import PpoSettings, ShacSettings, resolve

ROOT = Path(__file__).resolve().parents[1]


# -- typed settings -----------------------------------------------------------------------------------


def test_an_unknown_setting_is_a_one_line_error_naming_the_valid_ones():
    """A typo in a profile's, a run.json's or a caller's settings is refused, not defaulted."""
    quick = shac.PROFILES["quick"]
    for make in (
        lambda: quick.replace(horizn=20),
        lambda: ShacSettings.of({**quick.as_dict(), "horizn": 20}),
        lambda: shac.Trainer(None, {**quick.as_dict(), "horizn": 20}),  # (refused before the config is read)
        lambda: PpoSettings.of({**ppo.PROFILES["quick"].as_dict(), "learning_rat": 1e-3}),
    ):
        with pytest.raises(ValueError) as err:
            make()
        message = str(err.value)
        assert "\n" not in message and "unknown setting" in message, message
        assert ("'horizn'" in message and "horizon" in message) or ("'learning_rat'" in message), message
        assert "(valid: " in message
    with pytest.raises(ValueError, match=r"^ShacSettings: missing setting 'iterations'$"):
        ShacSettings.of({k: v for k, v in quick.as_dict().items() if k != "iterations"})


def test_settings_are_frozen_and_read_as_before():
    quick = shac.PROFILES["quick"]
    with pytest.raises(AttributeError):
        quick.horizon = 20  # (frozen)
    assert quick["num_envs"] == quick.num_envs == 128 and dict(quick)["eval_every"] == 25  # (train.bench indexes them)
    assert shac.PROFILES["full"].net == (128, 128) and ShacSettings.of({**quick.as_dict(), "net": [8, 8]}).net == (8, 8)
    # run.json's settings: as they were written before the settings were typed
    assert list(quick.record()) == [
        *("iterations", "num_envs", "horizon", "gamma", "lam", "actor_lr", "critic_lr", "lr_end", "max_grad_norm"),
        *("critic_iters", "critic_minibatches", "target_alpha", "critic_obs", "net", "eval_every", "eval_roads"),
    ]
    assert quick.replace(critic_warmup=3).record()["critic_warmup"] == 3
    assert list(ppo.PROFILES["quick"].record())[-2:] == ["reward_scale", "env"]


# -- the resolver -----------------------------------------------------------------------------------


def _resolve(algorithm, tmp_path, **kw):
    args = dict(profile="quick", out=tmp_path, resume=False, seed=0, env_id=None, env_options={}, options={})
    return resolve(algorithm, **{**args, **kw})


def test_one_resolver_gives_both_trainers_the_environment(tmp_path):
    """The variant's options under the profile's under the given ones; the profile's fitted gain
    the variant's file, with the weights its fit started from; the same for PPO and SHAC."""
    for algorithm in (ppo.ALGORITHM, shac.ALGORITHM):
        run = _resolve(algorithm, tmp_path, env_id="CabRideFleet-v0", env_options={"residual_scale": 2.0})
        env = run.settings.env
        assert env["fleet"] == "default" and env["observation"] == "estimated" and env["residual_scale"] == 2.0
        assert env["lqg_gain"] == str(LQG_FITTED_FLEET) and env["lqg_weights"] == fitted_weights(LQG_FITTED_FLEET)
        assert _resolve(algorithm, tmp_path).settings.env["lqg_gain"] == str(LQG_FITTED)
    damping = _resolve(ppo.ALGORITHM, tmp_path, env_options={"action": "damping"}).settings.env
    assert "lqg_gain" not in damping and "lqg_weights" not in damping  # (the profile's gain is its residual's)
    assert _resolve(shac.ALGORITHM, tmp_path, options={"num_envs": 8}).settings.num_envs == 8


def _a_run(tmp_path, algorithm, settings: dict, env: dict) -> Path:
    """A run folder as ``algorithm``'s trainer leaves it (its checkpoint a stand-in: not read here)."""
    (tmp_path / algorithm.checkpoint).write_bytes(b"")
    run = {"profile": "quick", "algo": algorithm.name, "seed": 3, "settings": settings}
    run.update({"settings_env": env} if algorithm is shac.ALGORITHM else {"env": env})
    (tmp_path / "run.json").write_text(json.dumps(run))
    return tmp_path


def test_resume_takes_the_runs_settings_and_refuses_others(tmp_path):
    quick = shac.PROFILES["quick"]
    out = _a_run(tmp_path, shac.ALGORITHM, quick.replace(num_envs=8, iterations=9).record(), {"duration": 2.0})
    run = _resolve(shac.ALGORITHM, out, resume=True)
    assert (run.settings.num_envs, run.settings.iterations, run.seed) == (8, 9, 3)  # the run's, seed included
    assert run.settings.env == {"duration": 2.0}
    for kw, message in (
        (dict(options={"num_envs": 16}), "--resume: --num-envs 16 (the run has 8): the checkpoint was trained with"),
        (
            dict(env_options={"duration": 1.0}),
            "--resume: --duration 1.0 (the run has 2.0): the checkpoint was trained on",
        ),
        (dict(env_id="CabRideFleet-v0"), "--resume: --fleet default (the run has ), --accel-noise"),
    ):
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            _resolve(shac.ALGORITHM, out, resume=True, **kw)
    # a run.json whose settings hold a key the trainer has not: refused by name, not dropped
    _a_run(tmp_path, shac.ALGORITHM, {**quick.record(), "horizn": 20}, {})
    with pytest.raises(ValueError, match=r"run.json: unknown setting 'horizn' \(valid: iterations, "):
        _resolve(shac.ALGORITHM, out, resume=True)
    # PPO: the environment, the environments' number and the reward scaling the run's; the steps the command's
    ppo_run = ppo.PROFILES["quick"].replace(num_envs=4, timesteps=512).record()
    _a_run(tmp_path, ppo.ALGORITHM, ppo_run, {"history": 1})
    run = _resolve(ppo.ALGORITHM, out, resume=True, options={"timesteps": 1024})
    assert (run.settings.num_envs, run.settings.timesteps, run.settings.env["history"], run.seed) == (4, 1024, 1, 0)
    with pytest.raises(ValueError, match=r"--resume: --gamma 0.9 \(the run has 0.98\)"):
        _resolve(ppo.ALGORITHM, out, resume=True, options={"gamma": 0.9})
    with pytest.raises(ValueError, match="--resume: no checkpoint in"):
        _resolve(ppo.ALGORITHM, tmp_path / "nothing", resume=True)


# -- checkpoints --------------------------------------------------------------------------------------


class State(NamedTuple):
    weights: list
    count: jnp.ndarray


class Renamed(NamedTuple):
    weights: list
    steps: jnp.ndarray


class Reordered(NamedTuple):
    count: jnp.ndarray
    weights: list


def test_a_checkpoint_is_read_by_field_and_refuses_another_layout(tmp_path):
    weights = [(jnp.ones((2, 3)), jnp.zeros(3))]
    path = tmp_path / "checkpoint.npz"
    checkpoints.save(path, {"state": State(weights, jnp.int32(7))}, {"note": "x"})
    tree, extra = checkpoints.load(path, {"state": State(weights, jnp.int32(0))})
    assert extra == {"note": "x"} and int(tree["state"].count) == 7 and tree["state"].count.dtype == jnp.int32
    np.testing.assert_array_equal(tree["state"].weights[0][0], np.ones((2, 3)))
    assert not list(tmp_path.glob(".*tmp*"))  # (written atomically)
    for like, match in (
        (Renamed(weights, jnp.int32(0)), r"its field \['state'\].count is not this trainer's \(which has .*steps"),
        (
            Reordered(jnp.int32(0), weights),
            r"field \['state'\].weights\[0\]\[0\] stands where .* has \['state'\].count",
        ),
        (State([(jnp.ones((3, 3)), jnp.zeros(3))], jnp.int32(0)), r"weights\[0\]\[0\] is float32\[2, 3\], .*\[3, 3\]"),
        (State(weights, jnp.float32(0)), r"field \['state'\].count is int32\[\], this trainer's state has float32"),
    ):
        with pytest.raises(ValueError, match=match) as err:
            checkpoints.load(path, {"state": like})
        assert "\n" not in str(err.value)
    np.savez(tmp_path / "old.npz", extra=np.asarray("{}"), leaf0=np.ones((2, 3)), leaf1=np.zeros(3), leaf2=np.int32(7))
    with pytest.raises(ValueError, match=r"old.npz: written by an older vehjax: .*stored by position"):
        checkpoints.load(tmp_path / "old.npz", {"state": State(weights, jnp.int32(0))})
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz: not a checkpoint"):
        checkpoints.load(tmp_path / "junk.npz", {"state": State(weights, jnp.int32(0))})


# -- the layout -----------------------------------------------------------------------------------


TRAINERS = ("__main__", "ppo", "shac", "settings", "networks", "checkpoints", "common", "policy_files")


def _functions(name: str):
    path = ROOT / "train" / f"{name}.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.end_lineno - node.lineno + 1


def test_the_trainers_functions_are_short():
    """``python -m train``'s dispatcher under 80 lines, and no function of the trainers' modules over 100."""
    assert dict(_functions("__main__"))["main"] < 80
    long = [f"train/{m}.py:{f} {n}" for m in TRAINERS for f, n in _functions(m) if n > 100]
    assert long == []


def test_the_networks_and_the_resolution_exist_once():
    """The MLP, the normaliser and the SB3 conversion are defined in train/networks.py alone; the
    trainers resolve their environment through train.settings.resolve."""
    names, defined = ("mlp", "mlp_init", "normalise", "from_sb3", "to_sb3"), {}
    for path in sorted((ROOT / "train").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef) and node.name in names:
                defined.setdefault(node.name, []).append(path.name)
    assert defined == {name: ["networks.py"] for name in names}
    for name in ("ppo", "shac"):
        text = (ROOT / "train" / f"{name}.py").read_text()
        assert "resolve(" in text and "fitted_gain_file" not in text and "resolve_run_gain" not in text, name
