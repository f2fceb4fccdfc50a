"""The gradient trainer (train.shac): its window gradient against finite differences, TD(λ) against
a hand computation, the saved SB3 policy against the JAX one, and resume bit for bit."""

import csv
import json
import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vehjax
from envs import core
from envs.cabride import make_config
from train import networks, shac

SETTINGS = shac.PROFILES["quick"].replace(
    iterations=4,
    num_envs=3,
    horizon=10,
    net=(16, 16),
    eval_every=2,
    eval_roads=2,
    critic_iters=2,
    critic_minibatches=2,
    env={},
)
# two-tenths of a second of the profiles' environment (the LQG at its design, not the fitted gain),
# on truck48 without its stops: the trainer is the subject, and the stop-free step traces and
# compiles faster (the gradient through the stops is checked in test_bumpstop_sim)
CONFIG = dict(duration=0.2, observation="estimated", action="lqg_residual")


@pytest.fixture(scope="module")
def config(linear_truck48):
    return dict(CONFIG, model=linear_truck48)


@pytest.fixture(scope="module")
def trainer(config):
    return shac.Trainer(make_config(**config), SETTINGS)


def test_the_reset_and_the_critic_draw_from_independent_streams():
    """Over a run's iterations no key is used twice: the next iteration's, the critic's minibatch
    order and the episodes' reset are one three-way split (``fold_in(key, 1)`` for the reset, as
    before, is ``split(key)[1]``, the critic's key, under JAX's partitionable threefry)."""
    key = jax.random.PRNGKey(7)
    assert np.array_equal(jax.random.fold_in(key, 1), jax.random.split(key)[1])  # (why one split)
    used = []
    for _ in range(50):
        keys = shac.iteration_keys(key)
        used += [tuple(np.asarray(keys.critic)), tuple(np.asarray(keys.reset))]
        key = keys.next
        used.append(tuple(np.asarray(key)))
    assert len(set(used)) == len(used)


def test_a_fleets_trucks_are_shared_by_groups_of_environments(config):
    """trucks_per_batch = 2 over four environments: the reset draws trucks a, a, b, b (a != b),
    two trucks' arrays, the same again from the same seed; the grouped window's rewards are those
    of the four environments each given its truck's arrays (the per-environment vmap)."""
    fleet = Path(vehjax.__file__).parent / "presets" / "fleets" / "truck48.toml"  # (the stop-free truck's)
    cfg = make_config(**config, fleet=str(fleet))
    grouped = shac.Trainer(cfg, SETTINGS.replace(num_envs=4, trucks_per_batch=2))
    ts, stats = grouped.init(0)
    seeds = np.asarray(ts.truck_seeds)
    assert seeds[0] == seeds[1] != seeds[2] == seeds[3]
    assert {x.shape[0] for x in jax.tree_util.tree_leaves(ts.trucks)} == {2}
    np.testing.assert_array_equal(grouped.init(0)[0].truck_seeds, seeds)
    rewards = grouped._window(grouped.params, ts.actor, stats, ts, 10)[2]
    # the initial actor's residual is zero: the same steps, each environment given its truck's arrays
    repeated = grouped.params._replace(**jax.tree_util.tree_map(lambda x: jnp.repeat(x, 2, axis=0), ts.trucks))
    step = jax.vmap(core.step, in_axes=(None, core.FLEET_AXES, 0, 0))
    zero = jnp.zeros((4, grouped.spec.n_dampers))

    def body(env, _):
        _, env, r, _, _ = step(grouped.spec, repeated, env, zero)
        return env, r * (1.0 - grouped.settings.gamma) / ts.scale

    reference = jax.lax.scan(body, ts.env, None, length=10)[1]
    np.testing.assert_allclose(rewards, reference, rtol=1e-5, atol=1e-7)
    assert not np.allclose(rewards[:, 0], rewards[:, 2])  # (the two trucks ride differently)
    with pytest.raises(ValueError, match="trucks_per_batch must divide num_envs = 4"):
        shac.Trainer(cfg, SETTINGS.replace(num_envs=4, trucks_per_batch=3))
    with pytest.raises(ValueError, match="--trucks-per-batch needs a fleet"):
        shac.Trainer(make_config(**config), SETTINGS.replace(trucks_per_batch=1))


def test_td_lambda_by_hand():
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.array([[10.0], [20.0], [30.0]])  # V(s_1), V(s_2), V(s_3)
    # G2 = 3 + .5 * 30 = 18; G1 = 2 + .5 (.5 * 20 + .5 * 18) = 11.5; G0 = 1 + .5 (.5 * 10 + .5 * 11.5) = 6.375
    np.testing.assert_allclose(shac.td_lambda(r, v, 0.5, 0.5)[:, 0], [6.375, 11.5, 18.0])
    # λ = 0: one-step TD targets; λ = 1: the discounted return bootstrapped at the window's end
    np.testing.assert_allclose(shac.td_lambda(r, v, 0.5, 0.0)[:, 0], [1 + 5, 2 + 10, 3 + 15])
    np.testing.assert_allclose(shac.td_lambda(r, v, 0.5, 1.0)[:, 0], [1 + 1 + 0.75 + 3.75, 2 + 1.5 + 7.5, 18])


def test_window_gradient_matches_finite_differences(trainer):
    ts, stats = trainer.init(0)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(1), 3)
    n_obs, n_act = trainer.spec.obs_size, trainer.spec.n_dampers
    # a non-zero actor (the initial one has a zero output layer, which hides the hidden layers' gradient)
    actor = networks.mlp_init(k1, (n_obs, 16, 16, n_act), last_scale=0.3)
    ts = ts._replace(target=networks.mlp_init(k2, (n_obs, 16, 16, 1)))
    loss = jax.jit(lambda a: trainer.actor_loss(a, trainer.params, stats, ts)[0])
    grad = jax.jit(jax.grad(lambda a: trainer.actor_loss(a, trainer.params, stats, ts)[0]))(actor)
    leaves, tree = jax.tree_util.tree_flatten(actor)
    direction = jax.tree_util.tree_unflatten(
        tree, [jax.random.normal(k, x.shape) for k, x in zip(jax.random.split(k3, len(leaves)), leaves)]
    )
    analytic = sum(
        float(jnp.vdot(g, d)) for g, d in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(direction))
    )
    for eps in (3e-3, 1e-3):  # (the central difference converges here; at 1e-2 the clips' kinks show)
        shifted = lambda s: jax.tree_util.tree_map(lambda a, d: a + s * d, actor, direction)  # noqa: E731
        numeric = (float(loss(shifted(eps))) - float(loss(shifted(-eps)))) / (2 * eps)
        assert abs(analytic) > 1e-3  # the check has something to check
        assert numeric == pytest.approx(analytic, rel=5e-3)


def test_saved_policy_acts_as_the_jax_policy(trainer, config, tmp_path):
    from stable_baselines3 import PPO

    from train.networks import from_sb3

    ts, stats = trainer.init(0)
    key = jax.random.PRNGKey(2)
    n_obs, n_act = trainer.spec.obs_size, trainer.spec.n_dampers
    actor = networks.mlp_init(key, (n_obs, 16, 16, n_act), last_scale=1.0)
    stats = networks.ObsStats(stats.mean, stats.var * 3.0 + 0.1)
    shac.save_sb3(tmp_path, trainer.spec, actor, ts.critic, stats, 0.99, (16, 16), 60)
    algo = PPO.load(str(tmp_path / "policy.zip"), device="cpu")
    norm = pickle.loads((tmp_path / "vecnormalize.pkl").read_bytes())
    obs = np.asarray(jax.random.normal(key, (64, n_obs)) * 3.0, np.float32)
    mine = np.asarray(jax.vmap(lambda o: networks.act((stats, actor), o, (), None)[0])(jnp.asarray(obs)))
    theirs, _ = algo.predict(norm.normalize_obs(obs), deterministic=True)
    assert np.abs(mine).max() > 0.1 and (np.abs(mine) == 1.0).any()  # the clip is exercised, as are the insides
    np.testing.assert_allclose(theirs, mine, atol=2e-6)
    # the critic is the PPO's value net, and train.evaluate's reading of the files is the same policy
    import torch

    v = algo.policy.predict_values(torch.as_tensor(norm.normalize_obs(obs))).detach().numpy()[:, 0]
    np.testing.assert_allclose(v, np.asarray(networks.value(ts.critic, stats, jnp.asarray(obs))), rtol=1e-5, atol=1e-5)
    policy, params = from_sb3(algo, norm)  # (train.evaluate's reading: the same networks, the same normaliser)
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda o: policy(params, o, (), None)[0])(obs)), mine)
    # python -m train --init-from: a fresh PPO of the same networks takes the policy and the statistics
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from envs.cabride import spaces_of
    from train.ppo import init_from

    class Spaces(gym.Env):
        observation_space, action_space = spaces_of(trainer.spec)

    env = VecNormalize(DummyVecEnv([Spaces]))
    fresh = PPO("MlpPolicy", env, policy_kwargs=dict(net_arch=[16, 16]), device="cpu")
    init_from(fresh, env, tmp_path)
    np.testing.assert_allclose(fresh.predict(env.normalize_obs(obs), deterministic=True)[0], mine, atol=2e-6)
    with pytest.raises(ValueError, match="networks differ"):
        init_from(PPO("MlpPolicy", env, policy_kwargs=dict(net_arch=[8]), device="cpu"), env, tmp_path)
    # a run whose actions mean something else (a residual on another controller) is refused by name
    from types import SimpleNamespace

    (tmp_path / "run.json").write_text(json.dumps({"env": {"action": "lqg_preview_residual"}}))
    env.unwrapped.config = SimpleNamespace(action="lqg_residual", observation="estimated")
    with pytest.raises(ValueError, match="trained with action='lqg_preview_residual', this environment has 'lqg_res"):
        init_from(fresh, env, tmp_path)
    # the README's SB3 code, on this run (its run.json's environment as python -m train --algo shac writes it)
    from test_readme import ROOT, blocks

    (tmp_path / "run.json").write_text(json.dumps({"env": config}))
    (snippet,) = [b["code"] for b in blocks(ROOT / "README.md") if "train.policy_files" in b["code"]]
    scope = {}
    exec(snippet.replace('"runs/shac/', f'"{tmp_path}/'), scope)
    raw = jnp.asarray(scope["env"].get_original_obs()[0])  # the reset's observation, before normalising
    np.testing.assert_allclose(
        scope["action"][0], np.asarray(networks.act((stats, actor), raw, (), None)[0]), atol=2e-6
    )


def _leaves(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def test_resume_continues_bit_for_bit(trainer, tmp_path):
    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    for d in (straight, interrupted):
        d.mkdir()
    quiet = lambda *a: None  # noqa: E731
    shac.train(trainer, straight, 0, False, quiet, checkpoint_every=1)

    def stop_at_3(i, total, val, best):
        if i == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        shac.train(trainer, interrupted, 0, False, stop_at_3, checkpoint_every=1)
    assert json.loads(str(np.load(interrupted / "checkpoint.npz")["extra"]))["env_steps"] == 3 * 3 * 10
    shac.train(trainer, interrupted, 0, True, quiet, checkpoint_every=1)
    a, b = _leaves(straight / "checkpoint.npz"), _leaves(interrupted / "checkpoint.npz")
    assert a.keys() == b.keys()
    for k in a:
        if k != "extra":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    rows = [
        [r[:2] + r[3:] for r in csv.reader((d / "progress.csv").read_text().splitlines())]  # less the wall time
        for d in (straight, interrupted)
    ]
    assert len(rows[0]) == 1 + 1 + 4 and rows[0] == rows[1]  # the header, iteration 0 (the start's score), 1-4
    assert (straight / "policy.zip").exists() and (interrupted / "vecnormalize.pkl").exists()


def test_privileged_critic_reads_the_true_state(config, tmp_path):
    from stable_baselines3 import PPO

    settings = SETTINGS.replace(critic_obs="privileged", iterations=2)
    trainer = shac.Trainer(make_config(**config), settings)
    ts, stats = trainer.init(0)
    ts, _ = trainer.step(ts, stats)
    seen = trainer.critic_input(trainer.params, ts.trucks, ts.env, ts.obs)
    n, dof = 6 * trainer.spec.n_dampers, trainer.spec.n_dof
    q = np.clip(np.asarray(ts.env.sim.x[:, :dof]) / 0.05, -100, 100)  # the true displacements, scaled
    np.testing.assert_allclose(seen[:, n : n + dof], q, rtol=1e-6, atol=1e-9)
    assert np.abs(np.asarray(ts.obs[:, n : n + dof]) - q).max() > 1e-3  # where the policy sees the estimate
    np.testing.assert_array_equal(seen[:, :n], ts.obs[:, :n])  # the same sensor blocks
    np.testing.assert_array_equal(seen[:, -trainer.spec.n_dampers - 1 :], ts.obs[:, -trainer.spec.n_dampers - 1 :])
    # its statistics are of its own inputs, and the saved PPO keeps SB3's value net (its input is the observation)
    assert not np.allclose(ts.critic_stats.mean, stats.mean)
    shac.train(trainer, tmp_path, 0, False, lambda *a: None)
    algo = PPO.load(str(tmp_path / "policy.zip"), device="cpu")
    assert algo.observation_space.shape == (trainer.spec.obs_size,)
    with pytest.raises(ValueError, match="critic_obs"):
        shac.Trainer(make_config(**config), SETTINGS.replace(critic_obs="true"))
    # the checkpoint is keyed by field: one of another version's state (a field renamed, missing or
    # in another order, or a file of the positional format of before) is refused naming the field,
    # never read into the wrong arrays
    like = jax.eval_shape(lambda: trainer.init(0))
    with np.load(tmp_path / "checkpoint.npz") as data:
        arrays = {k: data[k] for k in data.files}
    assert "['state'].critic_stats.mean" in arrays and "['best'][0][0]" in arrays and "extra" in arrays
    ts, got_stats, best, extra = shac.load_checkpoint(tmp_path / "checkpoint.npz", trainer, like)
    np.testing.assert_array_equal(ts.critic_stats.var, arrays["['state'].critic_stats.var"])
    assert extra["env_steps"] == 2 * 3 * 10

    def refused(entries: dict, match: str) -> None:
        np.savez(tmp_path / "other.npz", **entries)
        with pytest.raises(ValueError, match=match) as err:
            shac.load_checkpoint(tmp_path / "other.npz", trainer, like)
        assert "\n" not in str(err.value)

    renamed = {k.replace(".critic_stats.", ".value_stats."): v for k, v in arrays.items()}
    refused(renamed, r"other.npz: its field \['state'\].value_stats.mean is not this trainer's .*critic_stats.mean")
    names = list(arrays)
    i, j = names.index("['state'].critic[0][0]"), names.index("['state'].target[0][0]")
    names[i], names[j] = names[j], names[i]  # (the same shapes: read by position they would swap silently)
    refused({k: arrays[k] for k in names}, r"field \['state'\].target\[0\]\[0\] stands where .* has \['state'\].critic")
    refused({k: v for k, v in arrays.items() if k != "['stats'].var"}, r"no field \['stats'\].var, which this")
    refused({**arrays, "['stats'].var": arrays["['stats'].var"][:-1]}, r"field \['stats'\].var is float32\[")
    positional = {f"leaf{n}": v for n, v in enumerate(v for k, v in arrays.items() if k != "extra")}
    refused({"extra": arrays["extra"], **positional}, "written by an older vehjax: its arrays are stored by position")


def test_cli_help_and_bad_horizon(capsys):
    from train.__main__ import main

    with pytest.raises(SystemExit) as exit_:
        main(["--algo", "shac", "--help"])
    assert exit_.value.code == 0 and "--horizon" in capsys.readouterr().out
    assert main(["--algo", "shac", "--horizon", "7", "--out", "/nonexistent/never"]) == 2
    assert "must divide the episode's 1000 steps" in capsys.readouterr().err


def test_the_residual_adds_to_the_variants_fitted_controller():
    """The profiles' ``lqg_gain="fitted"``: the LQG gain fitted on the variant for ``lqg_residual``
    (across the fleet on a fleet), the preview LQ controller's gains for ``--action
    lqg_preview_residual``, each with the design weights its fit started from."""
    from train.common import LQG_FITTED, LQG_FITTED_FLEET, LQG_PREVIEW_FITTED, fitted_weights

    for argv, gain in (
        ([], LQG_FITTED),
        (["--env", "CabRideFleet-v0"], LQG_FITTED_FLEET),
        (["--env", "CabRidePreview-v0"], LQG_FITTED_FLEET),
        (["--env", "CabRidePreview-v0", "--action", "lqg_preview_residual"], LQG_PREVIEW_FITTED),
    ):
        _, env = shac.settings_from(shac.parse(argv))
        assert env["lqg_gain"] == str(gain) and env["lqg_weights"] == fitted_weights(gain), argv


def test_init_from_a_run_then_the_critic_warms_up_alone(trainer, config, tmp_path):
    """``--init-from DIR``: the trainer starts from the run's actor and observation statistics (its
    network replacing the profile's), acting as the saved SB3 policy does; with ``--critic-warmup
    K`` the actor holds for K windows while the critic learns, then moves. A run of another
    observation or residual scale is refused by name."""
    import dataclasses

    from train.evaluate import LearnedPolicy

    cfg = make_config(**config)
    key = jax.random.PRNGKey(7)
    n_obs, n_act = trainer.spec.obs_size, trainer.spec.n_dampers
    actor = networks.mlp_init(key, (n_obs, 8, n_act), last_scale=0.5)
    stats = networks.ObsStats(jnp.linspace(-0.1, 0.1, n_obs), jnp.linspace(0.5, 2.0, n_obs))
    shac.save_sb3(tmp_path, trainer.spec, actor, None, stats, 0.99, (8,), 60)
    (tmp_path / "run.json").write_text(json.dumps({"env": dataclasses.asdict(cfg)}))
    started = shac.Trainer(cfg, SETTINGS.replace(init_from=str(tmp_path), critic_warmup=2))
    assert started.settings.net == (8,)
    ts, got = started.init(0)
    obs = jax.random.normal(key, (32, n_obs)) * 2.0
    saved = LearnedPolicy(tmp_path / "policy.zip")
    theirs = jax.vmap(lambda o: saved.policy(saved.policy_params, o, (), None)[0])(obs)
    mine = jax.vmap(lambda o: networks.act((got, ts.actor), o, (), None)[0])(obs)
    assert float(jnp.abs(mine).max()) > 0.1
    np.testing.assert_allclose(np.asarray(mine), np.asarray(theirs), atol=2e-6)
    leaves = lambda t: [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]  # noqa: E731
    first = ts
    for i in range(3):
        ts, _ = started.step(ts, got)
        for held in ("actor", "actor_opt"):  # held through the two warm-up windows (Adam's moments too), then stepped
            moved = [not np.array_equal(a, b) for a, b in zip(leaves(getattr(first, held)), leaves(getattr(ts, held)))]
            assert any(moved) == (i == 2), (held, i)
        assert any(not np.array_equal(a, b) for a, b in zip(leaves(first.critic), leaves(ts.critic)))
    # resumed, the run's state comes from its checkpoint: the start is not read again (it may be gone)
    resumed = shac.Trainer(cfg, SETTINGS.replace(init_from=str(tmp_path / "gone"), net=(8,)), resume=True)
    assert resumed.start is None and resumed.settings.net == (8,)
    for key_, value_ in (("observation", "sensors"), ("residual_scale", 2.0)):
        (tmp_path / "run.json").write_text(json.dumps({"env": {**dataclasses.asdict(cfg), key_: value_}}))
        with pytest.raises(ValueError, match=f"--init-from {tmp_path}: it was trained with {key_}="):
            shac.Trainer(cfg, SETTINGS.replace(init_from=str(tmp_path)))
    # a run of before residual_scale existed was trained at 1: refused where this environment has 2
    old = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "residual_scale"}
    (tmp_path / "run.json").write_text(json.dumps({"env": old}))
    with pytest.raises(ValueError, match="trained with residual_scale=1.0, this environment has 2.0"):
        shac.Trainer(dataclasses.replace(cfg, residual_scale=2.0), SETTINGS.replace(init_from=str(tmp_path)))
    (tmp_path / "run.json").write_text(json.dumps({"env": {**dataclasses.asdict(cfg), "residual_scale": 2.0}}))
    # train.evaluate runs a policy with the residual's gain it was trained with
    assert LearnedPolicy(tmp_path / "policy.zip").controller(cfg).spec.config.residual_scale == 2.0
    with pytest.raises(ValueError, match="nothing/policy.npz: missing, and so is policy.zip"):
        shac.Trainer(cfg, SETTINGS.replace(init_from=str(tmp_path / "nothing")))
    # the start is read from the data-only files; where only SB3's pickled ones are, only if trusted
    (tmp_path / "run.json").write_text(json.dumps({"env": dataclasses.asdict(cfg)}))
    (tmp_path / "policy.npz").unlink()
    with pytest.raises(ValueError, match=f"--init-from {tmp_path}: {tmp_path}/policy.zip: refused: .*--trust-pickle"):
        shac.Trainer(cfg, SETTINGS.replace(init_from=str(tmp_path)))
    trusted = shac.Trainer(cfg, SETTINGS.replace(init_from=str(tmp_path), trust_pickle=True)).start
    for a, b in zip(jax.tree_util.tree_leaves(trusted), jax.tree_util.tree_leaves(started.start)):
        np.testing.assert_array_equal(a, b)
