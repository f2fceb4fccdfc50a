r"""SHAC: a policy trained through the simulator's gradients (short-horizon actor-critic).

    python -m train --algo shac [--profile quick|full] [--env ID] [--out DIR] [--resume] [--seed 0]

Short-Horizon Actor-Critic (Xu et al., ICLR 2022), on the pure-JAX CabRide core. ``N`` environments
step together; each iteration runs one window of ``h`` steps from where the last one ended and
takes the gradient of

.. math:: L(\theta) = -\frac{1}{N h}\sum_{n=1}^{N}\Big[\sum_{t=0}^{h-1}\gamma^t r^n_t
          + \gamma^h V_{\bar\phi}(s^n_h)\Big]

through the window (the simulator, the Kalman filter, the LQG command and the clip: truncated
backpropagation, the window's start state held fixed), the value beyond it from the target critic
:math:`V_{\bar\phi}`. :math:`r_t` is the CabRide reward divided by the episode's
:func:`envs.core.episode_road_scale` (the training objective of ``python -m train`` and
``train.fit_gain``), times 1 − γ (values then of the order of a step's reward). One Adam step
on θ (its gradient clipped to a global norm; a step whose gradient is not finite is skipped),
then the critic: ``critic_iters`` passes of minibatch Adam on
:math:`(V_\phi(s_t) - G^\lambda_t)^2` over the window's states, the TD(λ) targets (:func:`td_lambda`)

.. math:: G^\lambda_{h-1} = r_{h-1} + \gamma V_{\bar\phi}(s_h),\qquad
          G^\lambda_t = r_t + \gamma\big[(1-\lambda)V_{\bar\phi}(s_{t+1}) + \lambda G^\lambda_{t+1}\big],

then :math:`\bar\phi \leftarrow \alpha\bar\phi + (1-\alpha)\phi`. The critic reads the
policy's observation or, with ``critic_obs="privileged"``, the privileged observation of the
true state (:mod:`envs.core`: the true q, q̇, road under the tyres and seat-filter state where
the policy reads the Kalman filter's estimates; the preview alike): an asymmetric critic (Pinto
et al., RSS 2018), used in training only (the saved PPO then keeps SB3's initial value net, its
input being the observation). Windows tile the episodes (``h`` divides the episode's steps): at
an episode's end every environment is reset on a new
random road (class and speed drawn as the environment draws them, road seeds ≥
:data:`envs.cabride.RESERVED_ROAD_SEEDS`) and, on a fleet, a new random truck, the reset inside
the jitted trainer. The episode's end is a truncation: the last window bootstraps from the critic.

Policy. :math:`a = \mathrm{clip}(\mu_\theta(\bar o), -1, 1)` with :math:`\mu_\theta` an MLP (tanh
hidden layers, linear output) on the normalised observation :math:`\bar o = \mathrm{clip}((o -
m)/\sqrt{v + 10^{-8}}, \pm 10)` (Stable-Baselines3 ``VecNormalize``'s formula; m, v measured on
one episode of every environment under the initial policy, then fixed). The output layer starts
at zero: with the profiles' ``action="lqg_residual"`` (the fitted LQG's command plus the policy's)
training starts exactly at ``lqg_fitted`` (``init_from``: from a run's actor and statistics
instead, :func:`load_start`; ``critic_warmup`` windows with the actor and its optimiser held first,
so the critic learns the start's values before the actor follows its gradient). Deterministic: the
gradient needs no exploration noise. Every ``eval_every`` iterations the policy is scored on the
validation roads (:data:`train.common.VALIDATION_SEEDS`, apart from every other set) and the best
is kept: the saved policy.

Saved (all in ``--out``): ``policy.zip``, a Stable-Baselines3 ``PPO`` with the same networks
(the critic as its value net), and ``vecnormalize.pkl`` with the observation statistics, so
``PPO.load`` takes it unchanged, and the same as data-only ``policy.npz`` and
``vecnormalize.npz`` (:mod:`train.policy_files`), which ``python -m train.evaluate
DIR/policy.zip`` and PPO fine-tuning (``python -m train --init-from DIR``) read; ``checkpoint.npz`` (atomic, every
``CHECKPOINT_EVERY`` iterations and on Ctrl-C; ``--resume`` continues bit for bit);
``progress.csv``; ``run.json``; ``base_gain.json``, the residual's gain file, copied (run.json
names the copy, relative to the run: :func:`train.common.keep_base_gain`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import core
from envs.cabride import MAX_SEED, RESERVED_ROAD_SEEDS, make_config
from vehjax import compile_cache
from vehjax import fleet as fleet_mod
from vehjax import road as road_mod
from vehjax.extras import needs_extra

from .common import (
    VALIDATION_ROADS,
    VALIDATION_SEEDS,
    PlainProgress,
    atomic_save,
    fitted_gain_file,
    fitted_weights,
    keep_base_gain,
    resolve_run_gain,
    roads_by_seed,
    validation_cost,
    variant,
)

with needs_extra("train", "SHAC training needs optax"):
    import optax

PROFILES = {
    # quick: the README's figure (python -m train --algo shac), under 10 minutes on 2 cores
    "quick": dict(
        iterations=750,
        num_envs=128,
        horizon=40,
        gamma=0.99,
        lam=0.95,
        actor_lr=1e-3,
        critic_lr=1e-3,
        lr_end=0.1,  # the learning rates decay linearly to this fraction
        max_grad_norm=1.0,
        critic_iters=16,
        critic_minibatches=4,
        target_alpha=0.2,
        critic_obs="observation",  # the critic's input: the policy's observation, or "privileged" (the true state)
        net=(64, 64),
        eval_every=25,
        eval_roads=VALIDATION_ROADS,
        env={"observation": "estimated", "action": "lqg_residual", "lqg_gain": "fitted"},
    ),
}
# full: the same with 5.3 times the environment steps, a wider network and more validation roads
PROFILES["full"] = {
    **PROFILES["quick"],
    **dict(iterations=2000, num_envs=256, net=(128, 128), eval_every=50, eval_roads=2 * VALIDATION_ROADS),
}
CHECKPOINT_EVERY = 50  # iterations
OBS_CLIP, OBS_EPS = 10.0, 1e-8  # VecNormalize's clip_obs (python -m train's) and epsilon
LOG_STD = -2.5  # the saved PPO's action log-std (python -m train's log_std_init), for fine-tuning


# --- networks ------------------------------------------------------------------------------------


def mlp_init(key, sizes, last_scale: float = 1.0):
    """``[(W, b), …]`` of an MLP with layer sizes ``sizes`` (input first), orthogonal weights (gain
    √2 for the hidden layers, ``last_scale`` for the output; 0 gives a zero output), zero biases
    (Stable-Baselines3's initialisation)."""
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        gain = last_scale if i == len(sizes) - 2 else math.sqrt(2.0)
        W = jax.nn.initializers.orthogonal(gain)(k, (n_in, n_out), jnp.float32) if gain else jnp.zeros((n_in, n_out))
        layers.append((W.astype(jnp.float32), jnp.zeros(n_out, jnp.float32)))
    return layers


def mlp(layers, x):
    """tanh hidden layers, linear output (Stable-Baselines3's ``MlpPolicy``)."""
    for W, b in layers[:-1]:
        x = jnp.tanh(x @ W + b)
    W, b = layers[-1]
    return x @ W + b


class ObsStats(NamedTuple):
    """Observation mean and variance (obs_size,) for :func:`normalise`."""

    mean: jnp.ndarray
    var: jnp.ndarray


def normalise(stats: ObsStats, obs):
    """``VecNormalize.normalize_obs``: clip((obs - mean)/√(var + ε), ±clip_obs)."""
    return jnp.clip((obs - stats.mean) / jnp.sqrt(stats.var + OBS_EPS), -OBS_CLIP, OBS_CLIP)


def act(policy_params, obs, state, key):
    """Pure policy of :func:`envs.core.rollout` (``policy_params = (stats, actor)``): the
    deterministic action clip(μ(normalised obs), -1, 1), what SB3's ``predict`` gives."""
    stats, actor = policy_params
    return jnp.clip(mlp(actor, normalise(stats, obs)), -1.0, 1.0), state


def value(critic, stats: ObsStats, obs):
    """The critic's value of observations (…, obs_size) -> (…)."""
    return mlp(critic, normalise(stats, obs))[..., 0]


def td_lambda(rewards, next_values, gamma: float, lam: float):
    """TD(λ) targets (h, N) of a window: ``rewards`` r_0…r_{h-1}, ``next_values`` V(s_1)…V(s_h)
    (h, N); the module docstring's recursion, bootstrapped from V(s_h) at the window's end."""

    def back(g, x):
        r, v = x
        g = r + gamma * ((1.0 - lam) * v + lam * g)
        return g, g

    _, targets = jax.lax.scan(back, next_values[-1], (rewards, next_values), reverse=True)
    return targets


def load_start(run: Path, spec: core.EnvSpec, trust_pickle: bool = False) -> tuple[list, ObsStats]:
    """The actor (:func:`mlp` layers) and observation statistics of a run's policy and its
    VecNormalize (an SB3 ``PPO`` ``MlpPolicy`` of tanh layers: this trainer's, or PPO's with the
    same observation; their data-only files, SB3's pickled ones only with ``trust_pickle``:
    :func:`train.policy_files.trained_ppo`), to start training from; ValueError where it does not fit
    ``spec``'s environment (its action, observation or residual scale, by name; the observation's
    size; the normalisation)."""
    with needs_extra("train", "--init-from needs torch"):
        import torch

    from .policy_files import trained_ppo
    from .sb3_policy import from_sb3

    try:
        policy, norm = trained_ppo(run, spec.config, (spec.obs_size,), trust_pickle)
    except ValueError as err:
        raise ValueError(f"--init-from {run}: {err}") from None
    norm = norm if norm is not None and norm.norm_obs else None  # (as from_sb3 reads it)
    if norm is not None and (norm.clip_obs, norm.epsilon) != (OBS_CLIP, OBS_EPS):
        raise ValueError(
            f"--init-from {run}: its VecNormalize clips at {norm.clip_obs}, ε {norm.epsilon} "
            f"(here {OBS_CLIP}, {OBS_EPS})"
        )
    if policy.activation_fn is not torch.nn.Tanh:
        raise ValueError(f"--init-from {run}: its network is not an MLP of tanh layers")
    _, p = from_sb3(policy, norm)  # (its checks: an MlpPolicy of Linear layers, no gSDE or squashing)
    n = spec.obs_size
    mean, var = (norm.obs_rms.mean, norm.obs_rms.var) if norm is not None else (np.zeros(n), np.ones(n))
    stats = ObsStats(jnp.asarray(mean, jnp.float32), jnp.asarray(var, jnp.float32))
    return [*p["hidden"], p["out"]], stats


# --- the trainer's state and one iteration -----------------------------------------------------------


class IterationKeys(NamedTuple):
    """An iteration's independent random streams, split from the trainer's key: the next
    iteration's key, the critic's minibatch order and the new episodes' reset (where the window
    ends them)."""

    next: jnp.ndarray
    critic: jnp.ndarray
    reset: jnp.ndarray


def iteration_keys(key) -> IterationKeys:
    """:class:`IterationKeys` of ``key``: one three-way split, so no stream is another's (a
    ``fold_in(key, 1)`` beside ``split(key)`` would be ``split(key)[1]`` under JAX's partitionable
    threefry)."""
    return IterationKeys(*jax.random.split(key, 3))


class TrainState(NamedTuple):
    """Everything an iteration reads and writes (a pytree; :func:`save_checkpoint` stores it less
    ``trucks``, rebuilt from ``truck_seeds``)."""

    actor: list
    critic: list
    target: list
    actor_opt: object
    critic_opt: object
    obs: jnp.ndarray  # (N, obs_size)
    env: core.EnvState  # batched (N, …)
    scale: jnp.ndarray  # (N,) each episode's episode_road_scale
    truck_seeds: jnp.ndarray  # (N,) int32, each env's truck seed (0 without a fleet)
    trucks: dict | None  # (N, …) each env's TRUCK_FIELDS on a fleet, else None
    key: jnp.ndarray
    iteration: jnp.ndarray  # () int32, iterations done
    critic_stats: ObsStats  # the critic's input statistics (the observation's, unless the critic is privileged)


class Metrics(NamedTuple):
    actor_loss: jnp.ndarray
    critic_loss: jnp.ndarray
    grad_norm: jnp.ndarray
    mean_reward: jnp.ndarray  # the window's mean scaled reward per step


class Trainer:
    """The SHAC trainer of one environment config and settings (a profile's dict); its jitted
    functions are built once per instance. ``resume``: the state will come from a checkpoint, so
    ``init_from``'s run is not read again (its network is the settings' ``net``)."""

    def __init__(self, config: core.CabRideConfig, settings: dict, resume: bool = False):
        self.config, self.settings = config, dict(settings)
        self.model, self.spec, self.params = core.make_cached(config)
        h = int(settings["horizon"])
        if h < 1 or config.n_steps % h:
            raise ValueError(f"--horizon {h} must divide the episode's {config.n_steps} steps")
        self.horizon, self.n = h, int(settings["num_envs"])
        self.windows_per_episode = config.n_steps // h
        self.nominal = fleet_mod.nominal(self.model, jnp.float32) if config.fleet else None
        self.gd0 = jnp.asarray([road_mod.iso8608_gd0(c) for c in config.road_classes], jnp.float32)
        iters = int(settings["iterations"])
        end = float(settings["lr_end"])

        def optimiser(lr, steps):  # clipped Adam, its step decaying linearly; a non-finite gradient skipped
            schedule = optax.linear_schedule(lr, lr * end, steps)
            return optax.apply_if_finite(
                optax.chain(optax.clip_by_global_norm(settings["max_grad_norm"]), optax.adam(schedule)), 1_000_000
            )

        self.warmup = int(settings.get("critic_warmup", 0))
        if not 0 <= self.warmup < iters:
            raise ValueError(f"--critic-warmup {self.warmup} must be at least 0 and under the {iters} iterations")
        self.actor_optimiser = optimiser(float(settings["actor_lr"]), iters - self.warmup)
        critic_steps = iters * int(settings["critic_iters"]) * int(settings["critic_minibatches"])
        self.critic_optimiser = optimiser(float(settings["critic_lr"]), critic_steps)
        self._reset = jax.jit(self.reset)
        self._iteration = jax.jit(self.iteration)
        self._trucks = jax.jit(self.build_trucks)
        self._window = jax.jit(self.window, static_argnums=4)
        self.validation_roads = roads_by_seed(config, VALIDATION_SEEDS[: int(settings["eval_roads"])])
        kind = settings.get("critic_obs", "observation")
        if kind not in ("observation", "privileged"):
            raise ValueError(f"critic_obs must be 'observation' or 'privileged', got {kind!r}")
        self.start = None
        if settings.get("init_from") and not resume:  # the start defines the network (resumed: the run's)
            self.start = load_start(Path(settings["init_from"]), self.spec, settings.get("trust_pickle", False))
            self.settings["net"] = tuple(int(W.shape[1]) for W, _ in self.start[0][:-1])
        privileged = dataclasses.replace(self.spec.config, observation="privileged")
        self.critic_spec = dataclasses.replace(self.spec, config=privileged) if kind == "privileged" else None

    # the environments ---------------------------------------------------------------------------

    @staticmethod
    def _params(params, trucks):
        return params if trucks is None else params._replace(**trucks)

    def _axes(self, trucks):
        return None if trucks is None else core.FLEET_AXES

    def build_trucks(self, seeds):
        """The TRUCK_FIELDS (N, …) of truck seeds (N,) (None without a fleet)."""
        if self.nominal is None:
            return None
        draw = jax.vmap(core.draw_truck, in_axes=(None, None, 0))
        return draw(self.spec, self.nominal, jax.vmap(core.truck_key)(seeds))[1]

    def reset(self, params: core.EnvParams, ts: TrainState, key) -> TrainState:
        """Every environment on a new random road (and truck), drawn as the environment draws them."""
        k_cls, k_speed, k_road, k_truck = jax.random.split(key, 4)
        n, cfg = self.n, self.config
        gd0 = self.gd0[jax.random.randint(k_cls, (n,), 0, len(cfg.road_classes))]
        speed = jax.random.uniform(k_speed, (n,), jnp.float32, *cfg.speed_range) * core.KMH
        seeds = jax.random.randint(k_road, (n,), RESERVED_ROAD_SEEDS, MAX_SEED)
        truck_seeds = (
            jax.random.randint(k_truck, (n,), RESERVED_ROAD_SEEDS, MAX_SEED) if cfg.fleet else jnp.zeros(n, jnp.int32)
        )
        trucks = self.build_trucks(truck_seeds)
        reset = jax.vmap(core.reset, in_axes=(None, self._axes(trucks), 0, 0, 0))
        obs, env = reset(self.spec, self._params(params, trucks), jax.vmap(jax.random.PRNGKey)(seeds), gd0, speed)
        scale = core.episode_road_scale(env.road, cfg.n_steps, cfg.dt)
        return ts._replace(obs=obs, env=env, scale=scale, truck_seeds=truck_seeds, trucks=trucks)

    def critic_input(self, params: core.EnvParams, trucks, env: core.EnvState, obs):
        """The critic's input of every environment (N, …): its observation ``obs``, or with
        ``critic_obs="privileged"`` the privileged observation of its true state (the critic is
        used in training only, so it may read what the policy cannot: an asymmetric critic)."""
        if self.critic_spec is None:
            return obs
        encode = jax.vmap(core.observation, in_axes=(None, self._axes(trucks), 0))
        return encode(self.critic_spec, self._params(params, trucks), env)

    def window(self, params: core.EnvParams, actor, stats, ts: TrainState, n_steps: int):
        """``n_steps`` steps of every environment under the actor: (last obs, last env state, scaled
        rewards (T, N), observations after each step (T, N, obs_size), the critic's inputs after
        each step (T, N, …): the observations again unless the critic is privileged)."""
        step = jax.vmap(core.step, in_axes=(None, self._axes(ts.trucks), 0, 0))
        policy = jax.vmap(lambda o: act((stats, actor), o, (), None)[0])
        gamma = self.settings["gamma"]
        env_params = self._params(params, ts.trucks)

        def body(carry, _):
            obs, env = carry
            obs, env, r, _, _ = step(self.spec, env_params, env, policy(obs))
            critic = () if self.critic_spec is None else (self.critic_input(params, ts.trucks, env, obs),)
            return (obs, env), (r * (1.0 - gamma) / ts.scale, obs, *critic)

        (obs, env), (rewards, seen, *critic) = jax.lax.scan(body, (ts.obs, ts.env), None, length=n_steps)
        return obs, env, rewards, seen, critic[0] if critic else seen

    def actor_loss(self, actor, params: core.EnvParams, stats, ts: TrainState):
        """The module docstring's L(θ) and what the critic's update needs."""
        h, gamma = self.horizon, self.settings["gamma"]
        obs, env, rewards, seen, critic_seen = self.window(params, actor, stats, ts, h)
        discount = gamma ** jnp.arange(h, dtype=jnp.float32)
        ret = jnp.sum(discount[:, None] * rewards, axis=0) + gamma**h * value(
            ts.target, ts.critic_stats, critic_seen[-1]
        )
        return -jnp.mean(ret) / h, (obs, env, rewards, critic_seen)

    def iteration(self, params: core.EnvParams, ts: TrainState, stats: ObsStats) -> tuple[TrainState, Metrics]:
        """One window: the actor's step, the critic's TD(λ) regression, the target's update."""
        s = self.settings
        (loss, (obs, env, rewards, seen)), grad = jax.value_and_grad(self.actor_loss, has_aux=True)(
            ts.actor, params, stats, ts
        )
        updates, actor_opt = self.actor_optimiser.update(grad, ts.actor_opt, ts.actor)
        actor = optax.apply_updates(ts.actor, updates)
        if self.warmup:  # the critic's warm-up: the actor and its optimiser's moments held
            hold = ts.iteration < self.warmup
            actor, actor_opt = jax.tree_util.tree_map(
                lambda old, new: jnp.where(hold, old, new), (ts.actor, ts.actor_opt), (actor, actor_opt)
            )
        rewards, seen = jax.lax.stop_gradient((rewards, seen))  # seen: the critic's inputs s_1 … s_h
        cstats = ts.critic_stats
        targets = td_lambda(rewards, value(ts.target, cstats, seen), s["gamma"], s["lam"])
        start = self.critic_input(params, ts.trucks, ts.env, ts.obs)
        states = jnp.concatenate([start[None], seen[:-1]]).reshape(-1, seen.shape[-1])
        targets = targets.reshape(-1)
        key, k_critic, _ = iteration_keys(ts.key)
        m = int(s["critic_minibatches"])
        size = states.shape[0] // m

        def critic_pass(carry, k):
            critic, opt = carry
            order = jax.random.permutation(k, states.shape[0])[: size * m].reshape(m, size)

            def minibatch(carry, idx):
                critic, opt = carry
                loss_fn = lambda c: jnp.mean((value(c, cstats, states[idx]) - targets[idx]) ** 2)  # noqa: E731
                closs, g = jax.value_and_grad(loss_fn)(critic)
                u, opt = self.critic_optimiser.update(g, opt, critic)
                return (optax.apply_updates(critic, u), opt), closs

            carry, losses = jax.lax.scan(minibatch, (critic, opt), order)
            return carry, losses.mean()

        (critic, critic_opt), closses = jax.lax.scan(
            critic_pass, (ts.critic, ts.critic_opt), jax.random.split(k_critic, int(s["critic_iters"]))
        )
        alpha = s["target_alpha"]
        target = jax.tree_util.tree_map(lambda t, c: alpha * t + (1 - alpha) * c, ts.target, critic)
        ts = ts._replace(
            actor=actor,
            critic=critic,
            target=target,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            obs=obs,
            env=env,
            key=key,
            iteration=ts.iteration + 1,
        )
        return ts, Metrics(loss, closses[-1], optax.tree_utils.tree_norm(grad), jnp.mean(rewards))

    # set-up -------------------------------------------------------------------------------------

    def init(self, seed: int) -> tuple[TrainState, ObsStats]:
        """The initial state (networks, optimisers, environments on their first roads) and the
        observation statistics of one episode of every environment under the initial actor (with
        ``init_from``, its run's actor and statistics; the critic's measured under it)."""
        s = self.settings
        k_actor, k_critic, k_env, k_run = jax.random.split(jax.random.PRNGKey(seed), 4)
        n_obs, n_act = self.spec.obs_size, self.spec.n_dampers
        n_critic = n_obs if self.critic_spec is None else self.critic_spec.obs_size
        actor = mlp_init(k_actor, (n_obs, *s["net"], n_act), last_scale=0.0)
        critic = mlp_init(k_critic, (n_critic, *s["net"], 1))
        stats = ObsStats(jnp.zeros(n_obs), jnp.ones(n_obs))  # (any: the zero actor's actions are zero)
        if self.start is not None:
            actor, stats = self.start
        empty = jnp.zeros((), jnp.int32)
        ts = TrainState(
            actor,
            critic,
            critic,
            self.actor_optimiser.init(actor),
            self.critic_optimiser.init(critic),
            None,
            None,
            None,
            None,
            None,
            k_run,
            empty,
            None,
        )
        ts = self._reset(self.params, ts, k_env)
        _, _, _, seen, critic_seen = self._window(self.params, actor, stats, ts, self.config.n_steps)
        if self.start is None:
            stats = ObsStats(jnp.mean(seen, axis=(0, 1)), jnp.var(seen, axis=(0, 1)))
        critic_stats = ObsStats(jnp.mean(critic_seen, axis=(0, 1)), jnp.var(critic_seen, axis=(0, 1)))
        return ts._replace(critic_stats=critic_stats), stats

    def validate(self, actor, stats: ObsStats) -> float:
        """Mean training objective (:func:`envs.core.episode_cost`) on the validation roads."""
        return validation_cost(self.spec, self.params, act, (stats, actor), self.validation_roads)

    def step(self, ts: TrainState, stats: ObsStats) -> tuple[TrainState, Metrics]:
        """One iteration, first resetting the environments where the last window ended an episode."""
        if int(ts.iteration) > 0 and int(ts.iteration) % self.windows_per_episode == 0:
            ts = self._reset(self.params, ts, iteration_keys(ts.key).reset)
        return self._iteration(self.params, ts, stats)


# --- saving: checkpoints and the Stable-Baselines3 policy -------------------------------------------


def save_checkpoint(path: Path, ts: TrainState, stats: ObsStats, best, extra: dict) -> None:
    """The trainer's state (less the fleet's truck arrays), statistics, the best actor so far and
    ``extra`` (JSON: its score, the steps and time) in one ``.npz``, written atomically."""
    leaves = jax.tree_util.tree_leaves((ts._replace(trucks=None), stats, best))
    arrays = {f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)}

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, extra=np.asarray(json.dumps(extra)), **arrays)

    atomic_save(write, path)


def load_checkpoint(path: Path, trainer: Trainer, like: tuple[TrainState, ObsStats]):
    """``(ts, stats, best, extra)`` from :func:`save_checkpoint`'s file, into the structure of ``like``
    (an initial ``(ts, stats)``, or its shapes)."""
    ts, stats = like
    treedef = jax.tree_util.tree_structure((ts._replace(trucks=None), stats, ts.actor))
    with np.load(path) as data:
        stored = sum(k.startswith("leaf") for k in data.files)
        if stored != treedef.num_leaves:
            raise ValueError(
                f"{path}: {stored} arrays where this trainer's state has {treedef.num_leaves} (another version's)"
            )
        leaves = [jnp.asarray(data[f"leaf{i}"]) for i in range(treedef.num_leaves)]
        extra = json.loads(str(data["extra"]))
    ts, stats, best = jax.tree_util.tree_unflatten(treedef, leaves)
    return ts._replace(trucks=trainer._trucks(ts.truck_seeds)), stats, best, extra


def save_sb3(out: Path, spec: core.EnvSpec, actor, critic, stats: ObsStats, gamma: float, net, count: int) -> None:
    """``policy.zip`` (an SB3 ``PPO`` ``MlpPolicy`` with these networks: the actor as its policy
    net and action net, the critic as its value net; ``critic=None``, for a privileged critic
    whose input is not the observation, leaves SB3's initial value net) and ``vecnormalize.pkl``
    (``stats``), and the same as data-only files (:func:`train.policy_files.save`)."""
    with needs_extra("train", "saving policy.zip needs stable_baselines3"):
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import VecNormalize

    from envs.cabride import spaces_of

    from . import policy_files

    venv = policy_files.spaces_venv(*spaces_of(spec))
    net = list(net)
    algo = PPO(
        "MlpPolicy",
        venv,
        gamma=gamma,
        policy_kwargs=dict(net_arch=dict(pi=net, vf=net), log_std_init=LOG_STD),
        device="cpu",
    )
    pol = algo.policy

    def copy(linears, layers):
        for lin, (W, b) in zip(linears, layers):
            lin.weight.copy_(torch.tensor(np.asarray(W).T))
            lin.bias.copy_(torch.tensor(np.asarray(b)))

    linear = lambda seq: [m for m in seq if isinstance(m, torch.nn.Linear)]  # noqa: E731
    with torch.no_grad():
        copy([*linear(pol.mlp_extractor.policy_net), pol.action_net], actor)
        if critic is not None:
            copy([*linear(pol.mlp_extractor.value_net), pol.value_net], critic)
    norm = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=OBS_CLIP, gamma=gamma, epsilon=OBS_EPS)
    norm.obs_rms.mean = np.asarray(stats.mean, np.float64)
    norm.obs_rms.var = np.asarray(stats.var, np.float64)
    norm.obs_rms.count = float(
        count
    )  # the samples they were measured on: fine-tuning updates them as VecNormalize does
    policy_files.save(algo, norm, out / "policy.zip")


# --- the command -------------------------------------------------------------------------------------


def train(trainer: Trainer, out: Path, seed: int, resume: bool, progress, checkpoint_every=CHECKPOINT_EVERY) -> dict:
    """Run ``trainer`` to its iterations, writing ``out`` (module docstring); ``progress(i, total,
    validation or None, best)`` after each iteration. Returns the summary."""
    s = trainer.settings
    ckpt = out / "checkpoint.npz"
    if resume:  # (the initial state's structure only: its episode of statistics is not run)
        ts, stats, best, extra = load_checkpoint(ckpt, trainer, jax.eval_shape(lambda: trainer.init(seed)))
    else:
        ts, stats = trainer.init(seed)
        extra = {"best_cost": None, "best_iteration": None, "env_steps": 0, "wall_s": 0.0}
        best = ts.actor
    fields = ["iteration", "env_steps", "wall_s", "actor_loss", "critic_loss", "grad_norm", "mean_reward", "val_cost"]
    csv_path = out / "progress.csv"
    if not resume or not csv_path.exists():
        csv_path.write_text(",".join(fields) + "\n")
    else:  # the rows up to the checkpoint (a crash after it may have written more)
        rows = csv_path.read_text().splitlines()
        csv_path.write_text(
            "\n".join(r for r in rows if not r[0].isdigit() or int(r.split(",")[0]) <= int(ts.iteration)) + "\n"
        )
    steps_per_iteration = trainer.n * trainer.horizon
    t0 = time.perf_counter() - extra["wall_s"]
    total = int(s["iterations"])

    def score(actor, i):
        cost = trainer.validate(actor, stats)
        if extra["best_cost"] is None or cost < extra["best_cost"]:
            extra.update(best_cost=cost, best_iteration=i)
            nonlocal best
            best = actor
        return cost

    def checkpoint():
        extra["wall_s"] = time.perf_counter() - t0
        save_checkpoint(ckpt, ts, stats, best, extra)

    if int(ts.iteration) == 0:
        with open(csv_path, "a") as f:
            f.write(f"0,0,{time.perf_counter() - t0:.2f},,,,,{score(ts.actor, 0):.6g}\n")
    try:
        with open(csv_path, "a", newline="") as f:
            writer = csv.writer(f, lineterminator="\n")
            while int(ts.iteration) < total:
                ts, m = trainer.step(ts, stats)
                i = int(ts.iteration)
                val = score(ts.actor, i) if i % int(s["eval_every"]) == 0 or i == total else None
                extra["env_steps"] = i * steps_per_iteration
                row = [i, extra["env_steps"], round(time.perf_counter() - t0, 2)]
                row += [f"{float(x):.6g}" for x in m] + ["" if val is None else f"{val:.6g}"]
                writer.writerow(row)
                f.flush()
                progress(i, total, val, extra["best_cost"])
                if i % checkpoint_every == 0:
                    checkpoint()
    except KeyboardInterrupt:
        checkpoint()
        raise
    checkpoint()
    critic = ts.critic if trainer.critic_spec is None else None  # a privileged critic cannot be PPO's value net
    save_sb3(out, trainer.spec, best, critic, stats, s["gamma"], s["net"], trainer.n * trainer.config.n_steps)
    return {**extra, "minutes": (time.perf_counter() - t0) / 60}


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m train --algo shac", description=__doc__.split("\n\n")[0] + " (see train/shac.py)"
    )
    parser.add_argument("--algo", choices=("shac",), default="shac")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/<timestamp>)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env", default=None, help="the CabRide variant: CabRide-v0 (default), CabRideFleet-v0, …")
    parser.add_argument("--iterations", type=int, default=None, help="override the profile's iterations (windows)")
    parser.add_argument("--timesteps", type=int, default=None, help="total environment steps (iterations × N × h)")
    parser.add_argument("--num-envs", type=int, default=None, help="override the profile's number of environments")
    parser.add_argument("--horizon", type=int, default=None, help="the window's steps (divides the episode's)")
    parser.add_argument(
        "--critic-obs",
        choices=("observation", "privileged"),
        default=None,
        help="the critic's input (default the profile's: the policy's observation); privileged: the true state",
    )
    parser.add_argument(
        "--action",
        choices=("lqg_residual", "lqg_preview_residual"),
        default=None,
        help="what the policy's action adds to (default the profile's, lqg_residual: the fitted LQG's command; "
        "lqg_preview_residual, with preview: the fitted preview LQ controller's)",
    )
    parser.add_argument(
        "--lqg-gain",
        default=None,
        help="the residual's LQG gain file (default: the variant's, train/lqg_fitted.json or, on a fleet, "
        "train/lqg_fitted_fleet.json; with --action lqg_preview_residual train/lqg_preview_fitted.json)",
    )
    parser.add_argument("--model", default=None, help="CabRide model= (a preset or a model file)")
    parser.add_argument(
        "--residual-scale",
        type=float,
        default=None,
        help="CabRide residual_scale= (default 1): the residual's gain; 2 lets it reach every damper command "
        "from any base command",
    )
    parser.add_argument(
        "--init-from",
        type=Path,
        default=None,
        help="start from a run's policy and observation statistics (policy.npz, vecnormalize.npz) instead of "
        "the zero residual; its network replaces the profile's",
    )
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="--init-from a run's pickled policy.zip and vecnormalize.pkl where it has no data-only files (a run "
        "of before them): unpickling runs any code a file holds (docs/training.md)",
    )
    parser.add_argument(
        "--critic-warmup",
        type=int,
        default=None,
        help="windows at the start in which only the critic learns (the actor and its optimiser held; default 0)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (plain lines)")
    return parser.parse_args(argv)


def settings_from(args) -> tuple[dict, dict]:
    """(settings, env kwargs) of the arguments; ValueError for a bad one."""
    s = {k: v for k, v in PROFILES[args.profile].items() if k != "env"}
    env = dict(PROFILES[args.profile]["env"])
    if args.env is not None:
        env = {**variant(args.env), **env}
    for key, given in (("num_envs", args.num_envs), ("horizon", args.horizon), ("iterations", args.iterations)):
        if given is not None:
            if given < 1:
                raise ValueError(f"--{key.replace('_', '-')} must be at least 1, got {given}")
            s[key] = given
    if args.critic_obs is not None:
        s["critic_obs"] = args.critic_obs
    if args.init_from is not None:
        s["init_from"] = str(args.init_from)
    if args.trust_pickle:
        s["trust_pickle"] = True
    if args.critic_warmup is not None:
        s["critic_warmup"] = args.critic_warmup
    if args.timesteps is not None:
        s["iterations"] = max(1, args.timesteps // (s["num_envs"] * s["horizon"]))
    if args.action is not None:
        env["action"] = args.action
    if args.lqg_gain is not None:
        env["lqg_gain"] = args.lqg_gain
    if args.model is not None:
        env["model"] = args.model
    if args.residual_scale is not None:
        env["residual_scale"] = args.residual_scale
    if env.get("lqg_gain") == "fitted":  # the shipped gains fitted on the variant for the residual's controller
        env["lqg_gain"] = str(fitted_gain_file(env))
    if env.get("lqg_gain"):
        try:
            env["lqg_weights"] = fitted_weights(env["lqg_gain"])
        except ValueError as err:
            raise ValueError(f"--lqg-gain {err}") from None
    return s, env


def main(argv=None) -> int:
    args = parse(argv)
    compile_cache.enable()
    out = args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    try:
        settings, env = settings_from(args)
        if args.resume:
            if not (out / "checkpoint.npz").exists():
                raise ValueError(f"--resume: no checkpoint in {out}")
            saved = json.loads((out / "run.json").read_text())
            settings, env = saved["settings"], resolve_run_gain(out, saved["settings_env"])  # (its gain: the run's)
            settings["net"] = tuple(settings["net"])
            args.profile, args.seed = saved.get("profile", args.profile), saved.get("seed", args.seed)  # the run's
        trainer = Trainer(make_config(**env), settings, resume=args.resume)
        if args.resume:  # a checkpoint of another version fails here, before run.json is rewritten
            load_checkpoint(out / "checkpoint.npz", trainer, jax.eval_shape(lambda: trainer.init(args.seed)))
    except (ValueError, TypeError) as err:
        print(f"train: error: {err}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    env = keep_base_gain(out, env)  # the run's own copy of its base gain, named relative to the run
    run = {
        "profile": args.profile,
        "algo": "shac",
        "seed": args.seed,
        "settings": trainer.settings,  # (the network of --init-from's policy)
        "settings_env": env,
        "env": {**dataclasses.asdict(trainer.config), **{k: v for k, v in env.items() if k == "lqg_gain"}},
    }
    (out / "run.json").write_text(json.dumps(run, indent=2, default=list) + "\n")
    bar, lines = None, PlainProgress("shac", int(settings["iterations"]), "iterations")
    if not args.no_progress and sys.stderr.isatty():
        with needs_extra("train", "the progress bar needs tqdm"):
            from tqdm import tqdm

        bar = tqdm(total=int(settings["iterations"]), unit="it", desc="shac")

    def progress(i, total, val, best):
        if bar is not None:
            bar.n = i
            bar.set_postfix(val=f"{best:.4f}")
            bar.refresh()
        else:
            lines(i, f"best validation cost {best:.4f}" if best is not None else "")

    try:
        summary = train(trainer, out, args.seed, args.resume, progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted: checkpoint saved in {out} (continue with --resume)", file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    run.update(
        train_minutes=summary["minutes"], best_iteration=summary["best_iteration"], best_cost=summary["best_cost"]
    )
    (out / "run.json").write_text(json.dumps(run, indent=2, default=list) + "\n")
    print(
        f"trained {summary['env_steps']} steps in {summary['minutes']:.1f} min; best validation cost "
        f"{summary['best_cost']:.4f} (iteration {summary['best_iteration']}); policy: {out / 'policy.zip'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
