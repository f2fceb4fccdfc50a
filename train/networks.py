r"""The policy networks, in one place: the MLP, the observation normaliser and their conversion to
and from Stable-Baselines3.

- :func:`mlp_init` and :func:`mlp`: an MLP as ``[(W, b), …]`` (input first), its hidden layers
  through an activation (tanh: SB3's ``MlpPolicy``), its output linear.
- :class:`ObsStats` and :func:`normalise`: SB3 ``VecNormalize``'s observation normalisation,
  :math:`\mathrm{clip}((o - m)/\sqrt{v + \epsilon}, \pm c)`.
- :func:`act` and :func:`value`: ``train.shac``'s deterministic policy and its critic on them.
- :func:`from_sb3`: an SB3 ``PPO`` or ``SAC`` with an ``MlpPolicy`` (or its policy alone, as
  :func:`train.policy_files.load` gives it) and its ``VecNormalize``, if any, as a pure JAX policy
  ``policy(policy_params, obs, state, key) -> (action, state)`` for :func:`envs.core.rollout`:
  what ``algo.predict(vecnormalize.normalize_obs(obs), deterministic=True)`` does (PPO: the
  Gaussian's mean action, clipped to the action space as SB3's ``predict`` clips; SAC:
  :math:`\tanh` of the mean, rescaled to the action space). ValueError for a network it cannot read.
- :func:`to_sb3`: the other way, networks of :func:`mlp` and their :class:`ObsStats` written into
  an SB3 ``PPO``'s ``MlpPolicy`` and a ``VecNormalize`` (``train.shac`` saves its policy so).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vehjax.extras import needs_extra

OBS_CLIP, OBS_EPS = 10.0, 1e-8  # VecNormalize's clip_obs (python -m train's) and epsilon
ACTIVATIONS = {"Tanh": jnp.tanh, "ReLU": lambda x: jnp.maximum(x, 0.0)}  # those from_sb3 reads, by torch's name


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


def mlp(layers, x, activation=jnp.tanh):
    """The MLP ``layers`` (:func:`mlp_init`'s) of ``x``: hidden layers through ``activation`` (tanh:
    Stable-Baselines3's ``MlpPolicy``), a linear output."""
    for W, b in layers[:-1]:
        x = activation(x @ W + b)
    W, b = layers[-1]
    return x @ W + b


class ObsStats(NamedTuple):
    """Observation mean and variance (obs_size,) for :func:`normalise`."""

    mean: jnp.ndarray
    var: jnp.ndarray


def normalise(stats: ObsStats, obs, eps=OBS_EPS, clip=OBS_CLIP):
    """``VecNormalize.normalize_obs``: clip((obs - mean)/√(var + ε), ±clip)."""
    return jnp.clip((obs - stats.mean) / jnp.sqrt(stats.var + eps), -clip, clip)


def act(policy_params, obs, state, key):
    """Pure policy of :func:`envs.core.rollout` (``policy_params = (stats, actor)``): the
    deterministic action clip(μ(normalised obs), -1, 1), what SB3's ``predict`` gives."""
    stats, actor = policy_params
    return jnp.clip(mlp(actor, normalise(stats, obs)), -1.0, 1.0), state


def value(critic, stats: ObsStats, obs):
    """The critic's value of observations (…, obs_size) -> (…)."""
    return mlp(critic, normalise(stats, obs))[..., 0]


# --- Stable-Baselines3 -> JAX ----------------------------------------------------------------------


def _layers(sequential) -> tuple[list, str]:
    """The (W, b) of each Linear layer of a torch ``Sequential`` and the one activation between them."""
    layers, acts = [], set()
    for module in sequential:
        kind = type(module).__name__
        if kind == "Linear":
            layers.append((module.weight.detach().cpu().numpy().T, module.bias.detach().cpu().numpy()))
        elif kind in ACTIVATIONS:
            acts.add(kind)
        else:
            raise ValueError(
                f"cannot run a policy layer of type {kind} in JAX (an MlpPolicy of Linear layers and Tanh or ReLU only)"
            )
    if len(acts) > 1:
        raise ValueError(f"cannot run a policy mixing activations {sorted(acts)} in JAX")
    return layers, acts.pop() if acts else "Tanh"


def _check_flatten(extractor, name: str) -> None:
    if type(extractor).__name__ != "FlattenExtractor":
        raise ValueError(f"cannot run a {name} policy with a features extractor other than FlattenExtractor in JAX")


def _sb3_layers(pol) -> tuple[list, str, bool]:
    """``(layers, activation, squash)`` of an SB3 PPO or SAC ``MlpPolicy``: its actor's layers
    (hidden ones and the mean action's), their activation's name, whether the action is squashed."""
    with needs_extra("train", "reading an SB3 policy needs stable_baselines3"):
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.sac.policies import SACPolicy

    if isinstance(pol, ActorCriticPolicy):
        _check_flatten(pol.features_extractor, "PPO")
        if pol.squash_output or getattr(pol, "use_sde", False):
            raise ValueError("cannot run a PPO policy with gSDE or squashed output in JAX")
        hidden, activation = _layers(pol.mlp_extractor.policy_net)
        return [*hidden, _layers([pol.action_net])[0][0]], activation, False
    if isinstance(pol, SACPolicy):
        actor = pol.actor
        _check_flatten(actor.features_extractor, "SAC")
        if getattr(actor, "use_sde", False):
            raise ValueError("cannot run a SAC policy with gSDE in JAX")
        hidden, activation = _layers(actor.latent_pi)
        return [*hidden, _layers([actor.mu])[0][0]], activation, True
    raise ValueError(f"cannot run a {type(pol).__name__} in JAX (PPO's or SAC's policy)")


def from_sb3(algo, vecnormalize=None):
    """``(policy, policy_params)`` of an SB3 PPO or SAC ``MlpPolicy``, the algorithm or its policy,
    and its ``VecNormalize`` (see the module docstring). ``policy_params``: ``stats``
    (:class:`ObsStats`, float32), ``eps`` and ``clip`` of the normaliser (without a VecNormalize,
    or one that does not normalise observations: mean 0, variance 1, ε 0, no clip), ``layers``
    (:func:`mlp`'s), the action space's ``low`` and ``high``."""
    with needs_extra("train", "reading an SB3 policy needs stable_baselines3"):
        from stable_baselines3.common.base_class import BaseAlgorithm

    pol = algo.policy if isinstance(algo, BaseAlgorithm) else algo
    layers, activation, squash = _sb3_layers(pol)
    n_obs = int(np.prod(pol.observation_space.shape))
    mean, var, eps, clip = np.zeros(n_obs), np.ones(n_obs), 0.0, np.inf
    if vecnormalize is not None and vecnormalize.norm_obs:
        rms = vecnormalize.obs_rms
        mean, var, eps, clip = rms.mean, rms.var, vecnormalize.epsilon, vecnormalize.clip_obs
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    params = {
        "stats": ObsStats(f32(mean), f32(var)),
        "eps": f32(eps),
        "clip": f32(clip),
        "layers": [(f32(W), f32(b)) for W, b in layers],
        "low": f32(pol.action_space.low),
        "high": f32(pol.action_space.high),
    }
    return _policy(activation, squash), params


@functools.cache
def _policy(activation: str, squash: bool):
    """The policy function of an activation and squashing: one object per kind, so a jitted rollout
    that takes it as a static argument compiles once for every set of weights."""

    def policy(p, obs, state, key):
        a = mlp(p["layers"], normalise(p["stats"], obs, p["eps"], p["clip"]), ACTIVATIONS[activation])
        if squash:
            a = p["low"] + 0.5 * (jnp.tanh(a) + 1.0) * (p["high"] - p["low"])
        return jnp.clip(a, p["low"], p["high"]), state

    return policy


# --- JAX -> Stable-Baselines3 ----------------------------------------------------------------------


def to_sb3(algo, vecnormalize, actor, critic, stats: ObsStats, count: float) -> None:
    """Write ``actor`` (:func:`mlp` layers) into the SB3 ``PPO`` ``algo``'s ``MlpPolicy`` as its
    policy net and action net, and ``critic`` as its value net (``None``: its value net left as it
    is), their sizes the same; and ``stats`` into ``vecnormalize``'s observation statistics, as
    measured on ``count`` samples (fine-tuning updates them as VecNormalize does). The inverse of
    :func:`from_sb3`."""
    with needs_extra("train", "writing an SB3 policy needs torch"):
        import torch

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
    vecnormalize.obs_rms.mean = np.asarray(stats.mean, np.float64)
    vecnormalize.obs_rms.var = np.asarray(stats.var, np.float64)
    vecnormalize.obs_rms.count = float(count)
