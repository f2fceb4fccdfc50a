"""SB3's SAC on the CabRide adapter: milliseconds per environment step with torch's default intra-op
threads and with one (``CabRideVecEnv(torch_threads=...)``), best of 3 runs of 400 steps after 200
of warm-up (gradient steps from the first), the runs interleaved.

    python docs/bench/sb3_threads.py      (docs/training.md, "Threads")
"""

import time

import torch
from stable_baselines3 import SAC

from envs.sb3 import CabRideVecEnv

DEFAULT = torch.get_num_threads()


def ms_per_step(threads: int | None, algo: SAC) -> float:
    torch.set_num_threads(DEFAULT if threads is None else threads)
    t0 = time.perf_counter()
    algo.learn(400, reset_num_timesteps=False)
    return 1e3 * (time.perf_counter() - t0) / 400


env = CabRideVecEnv(num_envs=1, torch_threads=None)
algo = SAC("MlpPolicy", env, learning_starts=0, seed=0, device="cpu")
algo.learn(200)  # compiles the environment, warms torch
best = {"default": float("inf"), "one": float("inf")}
for _ in range(3):
    best["default"] = min(best["default"], ms_per_step(None, algo))
    best["one"] = min(best["one"], ms_per_step(1, algo))
print(f"torch threads {DEFAULT} (default): {best['default']:.1f} ms per step; 1: {best['one']:.1f} ms per step")
