"""A run's policy files, saved twice and read back without unpickling.

Loading an SB3 ``.zip`` (``PPO.load``) or a ``VecNormalize`` ``.pkl`` unpickles it, which runs
whatever code the file holds: a policy someone sent you is code. So :func:`save` writes each
policy both ways, SB3's files for SB3's loaders and data-only files beside them (``numpy.load``
without pickle, and JSON), and :func:`load` reads the data-only ones; a pickle is read only with
``trust_pickle`` (``--trust-pickle``, for a run made before the data-only files; docs/training.md).

Names (:func:`files`): ``DIR/NAME.zip`` and ``DIR/NAME.npz``, the policy; ``DIR/vecnormalize.pkl``
and ``.npz`` beside ``policy``, ``DIR/NAME_vecnormalize.*`` beside any other NAME (``best``).

``NAME.npz``: ``architecture``, a JSON string (the policy class, ``ActorCriticPolicy`` for PPO or
``SACPolicy``, its activation by name and its other constructor settings); ``observation_low``,
``observation_high``, ``action_low``, ``action_high`` (the Box spaces); ``weights/KEY``, each
entry of the policy's torch ``state_dict``. ``NAME_vecnormalize.npz``: ``obs_mean``, ``obs_var``,
``obs_count``, ``ret_mean``, ``ret_var``, ``ret_count`` and the settings ``norm_obs``,
``norm_reward``, ``clip_obs``, ``clip_reward``, ``gamma``, ``epsilon``.

    python -m train.policy_files --trust-pickle DIR/policy.zip ...

writes the data-only files of runs made before them, from their pickles (which it runs: only runs
you trust), where they are missing; the policy read back from them is checked to act as the
pickled one did.
"""

from __future__ import annotations

import argparse
import json
import sys
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from vehjax.extras import needs_extra

from .common import atomic_save, check_trained_like

WEIGHTS = "weights/"  # the prefix of the state dict's entries in NAME.npz
SETTINGS = (  # the constructor settings of SB3's policies that NAME.npz keeps (those a policy has)
    "net_arch",
    "use_sde",
    "log_std_init",
    "squash_output",
    "full_std",
    "use_expln",
    "ortho_init",
    "clip_mean",
    "n_critics",
    "normalize_images",
)
STATISTICS = ("norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon")  # VecNormalize's settings


class Files(NamedTuple):
    """The four files of one policy: SB3's (``zip``, ``pkl``) and the data-only ones (``npz``, ``norm``)."""

    zip: Path
    npz: Path
    pkl: Path
    norm: Path


def files(path) -> Files:
    """The files of the policy ``path`` names (``DIR/NAME.zip`` or ``DIR/NAME.npz``)."""
    path = Path(path)
    norm = "vecnormalize" if path.stem == "policy" else f"{path.stem}_vecnormalize"
    return Files(
        *(path.with_name(name) for name in (f"{path.stem}.zip", f"{path.stem}.npz", f"{norm}.pkl", f"{norm}.npz"))
    )


def policy_arrays(policy) -> dict:
    """The data-only arrays of an SB3 ``MlpPolicy`` (PPO's ``ActorCriticPolicy`` or ``SACPolicy``) on Box spaces."""
    with needs_extra("train", "saving a policy needs stable_baselines3"):
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.torch_layers import FlattenExtractor
        from stable_baselines3.sac.policies import SACPolicy

    data = policy._get_constructor_parameters()
    if type(policy) not in (ActorCriticPolicy, SACPolicy) or data["features_extractor_class"] is not FlattenExtractor:
        raise ValueError(f"data-only policy files hold a PPO or SAC MlpPolicy, not a {type(policy).__name__}")
    architecture = {
        "policy": type(policy).__name__,
        "activation_fn": data["activation_fn"].__name__,
        **{k: data[k] for k in SETTINGS if k in data},
    }
    spaces = {
        f"{name}_{end}": getattr(getattr(policy, f"{name}_space"), end)
        for name in ("observation", "action")
        for end in ("low", "high")
    }
    weights = {WEIGHTS + k: v.detach().cpu().numpy() for k, v in policy.state_dict().items()}
    return {"architecture": np.array(json.dumps(architecture)), **spaces, **weights}


def vecnormalize_arrays(norm) -> dict:
    """The data-only arrays of a ``VecNormalize``: its running statistics and settings."""
    if isinstance(norm.obs_rms, dict):
        raise ValueError("data-only statistics hold a Box observation's, not a Dict's")
    rms = {
        f"{name}_{k}": np.asarray(getattr(getattr(norm, f"{name}_rms"), k))
        for name in ("obs", "ret")
        for k in ("mean", "var", "count")
    }
    return {**rms, **{k: np.asarray(getattr(norm, k)) for k in STATISTICS}}


def save(algo, vecnormalize, path) -> None:
    """``algo`` (an SB3 PPO or SAC) and ``vecnormalize`` (its VecNormalize) as the policy ``path``
    names, in SB3's files and in the data-only ones, each written atomically."""
    f = files(path)
    policy, statistics = policy_arrays(algo.policy), vecnormalize_arrays(vecnormalize)  # (either refused: none written)
    atomic_save(lambda p: algo.save(str(p)), f.zip)
    atomic_save(lambda p: vecnormalize.save(str(p)), f.pkl)
    atomic_save(lambda p: np.savez(p, **policy), f.npz)
    atomic_save(lambda p: np.savez(p, **statistics), f.norm)


def spaces_venv(observation_space, action_space):
    """A one-environment ``DummyVecEnv`` with these spaces, for SB3's constructors (never stepped)."""
    with needs_extra("train", "SB3 policies need stable_baselines3"):
        import gymnasium as gym
        from stable_baselines3.common.vec_env import DummyVecEnv

    class Spaces(gym.Env):
        def __init__(self):
            self.observation_space, self.action_space = observation_space, action_space

    return DummyVecEnv([Spaces])


def _chosen(data: Path, pickled: Path, trust_pickle: bool) -> Path | None:
    """The data-only file where there is one, else the pickled one where it is trusted; None where
    neither is there; a one-line ValueError where only the pickle is and it is not trusted."""
    if data.exists():
        return data
    if not pickled.exists():
        return None
    if not trust_pickle:
        raise ValueError(
            f"{pickled}: refused: there is no data-only {data.name}, and unpickling runs any code the file holds; "
            "give --trust-pickle (trust_pickle=True) only for a file you trust (docs/training.md)"
        )
    return pickled


def _arrays(path: Path) -> dict:
    """The arrays of a data-only file, read without pickle; a one-line ValueError naming a bad file."""
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a data-only file ({type(err).__name__}: {err})") from None


def _policy(path: Path):
    """The SB3 policy of a data-only ``NAME.npz``: built from its architecture, then its weights."""
    with needs_extra("train", "loading a policy needs stable_baselines3"):
        import gymnasium as gym
        import torch
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.sac.policies import SACPolicy

    arrays = _arrays(path)
    try:
        architecture = json.loads(str(arrays["architecture"]))
        cls = {"ActorCriticPolicy": ActorCriticPolicy, "SACPolicy": SACPolicy}[architecture["policy"]]
        activation = architecture["activation_fn"]
        if activation not in torch.nn.modules.activation.__all__:  # (a class of torch's activations, by name)
            raise KeyError(activation)
        bounds = [(arrays[f"{n}_low"], arrays[f"{n}_high"]) for n in ("observation", "action")]
        spaces = [gym.spaces.Box(low, high, dtype=low.dtype) for low, high in bounds]
        policy = cls(
            *spaces,
            lambda _: 0.0,  # the learning rate: none, this policy is not trained
            activation_fn=getattr(torch.nn, activation),
            **{k: architecture[k] for k in SETTINGS if k in architecture},
        )
        policy.load_state_dict(
            {k[len(WEIGHTS) :]: torch.as_tensor(v) for k, v in arrays.items() if k.startswith(WEIGHTS)}
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: not a data-only policy file ({type(err).__name__}: {err})") from None
    return policy


def _vecnormalize(path: Path, venv):
    """A ``VecNormalize`` over ``venv`` with the statistics of a data-only file."""
    with needs_extra("train", "loading a policy needs stable_baselines3"):
        from stable_baselines3.common.vec_env import VecNormalize

    arrays = _arrays(path)
    try:
        norm = VecNormalize(venv, **{k: arrays[k].item() for k in STATISTICS})
        for name in ("obs", "ret"):
            rms = getattr(norm, f"{name}_rms")
            if arrays[f"{name}_mean"].shape != rms.mean.shape:
                raise ValueError(
                    f"statistics of shape {arrays[f'{name}_mean'].shape}, the environment's {rms.mean.shape}"
                )
            rms.mean, rms.var, rms.count = arrays[f"{name}_mean"], arrays[f"{name}_var"], arrays[f"{name}_count"].item()
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: not a data-only VecNormalize file ({type(err).__name__}: {err})") from None
    return norm


def load(path, trust_pickle: bool = False, venv=None):
    """``(policy, vecnormalize)``: the SB3 policy that ``path`` names (``DIR/NAME.zip`` or ``.npz``;
    an ``ActorCriticPolicy`` or a ``SACPolicy``, whose ``predict`` is SB3's) and its VecNormalize
    (None where the run saved none) over ``venv`` (default a stand-in of the policy's spaces), each
    from its data-only file, else from SB3's pickled file where ``trust_pickle``. A one-line
    ValueError where the policy is missing, or where a file is there only pickled and not trusted."""
    with needs_extra("train", "loading a policy needs stable_baselines3"):
        from stable_baselines3 import PPO, SAC
        from stable_baselines3.common.vec_env import VecNormalize

    f = files(path)
    chosen = _chosen(f.npz, f.zip, trust_pickle)
    if chosen is None:
        raise ValueError(f"{f.npz}: missing, and so is {f.zip.name}")
    if chosen == f.npz:
        policy = _policy(chosen)
    else:
        for cls in (PPO, SAC):
            try:
                policy = cls.load(str(chosen), device="cpu").policy
                break
            except Exception:  # noqa: BLE001 - try the other algorithm's format
                continue
        else:
            raise ValueError(f"{chosen}: not a PPO or SAC policy file")
    chosen = _chosen(f.norm, f.pkl, trust_pickle)
    if chosen is None:
        return policy, None
    venv = spaces_venv(policy.observation_space, policy.action_space) if venv is None else venv
    return policy, _vecnormalize(chosen, venv) if chosen == f.norm else VecNormalize.load(str(chosen), venv)


def trained_ppo(run: Path, config, obs_shape: tuple, trust_pickle: bool = False):
    """A run's PPO policy (an SB3 ``ActorCriticPolicy``) and its VecNormalize (or None), to start
    training from (``--init-from``), read as :func:`load` reads them (the
    pickled ``policy.zip`` only with ``trust_pickle``); ValueError where there is none, where it is
    no PPO policy, where it was trained with another action, observation or residual scale than
    ``config`` (:func:`check_trained_like`; ``None``: not a CabRide environment, unchecked) or
    observes another shape than ``obs_shape``."""
    with needs_extra("train", "loading a PPO policy needs stable_baselines3"):
        from stable_baselines3.common.policies import ActorCriticPolicy

    policy, norm = load(run / "policy.zip", trust_pickle)
    if type(policy) is not ActorCriticPolicy:
        raise ValueError(f"its policy is not a PPO policy (a {type(policy).__name__})")
    if config is not None:
        check_trained_like(run, config)
    if policy.observation_space.shape != tuple(obs_shape):
        raise ValueError(f"it observes {policy.observation_space.shape}, this environment gives {tuple(obs_shape)}")
    return policy, norm


def convert(path) -> list[Path]:
    """Write the data-only files of the policy ``path`` names from its pickled ones (trusted: this
    runs them) where they are missing; the files written. The policy read back from them gives
    the pickled policy's action on its observation space's samples (else a ValueError, and none
    kept)."""
    with needs_extra("train", "converting a policy needs torch"):
        import torch

    f = files(path)
    policy, norm = load(f.zip, trust_pickle=True)
    arrays = {f.npz: policy_arrays(policy), **({f.norm: vecnormalize_arrays(norm)} if norm is not None else {})}
    missing = {p: a for p, a in arrays.items() if not p.exists()}
    for p, a in missing.items():
        atomic_save(lambda tmp, a=a: np.savez(tmp, **a), p)
    back, _ = load(f.npz)
    obs = torch.as_tensor(np.stack([policy.observation_space.sample() for _ in range(8)]))
    with torch.no_grad():
        same = torch.equal(policy._predict(obs, deterministic=True), back._predict(obs, deterministic=True))
    if not same:
        for p in missing:
            p.unlink()
        raise ValueError(f"{f.npz}: read back, the policy acts otherwise than {f.zip.name}; not written")
    return list(missing)


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring); exit status 2 and one line for a file it cannot convert."""
    parser = argparse.ArgumentParser(prog="python -m train.policy_files", description=convert.__doc__.split(";")[0])
    parser.add_argument("policies", nargs="+", metavar="DIR/NAME.zip", help="SB3 policy files to convert")
    parser.add_argument("--trust-pickle", action="store_true", required=True, help="they run: only files you trust")
    args = parser.parse_args(argv)
    try:
        for path in args.policies:
            written = convert(path)
            print(f"{path}: wrote {', '.join(map(str, written))}" if written else f"{path}: nothing missing")
    except (ValueError, OSError) as err:
        print(f"policy_files: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
