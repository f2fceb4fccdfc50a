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
:data:`envs.core.RESERVED_ROAD_SEEDS`) and, on a fleet, a new random truck, the reset inside
the jitted trainer. The episode's end is a truncation: the last window bootstraps from the critic.

Policy. :math:`a = \mathrm{clip}(\mu_\theta(\bar o), -1, 1)` with :math:`\mu_\theta` an MLP (tanh
hidden layers, linear output; :mod:`train.networks`, the critic's alike) on the normalised
observation :math:`\bar o = \mathrm{clip}((o - m)/\sqrt{v + 10^{-8}}, \pm 10)` (Stable-Baselines3
``VecNormalize``'s formula; m, v measured on one episode of every environment under the initial
policy, then fixed). The output layer starts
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
``CHECKPOINT_EVERY`` iterations and on Ctrl-C, its arrays keyed by field: :mod:`train.checkpoints`;
``--resume`` continues bit for bit, on the run's settings and environment); ``progress.csv``;
``run.json``; ``base_gain.json``, the residual's gain file, copied (run.json names the copy,
relative to the run: :func:`train.common.keep_base_gain`).

Settings: :class:`train.settings.ShacSettings` (:data:`PROFILES`), resolved from the command line
as ``python -m train``'s are (:func:`train.settings.resolve`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import core
from envs.cabride import make_config
from vehjax import compile_cache
from vehjax import fleet as fleet_mod
from vehjax import road as road_mod
from vehjax.extras import needs_extra

from . import checkpoints
from .common import VALIDATION_ROADS, VALIDATION_SEEDS, PlainProgress, keep_base_gain, roads_by_seed, validation_cost
from .networks import OBS_CLIP, OBS_EPS, ObsStats, act, from_sb3, mlp_init, to_sb3, value
from .settings import Algorithm, Run, ShacSettings, resolve, run_record, write_record

with needs_extra("train", "SHAC training needs optax"):
    import optax

_QUICK = ShacSettings(
    # quick: the README's figure (python -m train --algo shac), under 10 minutes on 2 cores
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
)
PROFILES = {
    "quick": _QUICK,
    # full: the same with 5.3 times the environment steps, a wider network and more validation roads
    "full": _QUICK.replace(
        iterations=2000, num_envs=256, net=(128, 128), eval_every=50, eval_roads=2 * VALIDATION_ROADS
    ),
}
CHECKPOINT_EVERY = 50  # iterations
CHECKPOINT = "checkpoint.npz"
LOG_STD = -2.5  # the saved PPO's action log-std (python -m train's log_std_init), for fine-tuning
ALGORITHM = Algorithm(
    "shac",
    PROFILES,
    CHECKPOINT,
    from_run=tuple(k for k in ShacSettings.names() if k != "env"),  # resumed: the run's settings, all of them
    fixed=tuple(k for k in ShacSettings.names() if k != "env"),  # (another value given: an error)
    run_identity=True,
)


# --- the critic's targets and the start ----------------------------------------------------------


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
    return p["layers"], p["stats"]  # (without a VecNormalize: mean 0, variance 1)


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
    ``trucks``, rebuilt from ``truck_seeds``, keyed by field). Built by keywords: the networks and
    optimisers first (:meth:`Trainer.init`), the environments' fields by :meth:`Trainer.reset`,
    the critic's statistics after the first episode."""

    actor: list
    critic: list
    target: list
    actor_opt: object
    critic_opt: object
    obs: jnp.ndarray | None = None  # (N, obs_size)
    env: core.EnvState | None = None  # batched (N, …)
    scale: jnp.ndarray | None = None  # (N,) each episode's episode_road_scale
    truck_seeds: jnp.ndarray | None = None  # (N,) int32, each env's truck seed (0 without a fleet)
    trucks: dict | None = None  # (K, …) each truck's TRUCK_FIELDS on a fleet (Trainer.build_trucks), else None
    key: jnp.ndarray | None = None
    iteration: jnp.ndarray | None = None  # () int32, iterations done
    critic_stats: ObsStats | None = None  # the critic's input statistics (the observation's, unless privileged)


class Metrics(NamedTuple):
    actor_loss: jnp.ndarray
    critic_loss: jnp.ndarray
    grad_norm: jnp.ndarray
    mean_reward: jnp.ndarray  # the window's mean scaled reward per step


class Trainer:
    """The SHAC trainer of one environment config and settings (:class:`train.settings.ShacSettings`,
    or a mapping of them: a profile's, with its keys checked); its jitted functions are built once
    per instance. ``resume``: the state will come from a checkpoint, so ``init_from``'s run is not
    read again (its network is the settings' ``net``)."""

    def __init__(self, config: core.CabRideConfig, settings: ShacSettings | Mapping, resume: bool = False):
        settings = ShacSettings.of(settings)
        self.config, self.settings = config, settings
        self.model, self.spec, self.params = core.make_cached(config)
        h = int(settings.horizon)
        if h < 1 or config.n_steps % h:
            raise ValueError(f"--horizon {h} must divide the episode's {config.n_steps} steps")
        self.horizon, self.n = h, int(settings.num_envs)
        self.windows_per_episode = config.n_steps // h
        self.nominal = fleet_mod.nominal(self.model, jnp.float32) if config.fleet else None
        if settings.trucks_per_batch is not None and not config.fleet:
            raise ValueError("--trucks-per-batch needs a fleet (--env CabRideFleet-v0 or fleet=...)")
        self.envs_per_truck = self.n // core.trucks_per_batch_of(self.n, settings.trucks_per_batch)
        self.gd0 = jnp.asarray([road_mod.iso8608_gd0(c) for c in config.road_classes], jnp.float32)
        iters = int(settings.iterations)
        end = float(settings.lr_end)

        def optimiser(lr, steps):  # clipped Adam, its step decaying linearly; a non-finite gradient skipped
            schedule = optax.linear_schedule(lr, lr * end, steps)
            return optax.apply_if_finite(
                optax.chain(optax.clip_by_global_norm(settings.max_grad_norm), optax.adam(schedule)), 1_000_000
            )

        self.warmup = int(settings.critic_warmup)
        if not 0 <= self.warmup < iters:
            raise ValueError(f"--critic-warmup {self.warmup} must be at least 0 and under the {iters} iterations")
        self.actor_optimiser = optimiser(float(settings.actor_lr), iters - self.warmup)
        critic_steps = iters * int(settings.critic_iters) * int(settings.critic_minibatches)
        self.critic_optimiser = optimiser(float(settings.critic_lr), critic_steps)
        self._reset = jax.jit(self.reset)
        self._iteration = jax.jit(self.iteration)
        self._trucks = jax.jit(self.build_trucks)
        self._window = jax.jit(self.window, static_argnums=4)
        self.validation_roads = roads_by_seed(config, VALIDATION_SEEDS[: int(settings.eval_roads)])
        kind = settings.critic_obs
        if kind not in ("observation", "privileged"):
            raise ValueError(f"critic_obs must be 'observation' or 'privileged', got {kind!r}")
        self.start = None
        if settings.init_from and not resume:  # the start defines the network (resumed: the run's)
            self.start = load_start(Path(settings.init_from), self.spec, settings.trust_pickle)
            self.settings = settings.replace(net=tuple(int(W.shape[1]) for W, _ in self.start[0][:-1]))
        privileged = dataclasses.replace(self.spec.config, observation="privileged")
        self.critic_spec = dataclasses.replace(self.spec, config=privileged) if kind == "privileged" else None

    # the environments ---------------------------------------------------------------------------

    @staticmethod
    def _params(params, trucks):
        return params if trucks is None else params._replace(**trucks)

    def _over_envs(self, fn, trucks, n_batched: int):
        """``fn(spec, params, *xs)`` vmapped over the environments (``n_batched`` batched
        arguments): the params shared, or on a fleet each truck's shared by its environments
        (:func:`envs.core.by_truck`)."""
        if trucks is None:
            return jax.vmap(fn, in_axes=(None, None) + (0,) * n_batched)
        return core.by_truck(fn, self.envs_per_truck)

    def build_trucks(self, seeds):
        """The TRUCK_FIELDS (K, …) of the environments' truck seeds (N,), a truck for each
        ``envs_per_truck`` of them (its first's seed; None without a fleet)."""
        if self.nominal is None:
            return None
        draw = jax.vmap(core.draw_truck, in_axes=(None, None, 0))
        return draw(self.spec, self.nominal, jax.vmap(core.truck_key)(seeds[:: self.envs_per_truck]))[1]

    def reset(self, params: core.EnvParams, ts: TrainState, key) -> TrainState:
        """Every environment on a new random road (and truck), by the environments' one draw rule
        (:func:`envs.core.draw_episodes`)."""
        cfg = self.config
        draws = core.draw_episodes(cfg, key, self.n)
        gd0 = self.gd0[draws.road_class]
        speed = draws.speed_kmh * core.KMH
        seeds = draws.road_seed
        truck_seeds = jnp.repeat(draws.truck_seed[:: self.envs_per_truck], self.envs_per_truck)  # each env's truck
        trucks = self.build_trucks(truck_seeds)
        reset = self._over_envs(core.reset, trucks, 3)
        obs, env = reset(self.spec, self._params(params, trucks), jax.vmap(jax.random.PRNGKey)(seeds), gd0, speed)
        scale = core.episode_road_scale(env.road, cfg.n_steps, cfg.dt)
        return ts._replace(obs=obs, env=env, scale=scale, truck_seeds=truck_seeds, trucks=trucks)

    def critic_input(self, params: core.EnvParams, trucks, env: core.EnvState, obs):
        """The critic's input of every environment (N, …): its observation ``obs``, or with
        ``critic_obs="privileged"`` the privileged observation of its true state (the critic is
        used in training only, so it may read what the policy cannot: an asymmetric critic)."""
        if self.critic_spec is None:
            return obs
        encode = self._over_envs(core.observation, trucks, 1)
        return encode(self.critic_spec, self._params(params, trucks), env)

    def window(self, params: core.EnvParams, actor, stats, ts: TrainState, n_steps: int):
        """``n_steps`` steps of every environment under the actor: (last obs, last env state, scaled
        rewards (T, N), observations after each step (T, N, obs_size), the critic's inputs after
        each step (T, N, …): the observations again unless the critic is privileged)."""
        step = self._over_envs(core.step, ts.trucks, 2)
        policy = jax.vmap(lambda o: act((stats, actor), o, (), None)[0])
        gamma = self.settings.gamma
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
        h, gamma = self.horizon, self.settings.gamma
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
        targets = td_lambda(rewards, value(ts.target, cstats, seen), s.gamma, s.lam)
        start = self.critic_input(params, ts.trucks, ts.env, ts.obs)
        states = jnp.concatenate([start[None], seen[:-1]]).reshape(-1, seen.shape[-1])
        targets = targets.reshape(-1)
        key, k_critic, _ = iteration_keys(ts.key)
        m = int(s.critic_minibatches)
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
            critic_pass, (ts.critic, ts.critic_opt), jax.random.split(k_critic, int(s.critic_iters))
        )
        alpha = s.target_alpha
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
        actor = mlp_init(k_actor, (n_obs, *s.net, n_act), last_scale=0.0)
        critic = mlp_init(k_critic, (n_critic, *s.net, 1))
        stats = ObsStats(jnp.zeros(n_obs), jnp.ones(n_obs))  # (any: the zero actor's actions are zero)
        if self.start is not None:
            actor, stats = self.start
        ts = TrainState(
            actor=actor,
            critic=critic,
            target=critic,
            actor_opt=self.actor_optimiser.init(actor),
            critic_opt=self.critic_optimiser.init(critic),
            key=k_run,
            iteration=jnp.zeros((), jnp.int32),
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
    ``extra`` (JSON: its score, the steps and time) in one ``.npz``, keyed by field
    (:mod:`train.checkpoints`: ``['state'].actor[0][0]``, ``['stats'].mean``, ``['best'][0][0]``, …),
    written atomically."""
    checkpoints.save(path, {"state": ts._replace(trucks=None), "stats": stats, "best": best}, extra)


def load_checkpoint(path: Path, trainer: Trainer, like: tuple[TrainState, ObsStats]):
    """``(ts, stats, best, extra)`` from :func:`save_checkpoint`'s file, into the structure of ``like``
    (an initial ``(ts, stats)``, or its shapes); a one-line ValueError naming a field that is not
    this trainer's (renamed, missing, added, in another order or of another shape), or for a file
    of an older vehjax's positional format."""
    ts, stats = like
    tree, extra = checkpoints.load(path, {"state": ts._replace(trucks=None), "stats": stats, "best": ts.actor})
    ts = tree["state"]
    return ts._replace(trucks=trainer._trucks(ts.truck_seeds)), tree["stats"], tree["best"], extra


def save_sb3(out: Path, spec: core.EnvSpec, actor, critic, stats: ObsStats, gamma: float, net, count: int) -> None:
    """``policy.zip`` (an SB3 ``PPO`` ``MlpPolicy`` with these networks: the actor as its policy
    net and action net, the critic as its value net; ``critic=None``, for a privileged critic
    whose input is not the observation, leaves SB3's initial value net) and ``vecnormalize.pkl``
    (``stats``, as measured on ``count`` samples), and the same as data-only files
    (:func:`train.policy_files.save`)."""
    with needs_extra("train", "saving policy.zip needs stable_baselines3"):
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
    norm = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=OBS_CLIP, gamma=gamma, epsilon=OBS_EPS)
    to_sb3(algo, norm, actor, critic, stats, count)
    policy_files.save(algo, norm, out / "policy.zip")


# --- the command -------------------------------------------------------------------------------------


def train(trainer: Trainer, out: Path, seed: int, resume: bool, progress, checkpoint_every=CHECKPOINT_EVERY) -> dict:
    """Run ``trainer`` to its iterations, writing ``out`` (module docstring); ``progress(i, total,
    validation or None, best)`` after each iteration. Returns the summary."""
    s = trainer.settings
    ckpt = out / CHECKPOINT
    if resume:  # (the initial state's structure only: its episode of statistics is not run)
        ts, stats, best, extra = load_checkpoint(ckpt, trainer, jax.eval_shape(lambda: trainer.init(seed)))
    else:
        ts, stats = trainer.init(seed)
        extra = {"best_cost": None, "best_iteration": None, "env_steps": 0, "wall_s": 0.0}
        best = ts.actor
    csv_path = out / "progress.csv"
    _progress_file(csv_path, resume, int(ts.iteration))
    steps_per_iteration = trainer.n * trainer.horizon
    t0 = time.perf_counter() - extra["wall_s"]
    total = int(s.iterations)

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
                val = score(ts.actor, i) if i % int(s.eval_every) == 0 or i == total else None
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
    save_sb3(out, trainer.spec, best, critic, stats, s.gamma, s.net, trainer.n * trainer.config.n_steps)
    return {**extra, "minutes": (time.perf_counter() - t0) / 60}


PROGRESS_FIELDS = (
    "iteration",
    "env_steps",
    "wall_s",
    "actor_loss",
    "critic_loss",
    "grad_norm",
    "mean_reward",
    "val_cost",
)


def _progress_file(path: Path, resume: bool, iteration: int) -> None:
    """``progress.csv``: a new one of its header, or a resumed run's with the rows up to the
    checkpoint's ``iteration`` (a crash after it may have written more)."""
    if not resume or not path.exists():
        path.write_text(",".join(PROGRESS_FIELDS) + "\n")
        return
    rows = path.read_text().splitlines()
    path.write_text("\n".join(r for r in rows if not r[0].isdigit() or int(r.split(",")[0]) <= iteration) + "\n")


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
        "--trucks-per-batch",
        type=int,
        default=None,
        help="on a fleet, the distinct trucks among the N environments (a divisor of N; default the largest "
        "up to 256): each drives N / K of them, one matrix product per truck",
    )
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
        "--road",
        default=None,
        help="CabRide road= of the training environment: a road spec (envs.core's road protocol: iso8608, the "
        "default; measured('f.csv'); bump(...), pothole(...), step(...) on either; docs/environments.md)",
    )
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


def _options(args: argparse.Namespace) -> tuple[dict, dict]:
    """``(env options, settings)`` the arguments give (none of what they leave out); ValueError for a bad one."""
    options = {}
    for key in ("num_envs", "horizon", "iterations", "trucks_per_batch"):
        given = getattr(args, key)
        if given is not None:
            if given < 1:
                raise ValueError(f"--{key.replace('_', '-')} must be at least 1, got {given}")
            options[key] = given
    if args.critic_obs is not None:
        options["critic_obs"] = args.critic_obs
    if args.init_from is not None:
        options["init_from"] = str(args.init_from)
    if args.trust_pickle:
        options["trust_pickle"] = True
    if args.critic_warmup is not None:
        options["critic_warmup"] = args.critic_warmup
    if args.timesteps is not None:
        profile = PROFILES[args.profile]
        n, h = options.get("num_envs", profile.num_envs), options.get("horizon", profile.horizon)
        options["iterations"] = max(1, args.timesteps // (n * h))
    names = ("action", "lqg_gain", "model", "residual_scale", "road")
    env = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    return env, options


def resolved(args: argparse.Namespace, resume: bool | None = None) -> Run:
    """The run the arguments describe (:func:`train.settings.resolve`; ``resume`` overrides
    ``--resume``); ValueError, one line, for what does not resolve."""
    env, options = _options(args)
    return resolve(
        ALGORITHM,
        profile=args.profile,
        out=args.out,
        resume=args.resume if resume is None else resume,
        seed=args.seed,
        env_id=args.env,
        env_options=env,
        options=options,
    )


def settings_from(args: argparse.Namespace) -> tuple[ShacSettings, dict]:
    """``(settings, env kwargs)`` of the arguments for a new run; ValueError for a bad one."""
    run = resolved(args, resume=False)
    return run.settings, run.settings.env


def _progress(total: int, bar: bool):
    """``(progress, close)``: :func:`train`'s progress callback (a tqdm bar with ``bar``, else plain
    lines) and what ends it."""
    if not bar:
        lines = PlainProgress("shac", total, "iterations")

        def progress_lines(i, total, val, best):
            lines(i, f"best validation cost {best:.4f}" if best is not None else "")

        return progress_lines, lambda: None
    with needs_extra("train", "the progress bar needs tqdm"):
        from tqdm import tqdm

    bar = tqdm(total=total, unit="it", desc="shac")

    def progress(i, total, val, best):
        bar.n = i
        bar.set_postfix(val=f"{best:.4f}")
        bar.refresh()

    return progress, bar.close


def main(argv=None) -> int:
    """``python -m train --algo shac`` (the module docstring): 0 when trained, 2 and one line on
    stderr for options that do not resolve, 130 on Ctrl-C (a checkpoint saved)."""
    args = parse(argv)
    compile_cache.enable()
    try:
        run = resolved(args)
        trainer = Trainer(make_config(**run.settings.env), run.settings, resume=run.resume)
        if run.resume:  # a checkpoint of another version fails here, before run.json is rewritten
            load_checkpoint(run.out / CHECKPOINT, trainer, jax.eval_shape(lambda: trainer.init(run.seed)))
    except (ValueError, TypeError) as err:
        print(f"train: error: {err}", file=sys.stderr)
        return 2
    out = run.out
    out.mkdir(parents=True, exist_ok=True)
    env = keep_base_gain(out, run.settings.env)  # the run's own copy of its base gain, named relative to the run
    record = {"profile": run.profile, "algo": "shac", "seed": run.seed}
    record.update(settings=trainer.settings.record(), settings_env=env, env=run_record(trainer.config, env))
    write_record(out, record)  # (its settings: the network of --init-from's policy)
    progress, close = _progress(int(trainer.settings.iterations), bar=not args.no_progress and sys.stderr.isatty())
    try:
        summary = train(trainer, out, run.seed, run.resume, progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted: checkpoint saved in {out} (continue with --resume)", file=sys.stderr)
        return 130
    finally:
        close()
    record.update(train_minutes=summary["minutes"], best_iteration=summary["best_iteration"])
    record.update(best_cost=summary["best_cost"])
    write_record(out, record)
    print(
        f"trained {summary['env_steps']} steps in {summary['minutes']:.1f} min; best validation cost "
        f"{summary['best_cost']:.4f} (iteration {summary['best_iteration']}); policy: {out / 'policy.zip'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
