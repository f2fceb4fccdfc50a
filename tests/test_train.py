"""Training end to end on a tiny budget, checkpoint resume, evaluation JSON, the bound."""

import contextlib
import dataclasses
import io
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from train import registry
from train.__main__ import main as train_main
from train.common import LQG_FITTED as FITTED
from train.common import TUNED_BASELINES as DEFAULT_OUT
from train.evaluate import main as evaluate_main
from train.evaluate import parse_seeds

# the training pipeline's tests run on truck48 without its bump stops (the sysid example's file, which
# test_bumpstop checks is exactly that): what they check is the pipeline (options, files,
# checkpoints, the evaluation's rows), which compiles about 2.4 times faster on the linear truck;
# the stops in CabRide are tested in test_bumpstop_sim, PPO on the preset in test_rollout
LINEAR = str(Path(__file__).parents[1] / "examples" / "sysid_truck48" / "truck48_linear.toml")
TINY = ["--timesteps", "512", "--num-envs", "4", "--duration", "0.5", "--no-progress", "--seed", "1"]
TINY += ["--model", LINEAR, "--history", "1"]


@pytest.fixture(scope="module")
def linear_files(tmp_path_factory) -> dict:
    """The shipped fitted gain and tuned baselines relabelled for the linear truck (the same shapes;
    these tests check the pipeline's plumbing, not the gains, and a file made for another truck
    is refused: tests/test_provenance.py): ``{"gain": path, "baselines": path}``."""
    from envs.cabride import make_config
    from train.common import provenance

    folder = tmp_path_factory.mktemp("linear_files")
    record = provenance(make_config(model=LINEAR))
    files = {}
    for key, source in (("gain", FITTED), ("baselines", DEFAULT_OUT)):
        files[key] = str(folder / source.name)
        Path(files[key]).write_text(json.dumps({**json.loads(source.read_text()), **record}))
    return files


def linear_args(files: dict) -> list[str]:
    """train.evaluate's options for the linear truck's files (:func:`linear_files`)."""
    return ["--baselines", files["baselines"], "--fitted", files["gain"]]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, linear_files):
    out = tmp_path_factory.mktemp("run")
    log = io.StringIO()
    with contextlib.redirect_stderr(log):
        assert train_main(TINY + ["--lqg-gain", linear_files["gain"], "--out", str(out)]) == 0
    (out / "stderr.txt").write_text(log.getvalue())
    return out


def test_progress_is_plain_lines_off_a_terminal(trained):
    """Without a terminal (a log file; here a StringIO) training reports in lines as it goes."""
    lines = [line for line in (trained / "stderr.txt").read_text().splitlines() if line.startswith("ppo: ")]
    assert len(lines) >= 10, lines
    assert lines[-1].startswith("ppo: 512/512 steps (100 %)"), lines[-1]
    assert all("steps/s" in line for line in lines)


def test_progress_rate_of_slow_work_is_not_rounded_to_zero(monkeypatch):
    """An iteration every 2.5 s reads 0.4 iterations/s, not 0; fast work keeps whole numbers."""
    import train.common as common

    clock = iter([0.0, 0.0, 25.0, 0.0, 0.0, 1.0])  # (construction, start, report) twice
    monkeypatch.setattr(common.time, "perf_counter", lambda: next(clock))
    slow, fast = io.StringIO(), io.StringIO()
    progress = common.PlainProgress("shac", 100, "iterations", every=0.1, stream=slow)
    progress(0), progress(10)
    progress = common.PlainProgress("ppo", 100_000, "steps", every=0.5, stream=fast)
    progress(0), progress(50_000)
    assert slow.getvalue() == "shac: 10/100 iterations (10 %), 0.4 iterations/s, 3.8 min left\n"
    assert fast.getvalue() == "ppo: 50000/100000 steps (50 %), 50,000 steps/s, 0.0 min left\n"


def test_validation_is_logged_for_the_curves(trained):
    """PPO scores its policy on the validation roads as train.shac does (validation.csv): from the
    start, then as the steps pass, each cost finite and positive."""
    rows = (trained / "validation.csv").read_text().splitlines()
    assert rows[0] == "env_steps,wall_s,val_cost"
    steps, wall, cost = (np.array(c, float) for c in zip(*(r.split(",") for r in rows[1:])))
    assert steps[0] == 0 and steps[-1] == 512 and np.all(np.diff(steps) > 0) and np.all(np.diff(wall) >= 0)
    assert np.all(np.isfinite(cost) & (cost > 0))


def test_the_saved_policy_is_the_best_on_the_validation_roads(trained):
    """PPO's save rule is SHAC's: ``policy.zip`` is the policy best on the validation roads among
    those ``validation.csv`` scored (the start, as training goes, the end), recorded in run.json."""
    from envs import core
    from envs.cabride import make_config
    from train.common import VALIDATION_ROADS, VALIDATION_SEEDS, roads_by_seed, validation_cost
    from train.evaluate import LearnedPolicy

    rows = [r.split(",") for r in (trained / "validation.csv").read_text().splitlines()[1:]]
    costs = [float(r[2]) for r in rows]
    best = int(np.argmin(costs))
    run = json.loads((trained / "run.json").read_text())
    assert run["best_cost"] == pytest.approx(costs[best], rel=1e-5) and run["best_steps"] == int(rows[best][0])
    assert len(set(costs)) > 1  # (the policies scored differ: which one is kept matters)
    fields = {f.name for f in dataclasses.fields(core.CabRideConfig)} - {"action", "lqg_gain", "lqg_weights"}
    config = make_config(**{k: v for k, v in run["env"].items() if k in fields})
    c = LearnedPolicy(trained / "policy.zip").controller(config)  # (in its own environment: the residual's)
    roads = roads_by_seed(config, VALIDATION_SEEDS[:VALIDATION_ROADS])
    assert validation_cost(c.spec, c.params, c.policy, c.policy_params, roads) == pytest.approx(costs[best], rel=1e-4)


def test_training_writes_everything(trained, linear_files):
    for name in (
        "policy.zip",
        "vecnormalize.pkl",
        "checkpoint.zip",
        "checkpoint_vecnormalize.pkl",
        "progress.csv",
        "validation.csv",
        "best.zip",
        "best_vecnormalize.pkl",
        "run.json",
        "policy.npz",  # the data-only files train.evaluate and --init-from read (train.policy_files)
        "vecnormalize.npz",
        "best.npz",
        "best_vecnormalize.npz",
    ):
        assert (trained / name).exists(), name
    run = json.loads((trained / "run.json").read_text())
    assert (
        run["algo"] == "ppo" and run["env"]["duration"] == 0.5 and run["env"]["history"] == 1 and "train_minutes" in run
    )
    # the profiles train a residual on the LQG with the fitted gain, on the Kalman filter's estimates
    assert run["env"]["observation"] == "estimated" and run["settings"]["imitate"] == "lqg"
    assert run["env"]["action"] == "lqg_residual" and run["env"]["lqg_gain"] == "base_gain.json"
    # the run keeps its own copy of the base gain (a refit of the file never changes this policy)
    assert (trained / "base_gain.json").read_bytes() == Path(linear_files["gain"]).read_bytes()
    assert not list(trained.glob(".*tmp*"))  # atomic writes left no temporaries


def test_checkpoint_resumes(trained):
    from stable_baselines3 import PPO

    before = PPO.load(str(trained / "checkpoint.zip")).num_timesteps
    assert TINY[-2:] == ["--history", "1"]  # left out: --resume takes the environment from run.json
    assert train_main(TINY[:1] + ["1024"] + TINY[2:-2] + ["--out", str(trained), "--resume"]) == 0
    after = PPO.load(str(trained / "checkpoint.zip")).num_timesteps
    assert before >= 512 and after >= 1024 and after > before
    assert json.loads((trained / "run.json").read_text())["env"]["history"] == 1


def test_resume_on_another_environment_is_an_error(trained, capsys):
    assert train_main(TINY[:-1] + ["2", "--out", str(trained), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train: error: --resume: --history 2 (the run has 1)") and "\n" not in err
    assert train_main(TINY + ["--out", str(trained), "--resume", "--action", "damping"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train: error: --resume: --action damping (the run has lqg_residual)") and "\n" not in err


def test_bad_gamma_is_an_error(tmp_path, capsys):
    assert train_main(TINY + ["--out", str(tmp_path / "g"), "--gamma", "1.5"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "train: error: --gamma must be in (0, 1], got 1.5"
    assert not (tmp_path / "g").exists()  # nothing written


def test_resume_with_another_gamma_is_an_error(trained, capsys):
    assert train_main(TINY[:-2] + ["--out", str(trained), "--resume", "--gamma", "0.9"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train: error: --resume: --gamma 0.9 (the run has 0.98)") and "\n" not in err


def test_resume_without_checkpoint_is_an_error(tmp_path, capsys):
    assert train_main(TINY + ["--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


@pytest.fixture(scope="module")
def evaluated(trained, linear_files, tmp_path_factory):
    """``train.evaluate --json --plots`` of the trained policy on three roads, without the bound:
    ``(the printed JSON, the plots' folder)``."""
    plots = tmp_path_factory.mktemp("plots")
    args = [str(trained / "policy.zip"), "--seeds", "1000-1002", "--json", "--no-bound", "--duration", "1"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert evaluate_main(args + ["--plots", str(plots)] + linear_args(linear_files)) == 0
    return json.loads(printed.getvalue()), plots


@pytest.mark.slow
def test_evaluate_json_has_every_registered_row(evaluated, trained):
    """Every registered row that applies (no preview here; the bound is tests/test_protocol.py's)
    with the score, the Wk r.m.s. and the paired changes against lqg_fitted and tuned passive."""
    assert DEFAULT_OUT.exists()  # the tuned baselines ship with the repo
    out = evaluated[0]
    expected = set(registry.REGISTRY) - {"lqg_preview", "lqg_preview_fitted", "bound"}
    assert set(out["controllers"]) == {"policy"} | expected and len(out["roads"]) == 3 and out["n_roads"] == 3
    assert out["seeds"] == "1000-1002" and out["score"].startswith("episode cost")
    for name, c in out["controllers"].items():
        for key in ("score", "weighted_rms", "vdv", "max_stroke", "time_over_limit", "per_road", "roads"):
            assert key in c, (name, key)
        assert c["stop_contact"] == 0 and c["peak_stop_force"] == 0  # the linear truck has no stops
        if name != "lqg_fitted":
            change = c["vs_lqg_fitted"]["score"]  # a ratio of means, and its paired interval
            ref = out["controllers"]["lqg_fitted"]["per_road"]["score"][: c["roads"]]
            assert change["change"] == pytest.approx(100 * (np.mean(c["per_road"]["score"]) / np.mean(ref) - 1))
            assert change["ci95"][0] <= change["change"] <= change["ci95"][1]
    assert "vs_lqg_fitted" not in out["controllers"]["lqg_fitted"]
    assert out["controllers"]["policy"]["seeds"][0]["run"] == str(trained)
    classes = {r["road_class"] for r in out["roads"]}
    assert set(out["max_stroke_at_max_damping"]) == classes
    for c in out["controllers"].values():  # max stroke: per road, averaged like every figure; the worst road's too
        per_road = c["per_road"]["max_stroke"]
        assert c["max_stroke"] == pytest.approx(np.mean(per_road), rel=1e-6) and c["max_stroke_worst"] == max(per_road)
        assert (
            set(c["max_stroke_by_class"]) <= classes and max(c["max_stroke_by_class"].values()) == c["max_stroke_worst"]
        )


def test_one_row_of_several_training_seeds_is_one_environment(trained, tmp_path):
    """Policies of one row (a run per training seed, each with its own copy of the base gain) load
    together; one trained on another environment is refused by name."""
    import shutil

    from train.evaluate import load_policies

    runs = [shutil.copytree(trained, tmp_path / f"seed{i}") for i in range(2)]
    assert len(load_policies([r / "policy.zip" for r in runs])) == 2
    run = json.loads((runs[1] / "run.json").read_text())
    run["env"]["observation"] = "sensors"
    (runs[1] / "run.json").write_text(json.dumps(run))
    with pytest.raises(ValueError, match="seed1/policy.zip: trained on another environment or action"):
        load_policies([r / "policy.zip" for r in runs])


def test_evaluate_names_an_observation_mismatch(trained, tmp_path, capsys):
    """The evaluation env takes the policy's observation history from its run.json; a run.json that
    disagrees with the policy is a one-line error, exit status 2."""
    import shutil

    for name in ("policy.npz", "vecnormalize.npz", "base_gain.json"):
        shutil.copy(trained / name, tmp_path / name)
    run = json.loads((trained / "run.json").read_text())
    run["env"]["history"] = 0
    (tmp_path / "run.json").write_text(json.dumps(run))
    assert evaluate_main([str(tmp_path / "policy.zip"), "--seeds", "1000", "--no-bound", "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.startswith("evaluate: error:") and "policy observes (273,)" in err and "(139,)" in err and "\n" not in err
    )
    (tmp_path / "run.json").write_text("{not json")
    assert evaluate_main([str(tmp_path / "policy.zip"), "--seeds", "1000", "--no-bound"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("evaluate: error:") and "run.json: not valid JSON" in err and "\n" not in err


def test_a_moved_run_folder_loads_with_the_readme_code_and_evaluates(trained, tmp_path, capsys):
    """A run folder copied to another directory loads with the README's SB3 code, whose action is
    the evaluation's policy's, and evaluates to the validation cost its training recorded; a file
    it needs that is not there is an error that says it is missing."""
    import shutil

    from test_readme import ROOT, blocks

    from envs.cabride import make_config
    from train.common import VALIDATION_ROADS, VALIDATION_SEEDS, roads_by_seed, validation_cost
    from train.evaluate import LearnedPolicy

    (tmp_path / "elsewhere").mkdir()
    moved = shutil.copytree(trained, tmp_path / "copy").rename(tmp_path / "elsewhere" / "run")
    (snippet,) = [b["code"] for b in blocks(ROOT / "README.md") if "train.policy_files" in b["code"]]
    scope = {}
    exec(snippet.replace('"runs/shac', f'"{moved}'), scope)
    learned = LearnedPolicy(moved / "policy.zip")
    raw = jnp.asarray(scope["env"].get_original_obs()[0])  # the reset's observation, before normalising
    np.testing.assert_allclose(scope["action"][0], learned.policy(learned.policy_params, raw, (), None)[0], atol=1e-5)
    c = learned.controller(make_config(**scope["options"]))
    roads = roads_by_seed(c.spec.config, VALIDATION_SEEDS[:VALIDATION_ROADS])
    best = json.loads((moved / "run.json").read_text())["best_cost"]
    assert validation_cost(c.spec, c.params, c.policy, c.policy_params, roads) == pytest.approx(best, rel=1e-4)
    capsys.readouterr()
    (moved / "base_gain.json").unlink()
    assert evaluate_main([str(moved / "policy.zip"), "--seeds", "1000", "--no-bound"]) == 2
    err = capsys.readouterr().err
    assert err == f"evaluate: error: {moved}/base_gain.json: missing (the base gain file that {moved}/run.json names)\n"
    (moved / "policy.npz").unlink()
    (moved / "policy.zip").unlink()
    assert evaluate_main([str(moved / "policy.zip"), "--seeds", "1000", "--no-bound"]) == 2
    assert capsys.readouterr().err == f"evaluate: error: {moved}/policy.npz: missing, and so is policy.zip\n"


class Touch:
    """Unpickled, it creates the file ``path``: what a rigged pickle can do (any call at all)."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return Path.touch, (self.path,)


def test_an_old_run_gets_its_data_only_files_from_its_trusted_pickles(trained, tmp_path, capsys):
    """python -m train.policy_files --trust-pickle: a run made before the data-only files gets them,
    and evaluates from them to the bit as from the files it was saved with; never without the flag."""
    import shutil

    import jax

    from train import policy_files
    from train.evaluate import LearnedPolicy

    old = shutil.copytree(trained, tmp_path / "old")
    for name in ("policy.npz", "vecnormalize.npz"):
        (old / name).unlink()
    with pytest.raises(SystemExit) as exit_:
        policy_files.main([str(old / "policy.zip")])
    assert exit_.value.code == 2 and "--trust-pickle" in capsys.readouterr().err
    assert policy_files.main([str(old / "policy.zip"), "--trust-pickle"]) == 0
    assert capsys.readouterr().out.count(".npz") == 2
    leaves = jax.tree_util.tree_leaves
    converted, original = LearnedPolicy(old / "policy.zip"), LearnedPolicy(trained / "policy.zip")
    for a, b in zip(leaves(converted.policy_params), leaves(original.policy_params), strict=True):
        np.testing.assert_array_equal(a, b)
    assert policy_files.main([str(old / "policy.zip"), "--trust-pickle"]) == 0
    assert capsys.readouterr().out.endswith("nothing missing\n")
    assert policy_files.main([str(tmp_path / "none" / "policy.zip"), "--trust-pickle"]) == 2
    assert "missing" in capsys.readouterr().err


def test_a_policy_someone_sent_is_evaluated_without_unpickling_it(trained, tmp_path, capsys):
    """A run folder whose vecnormalize.pkl and policy.zip run code when unpickled (each creates a
    marker file; the zip through a cloudpickled entry of its ``data``, as SB3's ``PPO.load`` reads
    it) evaluates from its data-only files, running neither; where only a pickle is there it is
    refused in one line naming the file and --trust-pickle; trusted, the pickle runs (the rigging
    works)."""
    import base64
    import pickle
    import shutil
    import zipfile

    import jax

    from envs.cabride import make_config
    from train.common import roads_by_seed
    from train.evaluate import LearnedPolicy

    sent = shutil.copytree(trained, tmp_path / "sent")
    ran = {name: tmp_path / f"{name}.ran" for name in ("vecnormalize.pkl", "policy.zip")}
    (sent / "vecnormalize.pkl").write_bytes(pickle.dumps(Touch(ran["vecnormalize.pkl"])))
    with zipfile.ZipFile(trained / "policy.zip") as z:
        entries = {name: z.read(name) for name in z.namelist()}
    data = json.loads(entries["data"])
    data["observation_space"][":serialized:"] = base64.b64encode(pickle.dumps(Touch(ran["policy.zip"]))).decode()
    with zipfile.ZipFile(sent / "policy.zip", "w") as z:
        for name, content in {**entries, "data": json.dumps(data)}.items():
            z.writestr(name, content)
    learned = LearnedPolicy(sent / "policy.zip")
    original = LearnedPolicy(trained / "policy.zip")
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(learned.policy_params), leaves(original.policy_params), strict=True):
        np.testing.assert_array_equal(a, b)
    c = learned.controller(make_config(duration=0.5, **learned.env_options))
    assert np.all(np.isfinite(registry.run(c, roads_by_seed(c.spec.config, [1000]))["score"]))
    assert not any(path.exists() for path in ran.values())
    capsys.readouterr()
    (sent / "vecnormalize.npz").unlink()  # the statistics only as the pickle
    assert evaluate_main([str(sent / "policy.zip"), "--seeds", "1000", "--no-bound"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"evaluate: error: {sent}/vecnormalize.pkl: refused: ") and err.count("\n") == 1
    assert "--trust-pickle" in err and not ran["vecnormalize.pkl"].exists()
    with pytest.raises(AttributeError):  # (what it unpickles to is no VecNormalize)
        LearnedPolicy(sent / "policy.zip", trust_pickle=True)
    assert ran["vecnormalize.pkl"].exists()
    (sent / "policy.npz").unlink()  # the policy only as SB3's zip
    assert evaluate_main([str(sent / "policy.zip"), "--seeds", "1000", "--no-bound"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"evaluate: error: {sent}/policy.zip: refused: ") and err.count("\n") == 1
    assert not ran["policy.zip"].exists()
    assert evaluate_main([str(sent / "policy.zip"), "--seeds", "1000", "--no-bound", "--trust-pickle"]) == 2
    assert capsys.readouterr().err == f"evaluate: error: {sent}/policy.zip: not a PPO or SAC policy file\n"
    assert ran["policy.zip"].exists()


@pytest.mark.slow
def test_privileged_observation_trains_and_evaluates(tmp_path, linear_files, capsys):
    """``--observation privileged`` (the diagnostic) trains (the LQG teacher reads its sensor
    blocks), is recorded in run.json and evaluated on the same observation; ``full`` is refused."""
    out = tmp_path / "priv"
    args = ["--observation", "privileged", "--action", "damping", "--baselines", linear_files["baselines"]]
    assert train_main(TINY[:-2] + [*args, "--out", str(out)]) == 0
    capsys.readouterr()  # the training's output
    run = json.loads((out / "run.json").read_text())
    assert run["env"]["observation"] == "privileged"
    assert (
        evaluate_main(
            [str(out / "policy.zip"), "--seeds", "1000", "--json", "--no-bound", "--mpc-roads", "0"]
            + ["--duration", "1"]
            + linear_args(linear_files)
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert np.isfinite(result["controllers"]["policy"]["weighted_rms"])
    run["env"]["observation"] = "full"
    (out / "run.json").write_text(json.dumps(run))
    assert evaluate_main([str(out / "policy.zip"), "--seeds", "1000", "--no-bound"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("evaluate: error:") and "observation='full'" in err and "\n" not in err


@pytest.mark.slow
def test_lqg_residual_trains_and_evaluates_as_its_lqg_plus_the_policy(tmp_path, linear_files, capsys):
    """``--action lqg_residual`` (the profiles' default) trains a residual on the LQG with the gain
    fitted by train.fit_gain (the run's copy of its file and its design weights, the LQG's tuned
    ``gains``, recorded in run.json; here with ``--stroke-penalty``); without a gain for the
    run's model the shipped one (truck48's) is refused; train.evaluate runs the policy in that environment
    (the others in the damping one): a zero residual there drives exactly the LQG controller with
    the fitted gain running its own filter on the same roads."""
    from envs import core, policies
    from envs.cabride import make_config
    from envs.policies import lqg_params
    from train.common import TUNED_BASELINES as baselines
    from train.common import roads_by_seed
    from train.evaluate import Controller, evaluate, run

    out = tmp_path / "res"
    assert train_main(TINY[:-2] + ["--action", "lqg_residual", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train: error: no shipped fitted gain for model") and "\n" not in err and not out.exists()
    tiny_res = TINY[:-2] + ["--lqg-gain", linear_files["gain"]]
    assert train_main(tiny_res + ["--action", "lqg_residual", "--stroke-penalty", "-1", "--out", str(out)]) == 2
    assert (
        capsys.readouterr().err.strip() == "train: error: --stroke-penalty must be finite and >= 0, got -1.0"
        and not out.exists()
    )
    assert train_main(tiny_res + ["--action", "lqg_residual", "--observation", "sensors", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.startswith("train: error: action='lqg_residual'")
        and "needs observation='estimated'" in err
        and "\n" not in err
    )
    assert not out.exists()  # nothing written
    assert (
        train_main(tiny_res + ["--action", "lqg_preview_residual", "--observation", "estimated", "--out", str(out)])
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert (
        err.startswith("train: error: action='lqg_preview_residual' feeds the previewed road forward")
        and "\n" not in err
    )
    assert not out.exists()
    assert train_main(tiny_res + ["--action", "lqg_residual", "--residual-scale", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "train: error: residual_scale must be finite and > 0 (a residual action's gain), got 0.0"
    assert not out.exists()
    assert train_main(tiny_res + ["--action", "lqg_residual", "--stroke-penalty", "50", "--out", str(out)]) == 0
    capsys.readouterr()
    env = json.loads((out / "run.json").read_text())["env"]
    assert env["stroke_penalty"] == 50.0  # the training reward's; the evaluation scores on the environment's own
    gains = json.loads(baselines.read_text())["controllers"]["lqg"]["gains"]
    assert env["action"] == "lqg_residual" and env["observation"] == "estimated"
    assert env["lqg_weights"] == [gains["stroke_weight"], gains["force_weight"]]
    plots = tmp_path / "plots"
    assert (
        evaluate_main(
            [
                str(out / "policy.zip"),
                "--seeds",
                "1000",
                "--json",
                "--no-bound",
                "--mpc-roads",
                "0",
                "--duration",
                "1",
                "--plots",
                str(plots),
                *linear_args(linear_files),
            ]
        )
        == 0
    )
    assert np.isfinite(json.loads(capsys.readouterr().out)["controllers"]["policy"]["weighted_rms"])
    assert (plots / "bump.png").stat().st_size > 0  # the bump trace drives the policy in its own environment
    _, runs, ctx = evaluate(
        out / "policy.zip",
        [1000],
        bound=False,
        log=lambda m: None,
        duration=1.0,
        baselines_path=linear_files["baselines"],
        fitted_path=linear_files["gain"],
    )
    policy_spec = ctx[-1]["policy"].spec
    assert policy_spec.config.action == "lqg_residual" and ctx[0].config.action == "damping"  # the references: plain
    assert env["lqg_gain"] == "base_gain.json"  # (the run's copy: relative to the run)
    assert (out / env["lqg_gain"]).read_bytes() == Path(linear_files["gain"]).read_bytes()
    assert env["model"] == LINEAR
    config = make_config(
        model=LINEAR,
        duration=0.5,
        observation="estimated",
        action="lqg_residual",
        lqg_weights=tuple(env["lqg_weights"]),
        lqg_gain=str(out / env["lqg_gain"]),
    )
    _, spec, params = core.make_cached(config)
    roads = roads_by_seed(config, [1000, 1001])
    zero = run(Controller(spec, params, policies.zero(spec), ()), roads)
    _, plain_spec, plain_params = core.make_cached(make_config(model=LINEAR, duration=0.5, observation="estimated"))
    K = jnp.asarray(json.loads(Path(linear_files["gain"]).read_text())["K"], jnp.float32)

    def lqg(arrays):
        return Controller(
            plain_spec,
            plain_params,
            policies.lqg(plain_spec, plain_params),
            arrays,
            policies.lqg_init(plain_spec, arrays),
        )

    ref = run(lqg({**lqg_params(plain_spec, plain_params, gains), "K": K}), roads)
    # two float32 programs of the same filter round differently and its recursion carries that (~3e-4 by step 30
    # with the fitted gain); the design's own gain, which the zero residual must not be driving, is off by far more
    np.testing.assert_allclose(zero["action"], ref["action"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(zero["reward"], ref["reward"], rtol=1e-3, atol=1e-6)
    design = run(lqg(lqg_params(plain_spec, plain_params, gains)), roads)
    assert np.abs(design["action"] - zero["action"]).max() > 0.05


def test_summary_of_strokes_and_stop_contacts():
    """``summarise``'s stroke and stop figures against their definitions on a hand-made run: 3
    steps of 2 dampers with limits [compression, rebound], two stops."""
    from train.evaluate import summarise

    stroke = np.array([[[0.01, -0.02], [0.031, 0.0], [0.0, -0.045]]])  # (roads, steps, dampers)
    run = {
        "aw": np.ones((1, 3)),
        "stroke": stroke,
        "reward": -np.ones((1, 3)),
        "score": np.ones(1),
        "contact_steps": np.array([[1, 2]]),
        "peak_stop_force": np.array([[1500.0, 800.0]]),
    }
    limits = np.array([[0.04, 0.04], [0.03, 0.03]])  # compression 40 mm, rebound 30 mm
    m = summarise(run, limits, 0.01)
    np.testing.assert_allclose(m["time_over_limit"], [0.02])  # step 2 (rebound) and step 3 (compression)
    np.testing.assert_allclose(m["max_stroke"], [0.045])
    np.testing.assert_allclose(m["stop_contact"], [0.03])
    np.testing.assert_allclose(m["peak_stop_force"], [1500.0])


def test_parse_seeds():
    assert parse_seeds("1000-1003") == [1000, 1001, 1002, 1003] and parse_seeds("5,7") == [5, 7]
    with pytest.raises(ValueError, match="--seeds"):
        parse_seeds("a-b")


@pytest.mark.parametrize("preview", [False, True])
def test_road_scaled_reward_divides_each_episode_by_its_own_road(preview):
    """The wrapper's reward equals the adapter's divided by sqrt(mean-square road velocity) of the
    episode the reward belongs to, across the same-step autoreset (4 envs, 0.05 s episodes): of
    its own T + 1 samples, as envs.core.episode_cost and SHAC divide, also with a preview, whose
    road runs on past the episode (the previewed look-ahead is not the episode's road)."""
    from stable_baselines3.common.vec_env import VecMonitor

    from envs import PREVIEW_POINTS
    from envs.core import road_severity
    from envs.sb3 import CabRideVecEnv
    from train.ppo import _road_scaled_reward_class

    options = {"preview": PREVIEW_POINTS} if preview else {}

    def make():
        env = VecMonitor(CabRideVecEnv(num_envs=4, duration=0.05, **options))
        env.seed(3)
        return env

    plain, scaled = make(), _road_scaled_reward_class()(make())
    plain.reset(), scaled.reset()
    base = plain.unwrapped.venv
    n_steps, dt = base.config.n_steps, base.config.dt
    rng = np.random.default_rng(0)
    severities = []
    for t in range(3 * n_steps):
        if t % n_steps == 0:  # a new episode's roads (the same seeds in both)
            road = np.asarray(base.state.road)
            assert road.shape[1] > n_steps + 1 if preview else road.shape[1] == n_steps + 1
            severities.append(np.asarray(road_severity(road[:, : n_steps + 1], dt)))
            assert np.all(severities[-1] > 0)
        a = rng.uniform(-1, 1, (4, base.core_spec.n_dampers)).astype(np.float32)
        _, r_plain, done_p, _ = plain.step(a)
        _, r_scaled, done_s, _ = scaled.step(a)
        assert np.array_equal(done_p, done_s)
        np.testing.assert_allclose(r_scaled, r_plain / np.sqrt(severities[-1]), rtol=1e-5)
    assert len({tuple(s) for s in severities}) == 3  # the episodes had different roads


@pytest.mark.slow
def test_evaluate_plots_are_written(evaluated):
    """``--plots``: the PSD, the bump trace (a short episode included) and the training curve."""
    for name in ("psd.png", "bump.png", "training.png"):
        assert (evaluated[1] / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_curves_plot_a_run_and_name_a_bad_one(trained, tmp_path, capsys):
    from train.curves import main as curves_main
    from train.curves import read_curve

    curve = read_curve(trained)
    assert curve.label.startswith("ppo (") and curve.steps[0] == 0 and len(curve.cost) >= 2
    assert curves_main([str(trained), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert curves_main([str(tmp_path)]) == 2
    assert "no validation curve" in capsys.readouterr().err
