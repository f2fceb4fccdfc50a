"""The environments' benchmark rows (``env/*``, ``compile/env-*``), run by ``python -m train.bench``
beside the library's (:mod:`bench.library`, whose timing and table it uses: :mod:`bench.timing`).

- ``env/*``: CabRide steps per second: ``gym.make_vec`` (the natively batched vector env) and
  the SB3 adapter at n environments, vs Gymnasium's ``SyncVectorEnv`` of single environments;
  the vector env's step on each variant (``env/make_vec-<variant>``; the fleet's with its default
  ``trucks_per_batch``, again with a truck per sub-env, ``env/make_vec-fleet-per-env``, and with
  one truck for all, ``env/make_vec-fleet-one-truck``: the variant's sensor noise alone) and
  its reset (``env/reset``, ``env/reset-fleet``, ``env/reset-fleet-per-env``: the trucks drawn
  and their arrays rebuilt), each against CabRide-v0's.
- ``compile/env-*``: the first environment's construction and the first reset and step.
- ``start/*``: a new Python process's ``gym.make("CabRide-v0")``, reset and first step, from
  the interpreter's start: with an empty compilation cache (``start/cold``) and again with the
  cache the first one filled (``start/warm``, vs cold; :mod:`vehjax.compile_cache`). Full mode
  only (two processes of about 15 s).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from bench.timing import Row, Settings, measure, slowdown, target_rows


def bench_env(s: Settings) -> list[Row]:
    import gymnasium as gym  # (importing envs.bench imported envs, which registers CabRide-v0)

    from .sb3 import CabRideVecEnv  # here: without Stable-Baselines3 the runner skips this group

    rows: list[Row] = []
    rng = np.random.default_rng(0)

    def timed_steps(step, actions, n_steps):
        def run():
            for k in range(n_steps):
                step(actions[k % len(actions)])

        return run

    t0 = time.perf_counter()
    gym.make("CabRide-v0").close()  # builds the shared spec/params (discretisation, a_ref) once
    rows.append(
        Row(
            "compile/env-construction",
            1,
            time.perf_counter() - t0,
            None,
            note="first CabRide: model, discretisation, reference r.m.s. (shared by every later env)",
        )
    )
    vec_keys = {}
    for N in s.env_sizes:
        actions = rng.uniform(-1, 1, (8, N, 4)).astype(np.float32)
        env = gym.make_vec("CabRide-v0", num_envs=N)
        t0 = time.perf_counter()
        env.reset(seed=0)
        env.step(actions[0])
        rows.append(
            Row(
                "compile/env-make_vec-first-step",
                N,
                time.perf_counter() - t0,
                None,
                note="first reset + step (compiles them)",
            )
        )
        sb3 = CabRideVecEnv(num_envs=N)
        sb3.seed(0)
        sb3.reset()
        sb3.step(actions[0])
        t = measure(
            {"vec": timed_steps(env.step, actions, s.env_steps), "sb3": timed_steps(sb3.step, actions, s.env_steps)},
            s.repeats,
            0.0,
        )
        key = f"env/make_vec@{N}"
        vec_keys[N] = key
        rows.append(
            Row(
                "env/make_vec",
                N,
                t["vec"] / s.env_steps,
                N,
                note="gym.make_vec: one jitted vmapped step; seconds per vector step",
            )
        )
        rows.append(Row("env/sb3", N, t["sb3"] / s.env_steps, N, vs=key, note="envs.sb3.CabRideVecEnv.step"))
        rows += _variant_rows(s, N, env, actions, key, timed_steps)
        env.close()
        sb3.close()
    # Gymnasium's SyncVectorEnv of single environments
    N = s.sync_n
    actions = rng.uniform(-1, 1, (8, N, 4)).astype(np.float32)
    sync = gym.vector.SyncVectorEnv([lambda: gym.make("CabRide-v0") for _ in range(N)])
    t0 = time.perf_counter()
    sync.reset(seed=0)
    sync.step(actions[0])
    rows.append(
        Row(
            "compile/env-single-first-step", N, time.perf_counter() - t0, None, note="SyncVectorEnv: first reset + step"
        )
    )
    t = measure({"sync": timed_steps(sync.step, actions, s.sync_steps)}, s.repeats, 0.0)
    ref = vec_keys.get(N) or vec_keys[min(vec_keys, key=lambda m: abs(m - N))]
    rows.append(
        Row(
            "env/SyncVectorEnv",
            N,
            t["sync"] / s.sync_steps,
            N,
            vs=ref,
            note="gym.vector.SyncVectorEnv of gym.make('CabRide-v0'): a Python loop of jitted single steps",
        )
    )
    sync.close()
    if len(vec_keys) > 1:
        lo, hi = min(vec_keys), max(vec_keys)
        for r in rows:
            if r.key == vec_keys[hi]:
                r.vs = vec_keys[lo]
    return rows


def _variant_rows(s: Settings, N: int, env, actions, key: str, timed_steps) -> list[Row]:
    """The variants' vector steps and the fleet's reset against CabRide-v0's at N sub-envs."""
    import gymnasium as gym

    from . import VARIANTS

    rows = []
    variants = {name: gym.make_vec(name, num_envs=N) for name in VARIANTS if name != "CabRide-v0"}
    variants["CabRideFleet-per-env"] = gym.make_vec("CabRideFleet-v0", num_envs=N, trucks_per_batch=N)
    variants["CabRideFleet-one-truck"] = gym.make_vec("CabRideFleet-v0", num_envs=N, trucks_per_batch=1)
    for v in variants.values():
        v.reset(seed=0)
        v.step(actions[0])
    steps = {name: timed_steps(v.step, actions, s.env_steps) for name, v in variants.items()}
    t = measure(steps, s.repeats, 0.0)
    fleet, per_env = variants["CabRideFleet-v0"], variants["CabRideFleet-per-env"]
    for name in variants:
        short = name.removeprefix("CabRide").removesuffix("-v0").lower()
        note = f"gym.make_vec('{name}').step; seconds per vector step"
        if name == "CabRideFleet-v0":
            note += f" ({fleet.unwrapped.trucks_per_batch} trucks, the default trucks_per_batch)"
        if name == "CabRideFleet-per-env":
            note = "gym.make_vec('CabRideFleet-v0', trucks_per_batch=N).step: a truck per sub-env"
        if name == "CabRideFleet-one-truck":
            note = "gym.make_vec('CabRideFleet-v0', trucks_per_batch=1).step: one truck (the variant's floor)"
        rows.append(Row(f"env/make_vec-{short}", N, t[name] / s.env_steps, N, vs=key, note=note))
    resets = {
        "plain": lambda: env.reset(seed=1),
        "fleet": lambda: fleet.reset(seed=1),
        "per-env": lambda: per_env.reset(seed=1),
    }
    t = measure(resets, s.repeats, 0.0)
    rows.append(Row("env/reset", N, t["plain"], N, note="gym.make_vec('CabRide-v0').reset: N roads"))
    what = "N roads and {} trucks drawn, their systems discretised (jitted, vmapped)"
    for name, trucks in (("fleet", fleet.unwrapped.trucks_per_batch), ("per-env", N)):
        rows.append(
            Row(
                "env/reset-fleet" + ("" if name == "fleet" else "-per-env"),
                N,
                t[name],
                N,
                vs=f"env/reset@{N}",
                note=f"CabRideFleet-v0 reset: {what.format(trucks)}",
            )
        )
    for v in variants.values():
        v.close()
    return rows


_START = (
    "import gymnasium as gym, numpy as np, envs; e = gym.make('CabRide-v0'); e.reset(seed=0); "
    "e.step(np.zeros(4, np.float32))"
)


def bench_start(s: Settings) -> list[Row]:
    """``start/cold`` and ``start/warm``: the module docstring's (wall time of the whole process)."""
    if s.quick:
        return []
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "VEHJAX_CACHE_DIR": cache, "VEHJAX_COMPILE_CACHE": "1"}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", _START], env=env, check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
    note = "a new process: gym.make('CabRide-v0'), reset, one step"
    return [
        Row("start/cold", 1, times[0], None, note=note + ", empty compilation cache"),
        Row("start/warm", 1, times[1], None, vs="start/cold@1", note=note + ", the cache of the cold run"),
    ]


def targets(result: dict) -> list[dict]:
    """The environments' targets read off the rows (:func:`bench.library.targets`' form)."""
    slower = slowdown(result)
    checks = []
    checks.append(
        (
            "N = 64: vector env >= 20x Gymnasium's SyncVectorEnv",
            slower("env/SyncVectorEnv@64", "env/make_vec@64"),
            lambda x: x >= 20.0,
            None,
        )
    )
    checks.append(
        (
            "N = 64: SB3 adapter >= 20x Gymnasium's SyncVectorEnv",
            slower("env/SyncVectorEnv@64", "env/sb3@64"),
            lambda x: x >= 20.0,
            None,
        )
    )
    n = max((r["n"] for r in result["rows"] if r["name"] == "env/make_vec-fleet"), default=None)
    if n is not None and n >= 4096:
        checks.append(
            (
                f"N = {n}: CabRideFleet-v0's vector step (the default trucks_per_batch) <= 2x CabRide-v0's",
                slower(f"env/make_vec-fleet@{n}", f"env/make_vec@{n}"),
                lambda x: x <= 2.0,
                slower(f"env/make_vec-fleet-one-truck@{n}", f"env/make_vec@{n}"),  # its sensors' noise, one truck
            )
        )
        episode = slower(f"env/reset-fleet@{n}", f"env/make_vec-fleet@{n}")
        checks.append(
            (
                f"N = {n}: CabRideFleet-v0's reset < 5 % of a 1000-step episode (its share)",
                None if episode is None else episode / 1000,
                lambda x: x < 0.05,
                0.05,
            )
        )
    return target_rows(checks)


GROUPS = {"env": bench_env, "start": bench_start}
