"""The Stable-Baselines3 trainer's pieces (``python -m train --algo ppo|sac``): its profiles, the
training environment (the SB3 adapter, VecMonitor, the road-scaled reward, VecNormalize), the
algorithm and the imitation warm start; :mod:`train.__main__` runs them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vehjax.extras import needs_extra

PROFILES = {
    # minutes on a 2-core CPU: see the README for the measured time and result
    # both: a residual on the LQG whose gain python -m train.fit_gain fitted (train/lqg_fitted.json)
    "quick": dict(
        timesteps=4_000_000,
        num_envs=64,
        n_steps=128,
        batch_size=1024,
        n_epochs=5,
        learning_rate=1e-4,
        gamma=0.98,
        gae_lambda=0.95,
        net=(64, 64),
        log_std_init=-2.5,
        imitate="lqg",
        imitate_episodes=2,
        reward_scale="road",
        env={"observation": "estimated", "action": "lqg_residual", "lqg_gain": "fitted"},
    ),
}
PROFILES["full"] = {  # the quick one at 7.5 times the steps, four times the environments and batch, a wider net
    **PROFILES["quick"],
    **dict(timesteps=30_000_000, num_envs=256, batch_size=4096, net=(128, 128)),
}
CHECKPOINT_EVERY = 500_000  # environment steps


def _road_scaled_reward_class():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from envs.core import episode_road_scale

    class RoadScaledReward(VecEnvWrapper):
        """Training reward = CabRide reward / :func:`envs.core.episode_road_scale` of the episode's road (the
        per-step form of :func:`envs.core.episode_cost`, the training objective; VecNormalize
        rescales anyway). Logged episode rewards (VecMonitor, below this wrapper) stay the
        environment's."""

        def __init__(self, venv):
            super().__init__(venv)
            self.base = venv.unwrapped
            self.scale = np.ones(venv.num_envs)

        def _scales(self):
            v = self.base.venv
            # on the device, one number per episode back: a host view of the road would also block
            # the next step's donation of the state
            return np.asarray(episode_road_scale(v.state.road, v.config.n_steps, v.config.dt))

        def reset(self):
            obs = self.venv.reset()
            self.scale = self._scales()
            return obs

        def step_wait(self):
            obs, reward, done, infos = self.venv.step_wait()
            reward = reward / self.scale  # the ended episodes' rewards: their own roads' scale
            if done.any():
                self.scale = np.where(done, self._scales(), self.scale)  # the new episodes' roads
            return obs, reward.astype(np.float32), done, infos

    return RoadScaledReward


def make_env(profile: dict, seed: int, norm_path: Path | None = None):
    with needs_extra("train", "PPO and SAC training needs stable_baselines3"):
        from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from envs.sb3 import CabRideVecEnv

    venv = VecMonitor(CabRideVecEnv(num_envs=profile["num_envs"], **profile.get("env", {})))
    if profile.get("reward_scale") == "road":
        venv = _road_scaled_reward_class()(venv)
    venv.seed(seed)
    if norm_path is not None and norm_path.exists():
        return VecNormalize.load(str(norm_path), venv)
    return VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=profile["gamma"])


def make_algo(name: str, env, profile: dict, seed: int, out: Path):
    from stable_baselines3 import PPO, SAC

    policy_kwargs = dict(net_arch=list(profile["net"]))
    if name == "ppo":
        policy_kwargs["log_std_init"] = profile["log_std_init"]
        batch = min(profile["batch_size"], profile["n_steps"] * profile["num_envs"])
        return PPO(
            "MlpPolicy",
            env,
            n_steps=profile["n_steps"],
            batch_size=batch,
            n_epochs=profile["n_epochs"],
            learning_rate=profile["learning_rate"],
            gamma=profile["gamma"],
            gae_lambda=profile["gae_lambda"],
            policy_kwargs=policy_kwargs,
            seed=seed,
            device="cpu",
            verbose=0,
        )
    return SAC(
        "MlpPolicy",
        env,
        learning_rate=profile["learning_rate"],
        gamma=profile["gamma"],
        batch_size=256,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
        verbose=0,
    )


def imitate(algo, env, teacher: str, episodes: int, gamma: float, log=print, baselines=None) -> None:
    """Warm start: behaviour-clone the tuned ``teacher`` controller (the variant's tuned file,
    ``train/tuned_baselines.json`` or the fleet's, or ``baselines``: tuned for this model and variant) into the
    policy's mean action and fit the value function to the teacher's discounted returns, on
    ``episodes`` episodes of every environment. PPO then improves on the teacher."""
    import torch

    from envs.policies import LqgPolicy, ReferencePolicy, lqg_params

    from .common import RESIDUAL_ACTIONS, tuned_controllers, variant_files

    base = env.unwrapped  # the CabRide SB3 adapter under VecMonitor, the reward scaling and VecNormalize
    residual = base.config.action in RESIDUAL_ACTIONS
    if residual and teacher != "lqg":
        raise ValueError(
            f"action={base.config.action!r} imitates the LQG it adds to (imitate='lqg'), got imitate={teacher!r}"
        )
    if not residual:  # the teacher's gains: the variant's tuned file, tuned on the score for this model
        path = baselines or variant_files(bool(base.config.fleet))[0]
        gains = tuned_controllers(path, base.config)[teacher]["gains"]
    if residual:  # the environment adds the LQG command: the teacher's residual is zero (this fits the value function)
        policy = lambda obs: np.zeros((obs.shape[0], base.venv.core_spec.n_dampers), np.float32)  # noqa: E731
    elif teacher == "lqg":  # its Kalman filter has a state: one per environment, reset with the episodes
        spec, params = base.venv.core_spec, base.venv.params
        lqg = LqgPolicy(spec, params, lqg_params(spec, params, gains))
        policy = lambda obs: lqg(obs)  # noqa: E731
    else:
        reference = ReferencePolicy(teacher, base.venv, gains)
        policy = lambda obs: reference.predict(obs)[0]  # noqa: E731
    n_steps = base.config.n_steps
    obs = env.reset()
    observations, actions, rewards = [], [], []
    for t in range(episodes * n_steps):
        if teacher == "lqg" and not residual and t % n_steps == 0:  # the episodes start together
            lqg.reset(env.num_envs)
        a = policy(env.get_original_obs())
        observations.append(obs)
        actions.append(a)
        obs, r, done, _ = env.step(a)
        rewards.append(r)
    rewards = np.array(rewards)  # (T, N), normalised by VecNormalize
    returns = np.zeros_like(rewards)
    acc = np.zeros(rewards.shape[1])
    for t in range(len(rewards) - 1, -1, -1):  # episodes end together: reset the sum at each boundary
        acc = rewards[t] + gamma * acc * (0.0 if (t + 1) % n_steps == 0 else 1.0)
        returns[t] = acc
    X = torch.as_tensor(np.concatenate(observations), dtype=torch.float32)
    A = torch.as_tensor(np.concatenate(actions), dtype=torch.float32)
    R = torch.as_tensor(returns.reshape(-1), dtype=torch.float32)
    pol = algo.policy
    optim = torch.optim.Adam([p for n, p in pol.named_parameters() if n != "log_std"], lr=1e-3)
    for _ in range(30):
        perm = torch.randperm(len(X))
        for i in range(0, len(X), 2048):
            idx = perm[i : i + 2048]
            features = pol.extract_features(X[idx], pol.pi_features_extractor)
            latent_pi, latent_vf = pol.mlp_extractor(features)
            loss = ((pol.action_net(latent_pi) - A[idx]) ** 2).mean() + 0.5 * (
                (pol.value_net(latent_vf).squeeze(-1) - R[idx]) ** 2
            ).mean()
            optim.zero_grad()
            loss.backward()
            optim.step()
    what = "warm start: a zero residual on the LQG and its value function" if residual else f"imitated {teacher}"
    log(f"{what}, on {len(X)} samples: final loss {loss.item():.4f}")
