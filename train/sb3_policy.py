"""A Stable-Baselines3 policy as a pure JAX policy, to run inside :func:`envs.core.rollout`.

``from_sb3(algo, vecnormalize)`` reads the weights of an SB3 ``PPO`` or ``SAC`` with an
``MlpPolicy``, or of the policy alone (``algo.policy``, as :func:`train.policy_files.load` gives
it), and the observation statistics of its ``VecNormalize``, if any, and returns
``(policy, policy_params)``: ``policy(policy_params, obs, state, key) -> (action, state)`` computes
what ``algo.predict(vecnormalize.normalize_obs(obs), deterministic=True)`` does:

- observation normalisation: :math:`\\mathrm{clip}((o - \\mu)/\\sqrt{\\sigma^2 + \\epsilon}, \\pm c)`;
- PPO: the mean action of the Gaussian, :math:`a = W_L h_{L} + b_L` through the policy MLP's hidden
  layers :math:`h_{i+1} = f(W_i h_i + b_i)`, clipped to the action space (SB3's ``predict`` clips);
- SAC: :math:`a = \\tanh(\\mu)`, the squashed mean, rescaled to the action space.

Only the deterministic action: evaluation's. Raises ``ValueError`` for a network it cannot read.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"Tanh": jnp.tanh, "ReLU": lambda x: jnp.maximum(x, 0.0)}


def _mlp(sequential) -> tuple[list, str]:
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


def from_sb3(algo, vecnormalize=None):
    """``(policy, policy_params)`` of an SB3 PPO or SAC ``MlpPolicy``, the algorithm or its policy
    (see the module docstring)."""
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.sac.policies import SACPolicy

    pol = algo.policy if isinstance(algo, BaseAlgorithm) else algo
    space = pol.action_space
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    if isinstance(pol, ActorCriticPolicy):
        _check_flatten(pol.features_extractor, "PPO")
        if pol.squash_output or getattr(pol, "use_sde", False):
            raise ValueError("cannot run a PPO policy with gSDE or squashed output in JAX")
        hidden, act = _mlp(pol.mlp_extractor.policy_net)
        out = _mlp([pol.action_net])[0][0]
        squash = False
    elif isinstance(pol, SACPolicy):
        actor = pol.actor
        _check_flatten(actor.features_extractor, "SAC")
        if getattr(actor, "use_sde", False):
            raise ValueError("cannot run a SAC policy with gSDE in JAX")
        hidden, act = _mlp(actor.latent_pi)
        out = _mlp([actor.mu])[0][0]
        squash = True
    else:
        raise ValueError(f"cannot run a {type(pol).__name__} in JAX (PPO's or SAC's policy)")
    n_obs = int(np.prod(pol.observation_space.shape))
    mean, scale, clip = np.zeros(n_obs), np.ones(n_obs), np.inf
    if vecnormalize is not None and vecnormalize.norm_obs:
        rms = vecnormalize.obs_rms
        mean, scale, clip = rms.mean, 1.0 / np.sqrt(rms.var + vecnormalize.epsilon), vecnormalize.clip_obs
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    params = {
        "mean": f32(mean),
        "scale": f32(scale),
        "clip": f32(clip),
        "hidden": [(f32(W), f32(b)) for W, b in hidden],
        "out": (f32(out[0]), f32(out[1])),
        "low": f32(low),
        "high": f32(high),
    }
    return _policy(act, squash), params


@functools.cache
def _policy(act: str, squash: bool):
    """The policy function of an activation and squashing: one object per kind, so a jitted rollout
    that takes it as a static argument compiles once for every set of weights."""
    activation = ACTIVATIONS[act]

    def policy(p, obs, state, key):
        h = jnp.clip((obs - p["mean"]) * p["scale"], -p["clip"], p["clip"])
        for W, b in p["hidden"]:
            h = activation(h @ W + b)
        a = h @ p["out"][0] + p["out"][1]
        if squash:
            a = p["low"] + 0.5 * (jnp.tanh(a) + 1.0) * (p["high"] - p["low"])
        return jnp.clip(a, p["low"], p["high"]), state

    return policy
