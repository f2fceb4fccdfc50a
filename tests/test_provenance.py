"""Provenance: every tuned or fitted file records the model (its file's sha256) and the variant it
was made for, and loading it for another is a one-line error naming the file; a trained run keeps a
copy of its base gain, so refitting the shipped gain never changes an existing policy."""

import hashlib
import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from envs import VARIANTS, core
from envs.cabride import make_config
from train import common
from train.common import (
    BASE_GAIN,
    FLEET_BASELINES,
    LQG_FITTED,
    LQG_FITTED_FLEET,
    LQG_PREVIEW_FITTED,
    TUNED_BASELINES,
    check_provenance,
    fitted_gain_file,
    keep_base_gain,
    model_sha256,
    provenance,
    resolve_run_gain,
    tuned_controllers,
)

# truck48 without its bump stops (as tests/test_train.py's pipeline: quicker to build)
LINEAR = str(Path(__file__).parents[1] / "examples" / "sysid_truck48" / "truck48_linear.toml")
ESTIMATED = dict(observation="estimated", action="lqg_residual", duration=0.2)


def _one_line_error(match: str, call, *args):
    with pytest.raises(ValueError, match=match) as err:
        call(*args)
    assert "\n" not in str(err.value), str(err.value)
    return str(err.value)


def _gain_file(path: Path, config, K) -> Path:
    """A train.fit_gain file for ``config``'s model and variant with gain ``K``."""
    path.write_text(json.dumps({**provenance(config), "K": np.asarray(K).tolist(), "lqg_weights": [3.0, 0.4]}))
    return path


@pytest.fixture(scope="module")
def other_truck(tmp_path_factory) -> str:
    """The linear truck with one mass changed: another truck whose LQG's K has the same shape."""
    text = Path(LINEAR).read_text()
    assert "mass = 1300.0" in text
    path = tmp_path_factory.mktemp("other") / "other_truck.toml"
    path.write_text(text.replace("mass = 1300.0", "mass = 1400.0", 1))
    return str(path)


def test_the_model_hash_is_of_the_files_bytes_a_preset_by_its_file():
    preset = (resources.files("vehjax") / "presets" / "truck48.toml").read_bytes()
    assert model_sha256("truck48") == hashlib.sha256(preset).hexdigest()
    assert model_sha256(str(resources.files("vehjax") / "presets" / "truck48.toml")) == model_sha256("truck48")
    assert model_sha256(LINEAR) == hashlib.sha256(Path(LINEAR).read_bytes()).hexdigest() != model_sha256("truck48")
    _one_line_error("no-such-truck: no such model file or preset", model_sha256, "no-such-truck")
    record = provenance(make_config(**VARIANTS["CabRidePreview-v0"]))
    assert record["model"] == "truck48" and record["model_sha256"] == model_sha256("truck48")
    assert set(record["variant"]) == set(common.ENV_OPTIONS) - {"model"}
    assert record["variant"]["preview"] == list(VARIANTS["CabRidePreview-v0"]["preview"])  # (JSON values)
    assert json.loads(json.dumps(record)) == record


def test_the_shipped_files_record_what_they_were_made_for():
    """Each shipped file loads for its own variant (the fleet's serve the preview variant too: made
    without a preview, their controllers are blind to it) and for no other."""
    own = {
        TUNED_BASELINES: ["CabRide-v0"],
        LQG_FITTED: ["CabRide-v0"],
        FLEET_BASELINES: ["CabRideFleet-v0", "CabRidePreview-v0"],
        LQG_FITTED_FLEET: ["CabRideFleet-v0", "CabRidePreview-v0"],
        LQG_PREVIEW_FITTED: ["CabRidePreview-v0"],
    }
    for path, variants in own.items():
        saved = json.loads(path.read_text())
        assert saved["model"] == "truck48" and saved["model_sha256"] == model_sha256("truck48"), path
        for env_id in VARIANTS:
            config = make_config(**VARIANTS[env_id])
            what = "tuned" if "controllers" in saved else "fitted"
            if env_id in variants:
                check_provenance(path, saved, config, what)
            else:
                _one_line_error(f"{path.name}: {what} on ", check_provenance, path, saved, config, what)


def test_a_gain_file_for_another_model_is_a_one_line_error(tmp_path, other_truck):
    """A gain fitted for one truck, given to an environment on another truck whose K has the same
    shape (the check once was the shape alone), is refused by the environment, by the registry's
    loader and by the trainers' choice of the shipped gain; so is an edited model file under the
    same name, and a file that records nothing."""
    from train.registry import fitted_arrays

    K = np.asarray(json.loads(LQG_FITTED.read_text())["K"])
    gain = _gain_file(tmp_path / "linear_gain.json", make_config(model=LINEAR), K)
    config = make_config(model=other_truck, lqg_gain=str(gain), **ESTIMATED)
    err = _one_line_error(r"linear_gain.json: fitted for model .*truck48_linear.toml \(sha256 ", core.make, config)
    assert f"this environment has model {other_truck}" in err and "python -m train.fit_gain --model" in err
    _, spec, params = core.make_cached(make_config(model=other_truck, **ESTIMATED))
    _one_line_error("linear_gain.json: fitted for model", fitted_arrays, spec, params, gain)
    assert fitted_arrays(spec, params, _gain_file(tmp_path / "own.json", spec.config, K))["K"].shape == K.shape
    # the shipped gains are truck48's: another truck has none (a copy of the preset's file has them)
    _one_line_error(r"no shipped fitted gain for model .*other_truck.toml", fitted_gain_file, {"model": other_truck})
    assert fitted_gain_file({"model": str(resources.files("vehjax") / "presets" / "truck48.toml")}) == LQG_FITTED
    # the same file name, its content edited since the fit
    edited = tmp_path / "edited.toml"
    edited.write_text(Path(LINEAR).read_text())
    record = {**provenance(make_config(model=str(edited))), "K": K.tolist(), "lqg_weights": [3.0, 0.4]}
    edited.write_text(edited.read_text().replace("mass = 1300.0", "mass = 1301.0", 1))
    _one_line_error(
        r"g.json: fitted for model .*edited.toml \(sha256 \w+\), this .*edited.toml \(",
        check_provenance,
        "g.json",
        record,
        make_config(model=str(edited)),
        "fitted",
    )
    old = tmp_path / "old.json"  # (a file of before the record: what it was fitted for is unknown)
    old.write_text(json.dumps({"K": K.tolist(), "lqg_weights": [3.0, 0.4]}))
    _one_line_error(
        "old.json: records no model and variant it was fitted for",
        core.load_lqg_gain,
        old,
        K.shape,
        "K",
        make_config(model=LINEAR),
    )


def test_a_tuned_file_for_another_variant_is_a_one_line_error():
    """The tuned baselines of CabRide-v0 on a fleet with sensor noise, and the fleet's without
    them, are refused naming the file and the fields that differ; unchecked without a config."""
    fleet = make_config(**VARIANTS["CabRideFleet-v0"])
    err = _one_line_error(
        r"tuned_baselines.json: tuned on fleet='', accel_noise=0.0", tuned_controllers, TUNED_BASELINES, fleet
    )
    assert "this environment has fleet='default'" in err
    _one_line_error(
        r"tuned_baselines_fleet.json: tuned on fleet='default'", tuned_controllers, FLEET_BASELINES, make_config()
    )
    assert tuned_controllers(FLEET_BASELINES, fleet) == tuned_controllers(FLEET_BASELINES)
    _one_line_error(
        "tuned_baselines.json: tuned for model truck48", tuned_controllers, TUNED_BASELINES, make_config(model=LINEAR)
    )
    _one_line_error(
        "tuned_baselines.json: tuned for model truck48",
        common.tuned_lqg_weights,
        TUNED_BASELINES,
        make_config(model=LINEAR),
    )
    gains = tuned_controllers(TUNED_BASELINES)["lqg"]["gains"]  # (one objective: the LQG's tuned gains)
    assert common.tuned_lqg_weights() == [gains["stroke_weight"], gains["force_weight"]]


def test_a_run_folder_is_self_contained(tmp_path, monkeypatch):
    """The trainer's run folder keeps a copy of the base gain (run.json names it relative to the
    run): refitting the file it was trained on, here overwriting it with another K, leaves the
    policy's evaluation environment (its LQG's K) as it was; moving the folder keeps it too.
    run.json files of before (an absolute path) keep working; a gain file that is not there is
    named as missing."""
    K = np.asarray(json.loads(LQG_FITTED.read_text())["K"])
    original = _gain_file(tmp_path / "fitted.json", make_config(model=LINEAR), K)
    env = {"model": LINEAR, **ESTIMATED, "lqg_gain": str(original), "lqg_weights": [3.0, 0.4]}
    run = tmp_path / "run"
    kept = keep_base_gain(run, env)
    assert kept == {**env, "lqg_gain": BASE_GAIN} and (run / BASE_GAIN).read_bytes() == original.read_bytes()
    (run / "run.json").write_text(json.dumps({"env": kept}))
    assert keep_base_gain(run, resolve_run_gain(run, kept)) == kept  # (resumed: the run's copy, not copied again)
    assert not list(run.glob(".*tmp*"))

    def evaluation_K(folder: Path) -> np.ndarray:
        """The K of the LQG the policy's residual adds to, in the environment the evaluation
        builds from the run folder's run.json (train.evaluate.LearnedPolicy's action options)."""
        saved = json.loads((folder / "run.json").read_text())["env"]
        options = resolve_run_gain(folder, saved)
        return np.asarray(core.make(make_config(**options))[1].lqg["K"])  # (built afresh: no cache)

    before = evaluation_K(run)
    np.testing.assert_allclose(before, K, rtol=1e-6)
    _gain_file(original, make_config(model=LINEAR), 1.5 * K)  # the refit
    np.testing.assert_array_equal(evaluation_K(run), before)
    moved = run.rename(tmp_path / "moved")
    np.testing.assert_array_equal(evaluation_K(moved), before)
    # a run.json of before: its gain by an absolute path (the refit file, now) and cwd-relative paths, as they were
    old = {**env, "lqg_gain": str(original)}
    assert resolve_run_gain(moved, old) == old
    (tmp_path / "x.json").write_text("{}")
    monkeypatch.chdir(tmp_path)
    assert resolve_run_gain(moved, {**env, "lqg_gain": "x.json"})["lqg_gain"] == "x.json"
    # a gain file that is not there (an old run's path on another machine, the folder's copy left behind) is missing
    with pytest.raises(ValueError, match=f"^y.json: missing \\(the base gain file that {moved}/run.json names\\)$"):
        resolve_run_gain(moved, {**env, "lqg_gain": "y.json"})
    (moved / BASE_GAIN).rename(tmp_path / "kept.json")
    with pytest.raises(ValueError, match=f"^{moved}/{BASE_GAIN}: missing"):
        resolve_run_gain(moved, kept)
    (tmp_path / "kept.json").rename(moved / BASE_GAIN)
    assert resolve_run_gain(moved, {"action": "damping"}) == {"action": "damping"}
    assert keep_base_gain(tmp_path / "plain", {"action": "damping"}) == {"action": "damping"}
    np.testing.assert_allclose(np.asarray(core.make(make_config(**old))[1].lqg["K"]), 1.5 * K, rtol=1e-6)


def test_the_evaluation_reads_the_runs_own_copy(tmp_path):
    """``train.evaluate.LearnedPolicy``: a run.json naming the run's copy gives the evaluation that
    copy's path (from anywhere the folder lies)."""
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3 import PPO

    from train.evaluate import LearnedPolicy
    from train.policy_files import policy_arrays

    class Box(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    run = tmp_path / "run"
    run.mkdir()
    algo = PPO("MlpPolicy", Box(), n_steps=8, batch_size=8, device="cpu")
    np.savez(run / "policy.npz", **policy_arrays(algo.policy))  # (the data-only file train.evaluate reads)
    original = tmp_path / "fitted.json"
    original.write_text("{}")
    env = keep_base_gain(run, {"action": "lqg_residual", "lqg_gain": str(original), "lqg_weights": [3.0, 0.4]})
    (run / "run.json").write_text(json.dumps({"env": {**env, "observation": "estimated"}}))
    moved = run.rename(tmp_path / "moved")
    policy = LearnedPolicy(moved / "policy.zip")
    assert policy.action_options["lqg_gain"] == str(moved / BASE_GAIN)
