"""Stable-Baselines3 adapter: ``CabRideVecEnv(num_envs=N, **env_kwargs)`` is an SB3 ``VecEnv`` over the
natively batched CabRide core, so SB3 algorithms train on thousands of environments in one process.

SB3 conventions: an ended sub-env is reset inside the same ``step`` (its returned observation is
the new episode's first: the vector env's ``SAME_STEP`` autoreset), ``infos[i]["terminal_observation"]``
holds the last observation of the ended episode and ``infos[i]["TimeLimit.truncated"]`` is True
(CabRide episodes only truncate). Works under ``VecMonitor`` and ``VecNormalize``. Seeds:
``seed(s)`` then ``reset()`` seeds sub-env i with s + i, like ``DummyVecEnv`` of ``CabRideEnv``.
Observations and rewards are writable NumPy arrays (torch refuses read-only ones).

Threads: torch's intra-op threads and JAX's compete for the same cores, and an SB3 algorithm's
small networks gain nothing from more than one, so the adapter sets ``torch.set_num_threads``
to ``torch_threads`` (default 1, as ``python -m train`` does; None leaves torch as it is).
docs/training.md has the measured step times.
"""

from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode

from vehjax.extras import needs_extra

from .cabride import CabRideVectorEnv, check_action

with needs_extra("train", "the SB3 adapter needs stable_baselines3"):
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv


class CabRideVecEnv(VecEnv):
    def __init__(self, num_envs: int = 1, torch_threads: int | None = 1, **env_kwargs):
        if torch_threads is not None:
            with needs_extra("train", "the SB3 adapter needs torch"):
                import torch

            torch.set_num_threads(torch_threads)
        self.venv = CabRideVectorEnv(num_envs=num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions = None
        self.render_mode = None

    @property
    def config(self):
        return self.venv.config

    def reset(self):
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        options = self._options[0] if self._options and self._options[0] else None
        obs, info = self.venv.reset(seed=seeds, options=options)
        self.reset_infos = [_row(info, i) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = check_action(actions, self.venv.core_spec.n_dampers).reshape(self.num_envs, -1)

    def step_wait(self):
        obs, reward, done, info, final = self.venv._step_and_autoreset(self._actions)
        infos = [{} for _ in range(self.num_envs)]
        if final is not None:
            diverged, rms = np.asarray(info.diverged), np.asarray(info.running_weighted_rms)
            for i in np.flatnonzero(done):
                infos[i] = {
                    "terminal_observation": final[i],
                    "TimeLimit.truncated": True,
                    "diverged": bool(diverged[i]),
                    "episode_weighted_rms": float(rms[i]),
                }
                if info.stop_forces.shape[-1]:  # a model with bump stops: the ended episode's
                    infos[i]["stop_contact_s"] = self.venv._stop_stats[0][i] * self.config.dt
                    infos[i]["peak_stop_force"] = self.venv._stop_stats[1][i]
        return obs, reward, done, infos

    def close(self) -> None:
        pass

    def _indices(self, indices):
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def get_images(self):
        import jax

        from .render import Renderer

        v = self.venv
        renderer = Renderer(v.model, v.core_spec, v.params)
        return [renderer.draw(jax.tree_util.tree_map(lambda a, i=i: a[i], v.state)) for i in range(self.num_envs)]


def _row(info: dict, i: int) -> dict:
    """Sub-env i's entries of a Gymnasium vector info (nested dicts, e.g. a fleet's ``vehicle``, too)."""
    return {k: (_row(v, i) if isinstance(v, dict) else v[i]) for k, v in info.items() if not k.startswith("_")}
