r"""The library's benchmarks, side by side in one run: ``python -m vehjax.bench [--quick] [--json]
[--out FILE] [--only GROUPS]``. The environments' rows are in :mod:`envs.bench`; ``python -m
train.bench`` runs every row of both in one process (the tables in the README and
docs/performance.md come from it).

Every row is measured in the same process on the same machine, so the ratios between rows are
what to read (absolute times on a shared machine move with its load). Rows:

The linear rows (assembly, sim, limit, grad) run truck48 with its bump stops removed
(:func:`vehjax.without_bump_stops`: the linear truck their history was measured on); the
``stops`` rows time the preset as shipped, stops and all, against it.

- ``assembly/*``: M, C, K of ``n`` truck48 parameter variants, ``jax.vmap`` (one jitted call)
  vs a plain NumPy loop over the variants (the same formulas, written in NumPy).
- ``sim/*``: truck48, passive dampers through the semi-active update (default damper lag),
  ``steps`` steps at 100 Hz from rest over ISO 8608 class-C roads, for ``n`` environments: the
  JAX batched ``rollout`` (``jit(vmap(...))``, float32 like the environment, the whole trajectory
  returned), the same with only the final state returned (the time stepping without the
  trajectory's memory traffic), a NumPy reference with the same discretised matrices (a Python
  loop over environments and steps; for large ``n`` timed on a subset of environments and
  scaled, noted), NumPy vectorised over the environments, and ``scipy.integrate.solve_ivp``
  (RK45) for n = 1. A passive controller reads no sensor, so neither side computes q̈, the
  damper-end accelerations or the velocity estimators, and the JAX rollout runs it open loop
  (its commands, the damper lag and each step's ns × ns solve computed before the loop over the
  states: once for the whole batch, its command being shared), while the NumPy reference solves
  per environment and step, as a loop over :func:`vehjax.simulate.step` would;
  ``sim/numpy-loop-open`` (n = 1024) is the per-environment loop given the same precomputation
  (the like-for-like algorithm).
- ``limit/*``: the bare batched product of the same shape, ``X @ Phi.T`` with X (n, n_state),
  ``steps`` times in a ``lax.scan``: the hardware limit of the time stepping. ``+store`` also
  stores every X (the trajectory's memory traffic). A ``sim`` row's ratio against it is the
  simulator's overhead.
- ``stops/*``: ``sim/jax-stops``, the passive rollout of the preset truck48 with its eight bump
  stops (four cab mounts, four axle), against ``sim/jax-no-stops``, the same without them (the
  closed loop's exact step vs the sub-stepped, Newton-solved one; a fixed Newton count, so the
  cost does not depend on how often the stops are in contact).
- ``grad/*``: a 10 s time-domain loss (mean squared driver-seat acceleration, float64) and its
  gradient with respect to every mount stiffness and damping (reverse mode through the scan);
  ``-unroll8``: the same pair with ``SimConfig(unroll=8)``.
- ``compile/*``: lowering + XLA compilation of each jitted entry point, reported apart from the
  run times above.

Columns: ``seconds`` is the time of one unit of the row (one batched call; for ``env`` rows one
vector step), the best of a few repeats, repeats of rows that are compared interleaved;
``steps_per_s`` is its work rate (environment-steps per second; variants per second for
assembly); ``ratio`` is this row's time per unit of work over the ``vs`` row's
(``steps_per_s[vs] / steps_per_s``): above 1 this row is slower. So a ``sim/jax`` row's ratio is
its overhead over the hardware limit, a baseline row's ratio is JAX's speed-up over it, and a
``compile`` row's ratio is compile time over one run.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import functools
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

DT = 0.01
SPEED = 60 / 3.6  # m/s: class-C road at 60 km/h
SCHEMA_KEYS = ("name", "n", "seconds", "steps_per_s", "ratio", "vs")
GRAD_UNROLL = 8  # SimConfig.unroll of the unrolled gradient rows


@dataclasses.dataclass
class Row:
    name: str
    n: int
    seconds: float
    work: float | None  # units of work in one run (environment-steps, variants); None: no rate
    vs: str | None = None
    note: str | None = None
    ratio: float | None = None

    @property
    def key(self) -> str:
        return f"{self.name}@{self.n}"

    @property
    def steps_per_s(self) -> float | None:
        return None if self.work is None else self.work / self.seconds

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "n": self.n,
            "seconds": self.seconds,
            "steps_per_s": self.steps_per_s,
            "ratio": self.ratio,
            "vs": self.vs,
            "note": self.note,
        }


@dataclasses.dataclass(frozen=True)
class Settings:
    quick: bool
    assembly_n: int
    sizes: tuple[int, ...]  # sim/limit batch sizes
    steps: int  # simulated steps per run
    numpy_loop_max_envs: int  # the NumPy loop is timed on at most this many environments, then scaled
    numpy_vector_sizes: tuple[int, ...]
    env_sizes: tuple[int, ...]  # these four: the environments' rows (envs.bench), which share the settings
    sync_n: int
    env_steps: int  # vector steps per timed sample
    sync_steps: int
    grad_steps: int
    repeats: int
    f64_size: int | None  # also run the float64 simulation at this size (None: skip)
    min_sample_s: float  # a timed sample repeats fast calls until it lasts this long

    @staticmethod
    def make(quick: bool) -> Settings:
        if quick:
            return Settings(True, 500, (1, 64, 256), 200, 4, (64,), (16,), 16, 20, 3, 200, 2, None, 0.05)
        return Settings(
            False, 10_000, (1, 64, 1024, 4096), 1000, 32, (64, 1024), (64, 4096), 64, 50, 10, 1000, 5, 1024, 0.2
        )


# ---------------------------------------------------------------------------------------------
# Timing


def _block(x):
    return jax.block_until_ready(x)


def _sample(fn: Callable[[], object], number: int) -> float:
    t0 = time.perf_counter()
    for _ in range(number):
        out = _block(fn())
    dt = (time.perf_counter() - t0) / number
    del out
    return dt


def measure(
    fns: dict[str, Callable[[], object]], repeats: int, min_sample_s: float = 0.1, budget_s: float = 40.0
) -> dict[str, float]:
    """Best time of one call of each function. Warm-up call first; then up to ``repeats`` rounds
    in which every function is timed once (interleaved, so a burst of load hits all of them
    alike; a function slower than ``budget_s / repeats`` gets fewer rounds, at least 2); calls
    faster than ``min_sample_s`` are repeated within a sample and averaged."""
    number, rounds = {}, {}
    for k, f in fns.items():
        t = _sample(f, 1)
        number[k] = max(1, math.ceil(min_sample_s / max(t, 1e-6))) if t < min_sample_s else 1
        rounds[k] = min(repeats, max(2, int(budget_s / max(t * number[k], 1e-9))))
    best = {k: math.inf for k in fns}
    for i in range(repeats):
        for k, f in fns.items():
            if i < rounds[k]:
                best[k] = min(best[k], _sample(f, number[k]))
    return best


def compile_seconds(jitted, *args):
    """``(seconds, compiled)``: lowering plus XLA compilation of ``jitted`` for ``args``."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return time.perf_counter() - t0, compiled


# ---------------------------------------------------------------------------------------------
# Machine


def machine_info(settings: Settings) -> dict:
    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    versions = {"python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__}
    for mod in ("jaxlib", "scipy", "gymnasium", "stable_baselines3"):
        try:
            versions[mod] = __import__(mod).__version__
        except ImportError:
            pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "versions": versions,
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "mode": "quick" if settings.quick else "full",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


# ---------------------------------------------------------------------------------------------
# The model and roads


@functools.cache
def _truck():
    """truck48 without its bump stops: the linear truck of the linear rows."""
    import vehjax

    return vehjax.without_bump_stops(vehjax.load_model("truck48"))


def _roads(n: int, steps: int, seed: int = 0) -> np.ndarray:
    """(n, steps + 1, 4) class-C road channels at 60 km/h, one road per environment (float64)."""
    from vehjax import road

    model = _truck()
    x, y = model.road_channel_positions()
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    out = []
    with jax.enable_x64(True):
        for start in range(0, n, 1024):  # in chunks: the generator's FFT grid is large
            out.append(np.asarray(road.iso8608_channels_batch(keys[start : start + 1024], "C", SPEED, DT, steps, x, y)))
    return np.concatenate(out)


def _system(dtype):
    """The truck's continuous and discrete system (computed in float64), cast to ``dtype``."""
    from vehjax.assembly import as_jax
    from vehjax.simulate import discrete_system

    model = _truck()
    with jax.enable_x64(True):
        sys64, disc64 = discrete_system(model.topology, as_jax(model.params), DT)
        sys_np = jax.tree_util.tree_map(np.asarray, sys64)
        disc_np = jax.tree_util.tree_map(np.asarray, disc64)
    cast = lambda t: jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), t)  # noqa: E731
    return cast(sys_np), cast(disc_np)


# ---------------------------------------------------------------------------------------------
# Assembly: a plain NumPy implementation of M, C, K


def numpy_matrices(topology, params):
    """``(M, C, K)`` of one parameter set in plain NumPy: what one would write without JAX (the
    formulas of :mod:`vehjax.assembly`, gravity stiffness excepted)."""
    nb, n = topology.n_bodies, topology.n_dof

    def lever(r):  # (k, 3) -> (k, 3, 6): [I, -skew(r)]
        G = np.zeros((r.shape[0], 3, 6))
        G[:, [0, 1, 2], [0, 1, 2]] = 1.0
        x, y, z = r[:, 0], r[:, 1], r[:, 2]
        G[:, 0, 4], G[:, 0, 5] = z, -y
        G[:, 1, 3], G[:, 1, 5] = -z, x
        G[:, 2, 3], G[:, 2, 4] = y, -x
        return G

    def scatter(owner, G):
        J = np.zeros((G.shape[0], 3, n))
        for k, b in enumerate(owner):
            if b >= 0:
                J[k, :, 6 * b : 6 * b + 6] = G[k]
        return J

    body, mount = params["body"], params["mount"]
    cg, at, axes = body["cg"], mount["at"], mount["axes"]
    to = np.asarray(topology.mount_to)
    r_body = at - cg[np.asarray(topology.mount_body)]
    r_to = at - cg[np.where(to >= 0, to, 0)]
    J = scatter(topology.mount_body, lever(r_body)) - scatter(topology.mount_to, lever(r_to))
    B = np.einsum("mak,mkn->man", axes, J)
    K = np.einsum("man,ma,mak->nk", B, mount["stiffness"], B)
    C = np.einsum("man,ma,mak->nk", B, mount["damping"], B)
    M = np.zeros((n, n))
    for b in range(nb):
        M[6 * b : 6 * b + 3, 6 * b : 6 * b + 3] = body["mass"][b] * np.eye(3)
        M[6 * b + 3 : 6 * b + 6, 6 * b + 3 : 6 * b + 6] = body["inertia"][b]
    return M, C, K


def _param_variants(n: int, seed: int = 0) -> dict:
    """``n`` truck48 parameter sets: stiffness, damping and masses scaled by U(0.8, 1.2)."""
    rng = np.random.default_rng(seed)
    base = _truck().params
    out = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (n,) + a.shape).copy(), base)
    for key in ("stiffness", "damping"):
        out["mount"][key] = out["mount"][key] * rng.uniform(0.8, 1.2, out["mount"][key].shape)
    out["body"]["mass"] = out["body"]["mass"] * rng.uniform(0.8, 1.2, out["body"]["mass"].shape)
    return out


def bench_assembly(s: Settings) -> list[Row]:
    from vehjax.assembly import as_jax, batched_matrices

    model = _truck()
    topo = model.topology
    if topo.gravity:
        raise RuntimeError("the NumPy assembly reference has no gravity stiffness")
    n = s.assembly_n
    variants = _param_variants(n)
    with jax.enable_x64(True):
        pj = as_jax(variants)
        fn = jax.jit(functools.partial(batched_matrices, topo))
        t_compile, compiled = compile_seconds(fn, pj)
        one = jax.tree_util.tree_map(lambda a: a[n - 1], variants)
        M, C, K = (np.asarray(a[n - 1]) for a in compiled(pj))
        Mn, Cn, Kn = numpy_matrices(topo, one)
        for a, b in ((M, Mn), (C, Cn), (K, Kn)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9 * np.abs(b).max())
        params_list = [jax.tree_util.tree_map(lambda a, i=i: a[i], variants) for i in range(n)]
        times = measure(
            {
                "jax": lambda: compiled(pj),
                "numpy": lambda: [numpy_matrices(topo, p) for p in params_list],
            },
            s.repeats,
            s.min_sample_s,
        )
    return [
        Row("assembly/jax-vmap", n, times["jax"], n, note="float64; M, C, K of every variant in one jitted vmap call"),
        Row(
            "assembly/numpy-loop",
            n,
            times["numpy"],
            n,
            vs=f"assembly/jax-vmap@{n}",
            note="float64; Python loop, NumPy einsum per variant",
        ),
        Row("compile/assembly-jax-vmap", n, t_compile, None, vs=f"assembly/jax-vmap@{n}"),
    ]


# ---------------------------------------------------------------------------------------------
# Simulation: NumPy reference of vehjax.simulate.step (passive command, same matrices)


class NumpySim:
    """What a passive rollout of :func:`vehjax.simulate.step` computes, in NumPy, on one state (2n,)
    or a batch (N, 2n): the same discretised matrices, the same semi-active update (the ns × ns
    solve) and damper lag. Not q̈ or the sensor signals: only a controller that reads them needs
    them, and the passive rollout leaves them out too."""

    def __init__(self, sys, disc, config):
        self.s, self.d, self.cfg = sys, disc, config
        self.n = sys.M.shape[0]
        self.lag = math.exp(-config.dt / config.damper_lag) if config.damper_lag > 0 else None
        self.eye = np.eye(sys.b.shape[0], dtype=sys.M.dtype)
        # transposes, made contiguous once
        self.T = {k: np.ascontiguousarray(getattr(disc, k).T) for k in ("Phi", "Gu0", "Gu1", "Gv", "E0", "E1", "V")}
        self.lT = np.ascontiguousarray(sys.l.T)

    def initial(self, batch=()):
        s, dtype = self.s, self.s.M.dtype
        ns = s.b.shape[0]
        return [np.zeros(batch + (2 * self.n,), dtype), np.broadcast_to(s.c_nom, batch + (ns,)).copy()]

    def coefficients(self, c, command):
        """(c0, c1) of a step, as :func:`vehjax.simulate.damper_coefficients`."""
        command = np.clip(command, self.s.c_min, self.s.c_max)
        if self.lag is None:
            return command, command
        return c, command + (c - command) * self.lag

    def free_response(self, x, u0, u1, c0, c1):
        """y (the state at the step's end before the implicit damper correction) and dc1."""
        s, T = self.s, self.T
        udot = (u1 - u0) / self.cfg.dt
        dc0, dc1 = c0 - s.c_nom, c1 - s.c_nom
        road_v = udot @ self.lT
        g0 = dc0 * (x @ T["V"] - road_v)
        return x @ T["Phi"] + u0 @ T["Gu0"] + u1 @ T["Gu1"] + udot @ T["Gv"] + g0 @ T["E0"] - (dc1 * road_v) @ T[
            "E1"
        ], dc1

    def step(self, state, u0, u1, command):
        T = self.T
        x, c = state
        c0, c1 = self.coefficients(c, command)
        y, dc1 = self.free_response(x, u0, u1, c0, c1)
        A = self.eye - self.d.S * dc1[..., None, :]
        z = np.linalg.solve(A, (y @ T["V"])[..., None])[..., 0]
        return [y + (dc1 * z) @ T["E1"], c1]

    def run_one(self, road, command):
        """One environment: road (T+1, n_road) -> states x (T+1, 2n)."""
        state = self.initial()
        xs = np.empty((road.shape[0], 2 * self.n), road.dtype)
        for k in range(road.shape[0] - 1):
            xs[k] = state[0]
            state = self.step(state, road[k], road[k + 1], command)
        xs[-1] = state[0]
        return xs

    def run_loop(self, roads, command):
        """The per-environment loop: (N, T+1, n_road) -> (N, T+1, 2n)."""
        return np.stack([self.run_one(r, command) for r in roads])

    def schedule(self, command, n_steps):
        """What the open-loop JAX rollout computes before its loop, for a command shared by every
        environment: each step's coefficients (c0, c1) and the inverse of its ns × ns matrix."""
        c, c0s, c1s = np.asarray(self.s.c_nom), [], []
        for _ in range(n_steps):
            c0, c = self.coefficients(c, command)
            c0s.append(c0)
            c1s.append(c)
        c0s, c1s = np.array(c0s), np.array(c1s)
        return c0s, c1s, np.linalg.inv(self.eye - self.d.S * (c1s - self.s.c_nom)[:, None, :])

    def run_loop_open(self, roads, sched):
        """The per-environment loop with the schedule given (the JAX open-loop rollout's algorithm):
        a 4 × 4 product with each step's inverse instead of a solve."""
        T = self.T
        c0s, c1s, invs = sched
        out = []
        for road in roads:
            x = np.zeros(2 * self.n, road.dtype)
            xs = np.empty((road.shape[0], 2 * self.n), road.dtype)
            for k in range(road.shape[0] - 1):
                xs[k] = x
                y, dc1 = self.free_response(x, road[k], road[k + 1], c0s[k], c1s[k])
                x = y + (dc1 * (invs[k] @ (y @ T["V"]))) @ T["E1"]
            xs[-1] = x
            out.append(xs)
        return np.stack(out)

    def run_vectorised(self, roads, command):
        """All environments at once, a Python loop over the steps only."""
        N, T1 = roads.shape[:2]
        state = self.initial((N,))
        xs = np.empty((N, T1, 2 * self.n), roads.dtype)
        for k in range(T1 - 1):
            xs[:, k] = state[0]
            state = self.step(state, roads[:, k], roads[:, k + 1], command)
        xs[:, -1] = state[0]
        return xs


def _solve_ivp_run(sys, road, steps):
    """The passive truck by ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-6, atol 1e-9, max_step dt)
    on the piecewise-linear road: what one would write without a discretisation."""
    from scipy.integrate import solve_ivp

    n = sys.M.shape[0]
    MinvK, MinvC = sys.Minv @ sys.K, sys.Minv @ sys.C
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-MinvK, -MinvC]])
    Bu = np.vstack([np.zeros_like(sys.Kr), sys.Minv @ sys.Kr])
    Bv = np.vstack([np.zeros_like(sys.Cr), sys.Minv @ sys.Cr])
    slope = np.diff(road, axis=0) / DT

    def rhs(t, x):
        k = min(int(t / DT), steps - 1)
        return A @ x + Bu @ (road[k] + slope[k] * (t - k * DT)) + Bv @ slope[k]

    t_eval = np.arange(steps + 1) * DT
    sol = solve_ivp(
        rhs, (0.0, steps * DT), np.zeros(2 * n), method="RK45", t_eval=t_eval, rtol=1e-6, atol=1e-9, max_step=DT
    )
    return sol.y.T


def _check_numpy_reference(steps: int = 100):
    """The NumPy reference reproduces the JAX rollout (float64, one environment), at the nominal
    command (the benchmarked one) and at the dampers' maxima (where the semi-active update, its
    solve and the lag from nominal to the command do work)."""
    from vehjax import control
    from vehjax.simulate import SimConfig, rollout

    sys, disc = _system(np.float64)
    road = _roads(1, steps, seed=7)[0]
    cfg = SimConfig(dt=DT)
    nps = NumpySim(sys, disc, cfg)
    for command in (np.asarray(control.passive_params(_truck())["c"], np.float64), np.asarray(sys.c_max, np.float64)):
        with jax.enable_x64(True):
            traj = rollout(sys, disc, cfg, jnp.asarray(road), control.passive(), {"c": jnp.asarray(command)})
            x = np.asarray(traj.x)
        for what, ref in (
            ("", nps.run_one(road, command)),
            (" (open loop)", nps.run_loop_open(road[None], nps.schedule(command, steps))[0]),
        ):
            err = np.abs(x - ref).max() / np.abs(ref).max()
            if not err < 1e-9:
                raise RuntimeError(f"NumPy reference{what} differs from the JAX rollout: relative error {err:.2e}")


def _sim_functions(sys, disc, steps):
    """The jitted JAX entry points of the simulation rows (statics closed over)."""
    from vehjax import control
    from vehjax.simulate import SimConfig, initial_state, rollout, rollout_from

    cfg = SimConfig(dt=DT)
    ctrl = control.passive()

    def traj(sys, disc, cp, roads):
        return jax.vmap(lambda r: rollout(sys, disc, cfg, r, ctrl, cp))(roads)

    def final(sys, disc, cp, roads):
        def one(r):
            state = initial_state(sys)
            _, last, _ = rollout_from(sys, disc, cfg, r, ctrl, cp, state, ctrl.init(cp, sys.b.shape[0]))
            return last.x

        return jax.vmap(one)(roads)

    def bare(X0, Phi):
        return jax.lax.scan(lambda X, _: (X @ Phi.T, None), X0, None, length=steps)[0]

    def bare_store(X0, Phi):
        return jax.lax.scan(lambda X, _: (X @ Phi.T, X), X0, None, length=steps)

    return cfg, {
        "traj": jax.jit(traj),
        "final": jax.jit(final),
        "bare": jax.jit(bare),
        "bare_store": jax.jit(bare_store),
    }


def bench_sim(s: Settings, dtype=np.float32, sizes=None, baselines=True) -> list[Row]:
    from vehjax import control

    tag = "" if dtype == np.float32 else "-f64"
    dname = np.dtype(dtype).name
    sizes = s.sizes if sizes is None else sizes
    steps = s.steps
    rows: list[Row] = []
    sys, disc = _system(dtype)
    cfg, fns = _sim_functions(sys, disc, steps)
    command = np.asarray(control.passive_params(_truck())["c"], dtype)
    nps = NumpySim(sys, disc, cfg)
    all_roads = _roads(max(sizes), steps).astype(dtype)
    ctx = jax.enable_x64(True) if dtype == np.float64 else contextlib.nullcontext()
    with ctx:
        sysj, discj = (jax.tree_util.tree_map(jnp.asarray, t) for t in (sys, disc))
        cp = {"c": jnp.asarray(command)}
        Phi = jnp.asarray(disc.Phi)
        for N in sizes:
            roads_np = all_roads[:N]
            roads = jnp.asarray(roads_np)
            X0 = jnp.full((N, Phi.shape[0]), 1e-3, dtype)
            work = N * steps
            compiled, tc = {}, {}
            for k, args in (
                ("traj", (sysj, discj, cp, roads)),
                ("final", (sysj, discj, cp, roads)),
                ("bare", (X0, Phi)),
                ("bare_store", (X0, Phi)),
            ):
                if k in ("final", "bare_store") and N < 1024 and not s.quick:
                    continue
                tc[k], compiled[k] = compile_seconds(fns[k], *args)
            calls = {
                "traj": lambda compiled=compiled, roads=roads: compiled["traj"](sysj, discj, cp, roads),
                "bare": lambda compiled=compiled, X0=X0: compiled["bare"](X0, Phi),
            }
            if "final" in compiled:
                calls["final"] = lambda compiled=compiled, roads=roads: compiled["final"](sysj, discj, cp, roads)
                calls["bare_store"] = lambda compiled=compiled, X0=X0: compiled["bare_store"](X0, Phi)
            # the NumPy baselines are timed interleaved with the JAX rows they are compared to
            # (a change of the machine's load between them would move their ratios)
            k_env = min(N, s.numpy_loop_max_envs)
            sub = roads_np[:k_env]
            if baselines:
                calls["loop"] = lambda sub=sub: nps.run_loop(sub, command)
                if N == 1024:  # the schedule is once per batch: left out of the per-environment time that is scaled
                    sched = nps.schedule(command, steps)
                    calls["loop_open"] = lambda sub=sub, sched=sched: nps.run_loop_open(sub, sched)
                if N in s.numpy_vector_sizes:
                    calls["vec"] = lambda roads_np=roads_np: nps.run_vectorised(roads_np, command)
            t = measure(calls, s.repeats, s.min_sample_s)
            bare_key = f"limit/bare-product{tag}@{N}"
            jax_key = f"sim/jax{tag}@{N}"
            rows.append(
                Row(
                    f"limit/bare-product{tag}",
                    N,
                    t["bare"],
                    work,
                    note=f"{dname}; X ({N}, {Phi.shape[0]}) @ Phi.T, {steps} times in lax.scan",
                )
            )
            if "bare_store" in t:
                rows.append(
                    Row(
                        f"limit/bare-product+store{tag}",
                        N,
                        t["bare_store"],
                        work,
                        vs=bare_key,
                        note="the same, storing every X (a trajectory's memory traffic)",
                    )
                )
            rows.append(
                Row(
                    f"sim/jax{tag}",
                    N,
                    t["traj"],
                    work,
                    vs=bare_key,
                    note=f"{dname}; jit(vmap(rollout)), whole trajectory returned",
                )
            )
            if "final" in t:
                rows.append(
                    Row(
                        f"sim/jax-state-only{tag}",
                        N,
                        t["final"],
                        work,
                        vs=bare_key,
                        note="the same stepping, final state returned (no trajectory stored)",
                    )
                )
            rows.append(Row(f"compile/sim-jax{tag}", N, tc["traj"], None, vs=jax_key))
            if not baselines:
                continue
            # NumPy per-environment loop: timed on at most numpy_loop_max_envs environments, scaled
            scale = N / k_env
            note = f"{dname}; Python loop over environments and steps" + (
                f"; timed on {k_env} environments, x{scale:g}" if k_env < N else ""
            )
            rows.append(Row("sim/numpy-loop" + tag, N, t["loop"] * scale, work, vs=jax_key, note=note))
            if "loop_open" in t:
                rows.append(
                    Row(
                        "sim/numpy-loop-open" + tag,
                        N,
                        t["loop_open"] * scale,
                        work,
                        vs=jax_key,
                        note=note + "; the JAX open-loop algorithm: coefficients and 4 x 4 inverses first, once",
                    )
                )
            if "vec" in t:
                rows.append(
                    Row(
                        "sim/numpy-vectorised" + tag,
                        N,
                        t["vec"],
                        work,
                        vs=jax_key,
                        note=f"{dname}; NumPy over all environments, Python loop over steps",
                    )
                )
            if N == 1:
                sys64, _ = _system(np.float64)
                road64 = roads_np[0].astype(np.float64)
                t_ivp = measure(
                    {"ivp": lambda sys64=sys64, road64=road64: _solve_ivp_run(sys64, road64, steps)}, 1, 0.0
                )["ivp"]
                rows.append(
                    Row(
                        "sim/solve_ivp",
                        1,
                        t_ivp,
                        steps,
                        vs=jax_key,
                        note="float64; RK45, rtol 1e-6, atol 1e-9, max_step dt",
                    )
                )
    return rows


# ---------------------------------------------------------------------------------------------
# Gradient


def bench_grad(s: Settings) -> list[Row]:
    from vehjax import control
    from vehjax.assembly import as_jax
    from vehjax.simulate import SimConfig, discretize, linear_system, output_names, outputs, rollout

    model = _truck()
    topo = model.topology
    steps = s.grad_steps
    iz = output_names(topo).index("driver_seat.az")
    rows: list[Row] = []
    road = _roads(1, steps, seed=3)[0]
    with jax.enable_x64(True):
        base = as_jax(model.params)
        u = jnp.asarray(road)
        cp = as_jax(control.passive_params(model))
        theta = {"stiffness": base["mount"]["stiffness"], "damping": base["mount"]["damping"]}

        def make_loss(**config):
            cfg = SimConfig(dt=DT, **config)

            def loss(theta, base, u, cp):
                p = dict(base, mount=dict(base["mount"], **theta))
                sys = linear_system(topo, p)
                traj = rollout(sys, discretize(sys, DT), cfg, u, control.passive(), cp)
                return jnp.mean(outputs(sys, traj)[:, iz] ** 2)

            return loss

        args = (theta, base, u, cp)
        unrolled = make_loss(unroll=GRAD_UNROLL)
        fns = {
            "forward": jax.jit(make_loss()),
            "reverse": jax.jit(jax.grad(make_loss())),
            f"forward-unroll{GRAD_UNROLL}": jax.jit(unrolled),
            f"reverse-unroll{GRAD_UNROLL}": jax.jit(jax.grad(unrolled)),
        }
        compiled, tc = {}, {}
        for k, f in fns.items():
            tc[k], compiled[k] = compile_seconds(f, *args)
        t = measure({k: functools.partial(c, *args) for k, c in compiled.items()}, s.repeats, s.min_sample_s)
    n_par = theta["stiffness"].size + theta["damping"].size
    fwd, fwd_u = "grad/forward@1", f"grad/forward-unroll{GRAD_UNROLL}@1"
    rows.append(
        Row(
            "grad/forward",
            1,
            t["forward"],
            steps,
            note=f"float64; mean(seat az^2) over {steps * DT:g} s: system, discretisation, rollout, outputs",
        )
    )
    rows.append(
        Row(
            "grad/reverse",
            1,
            t["reverse"],
            steps,
            vs=fwd,
            note=f"jax.grad w.r.t. all {n_par} mount stiffnesses and dampings",
        )
    )
    rows.append(
        Row(
            f"grad/forward-unroll{GRAD_UNROLL}",
            1,
            t[f"forward-unroll{GRAD_UNROLL}"],
            steps,
            vs=fwd,
            note=f"SimConfig(unroll={GRAD_UNROLL}): {GRAD_UNROLL} steps per loop iteration",
        )
    )
    rows.append(
        Row(
            f"grad/reverse-unroll{GRAD_UNROLL}",
            1,
            t[f"reverse-unroll{GRAD_UNROLL}"],
            steps,
            vs=fwd_u,
            note=f"the same gradient, SimConfig(unroll={GRAD_UNROLL})",
        )
    )
    for k in fns:
        rows.append(Row(f"compile/grad-{k}", 1, tc[k], None, vs=f"grad/{k}@1"))
    return rows


# ---------------------------------------------------------------------------------------------
# Driver


def _fill_ratios(rows: list[Row]) -> None:
    by_key = {r.key: r for r in rows}
    for r in rows:
        if r.vs is None:
            continue
        other = by_key[r.vs]
        if r.work is None:  # compile rows: seconds over one run of the row they compile
            r.ratio = r.seconds / other.seconds
        else:
            r.ratio = other.steps_per_s / r.steps_per_s


def bench_stops(s: Settings) -> list[Row]:
    """``sim/jax-stops``: the passive rollout of the preset truck48 with its bump stops (whole
    trajectory, float32) against the same truck without them (``sim/jax-no-stops``), in the same
    run: the cost of the stops' sub-stepped, Newton-solved step (and of leaving the open loop,
    which a model with stops cannot use)."""
    from vehjax import control
    from vehjax.assembly import as_jax
    from vehjax.simulate import SimConfig, discrete_system, rollout

    cfg, ctrl = SimConfig(dt=DT), control.passive()
    rows: list[Row] = []
    systems = {}
    import vehjax

    for label, model in (("plain", _truck()), ("stops", vehjax.load_model("truck48"))):
        with jax.enable_x64(True):
            sys64, disc64 = discrete_system(model.topology, as_jax(model.params), DT)
        systems[label] = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a), jnp.float32), (sys64, disc64))
    run = jax.jit(lambda sys, disc, cp, roads: jax.vmap(lambda r: rollout(sys, disc, cfg, r, ctrl, cp).x)(roads))
    for N in [n for n in s.sizes if n <= 1024]:
        roads = jnp.asarray(_roads(N, s.steps), jnp.float32)
        calls = {}
        for label, (system, disc) in systems.items():
            cp = {"c": system.c_nom}
            _block(run(system, disc, cp, roads))  # compile
            calls[label] = lambda a=system, d=disc, cp=cp, r=roads: _block(run(a, d, cp, r))
        t = measure(calls, s.repeats, s.min_sample_s)
        work = N * s.steps
        key = f"sim/jax-no-stops@{N}"
        plain_note, stops_note = "float32; passive truck48 without stops, whole trajectory", "the preset, 8 stops"
        rows.append(Row("sim/jax-no-stops", N, t["plain"], work, note=plain_note))
        rows.append(Row("sim/jax-stops", N, t["stops"], work, vs=key, note=stops_note))
    return rows


def bench_f64(s: Settings) -> list[Row]:
    """The float64 simulation at ``f64_size`` (none in quick mode)."""
    return [] if s.f64_size is None else bench_sim(s, np.float64, sizes=(s.f64_size,), baselines=False)


GROUPS = {"assembly": bench_assembly, "sim": bench_sim, "stops": bench_stops, "grad": bench_grad, "f64": bench_f64}


def run(settings: Settings, progress=None, only: Sequence[str] | None = None, groups: dict | None = None) -> dict:
    """Run the benchmark groups (``groups``: name -> ``fn(settings) -> rows``, default the
    library's :data:`GROUPS`; ``only``: a subset of their names); returns ``{"machine": ...,
    "rows": [...]}``."""
    groups = GROUPS if groups is None else groups
    say = progress or (lambda msg: None)
    only = set(groups if only is None else only)
    unknown = only - set(groups)
    if unknown:
        raise ValueError(f"unknown benchmark group(s) {', '.join(sorted(unknown))} (valid: {', '.join(groups)})")
    info = machine_info(settings)
    rows: list[Row] = []
    t_start = time.perf_counter()
    _check_numpy_reference()
    for label, fn in groups.items():
        if label not in only:
            continue
        say(f"{label} ...")
        t0 = time.perf_counter()
        try:
            rows += fn(settings)
        except ImportError as e:  # a group's optional dependencies (scipy; gymnasium and SB3 for envs.bench)
            say(f"  skipped: {e}")
            continue
        say(f"  {time.perf_counter() - t0:.0f} s")
    _fill_ratios(rows)
    info["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    info["total_seconds"] = round(time.perf_counter() - t_start, 1)
    return {"machine": info, "rows": [r.as_dict() for r in rows]}


def _fmt(x, digits=3):
    if x is None:
        return ""
    if x == 0 or 1e-3 <= abs(x) < 1e6:
        return f"{x:.{digits}g}" if abs(x) < 1000 else f"{x:,.0f}"
    return f"{x:.{digits}g}"


def targets(result: dict) -> list[dict]:
    """The issue's targets, read off the rows of one run: ``[{"target", "measured", "pass",
    "limit"}]`` (rows missing from a partial run, e.g. ``--quick`` or ``--only``, are left out).
    ``measured`` is a time-per-unit ratio (how many times slower the first row is than the second).
    ``limit``, for a speed-up over a NumPy loop: what a simulator that cost no more than the bare
    product (storing its trajectory, if it returns one) would measure against the same loop, the
    most that target can show on this machine; None for the others."""
    slower = slowdown(result)
    checks = []
    for n in (1024, 4096):
        for row, vs, what in (
            ("sim/jax", "limit/bare-product", "whole trajectory returned, vs the bare product"),
            (
                "sim/jax",
                "limit/bare-product+store",
                "whole trajectory returned, vs the bare product storing its trajectory",
            ),
            ("sim/jax-state-only", "limit/bare-product", "stepping (final state returned), vs the bare product"),
        ):
            checks.append(
                (
                    f"N = {n}: simulation within 3x of the bare product ({what})",
                    slower(f"{row}@{n}", f"{vs}@{n}"),
                    lambda x: x <= 3.0,
                    None,
                )
            )
    for row, bare, what in (
        ("sim/jax", "limit/bare-product+store", "whole trajectory"),
        ("sim/jax-state-only", "limit/bare-product", "stepping"),
    ):
        checks.append(
            (
                f"N = 1024: >= 100x the NumPy per-environment loop ({what})",
                slower("sim/numpy-loop@1024", f"{row}@1024"),
                lambda x: x >= 100.0,
                slower("sim/numpy-loop@1024", f"{bare}@1024"),
            )
        )
    checks.append(
        (
            "N = 1024: >= 100x the NumPy per-environment loop (stepping; like for like: the loop given the rollout's "
            "precomputation)",
            slower("sim/numpy-loop-open@1024", "sim/jax-state-only@1024"),
            lambda x: x >= 100.0,
            slower("sim/numpy-loop-open@1024", "limit/bare-product@1024"),
        )
    )
    checks.append(
        (
            "gradient <= 5x the forward run (default SimConfig)",
            slower("grad/reverse@1", "grad/forward@1"),
            lambda x: x <= 5.0,
            None,
        )
    )
    checks.append(
        (
            f"gradient <= 5x the forward run (SimConfig(unroll={GRAD_UNROLL}), both)",
            slower(f"grad/reverse-unroll{GRAD_UNROLL}@1", f"grad/forward-unroll{GRAD_UNROLL}@1"),
            lambda x: x <= 5.0,
            None,
        )
    )
    return target_rows(checks)


def slowdown(result: dict):
    """``slower(a, b)``: the time per unit of work of row ``a`` (``"name@n"``) over that of row
    ``b`` in ``result`` (None if either is missing)."""
    by = {f"{r['name']}@{r['n']}": r for r in result["rows"]}

    def slower(a, b):
        return by[b]["steps_per_s"] / by[a]["steps_per_s"] if a in by and b in by else None

    return slower


def target_rows(checks) -> list[dict]:
    """``[{"target", "measured", "pass", "limit"}]`` of ``(target, measured, passes, limit)``
    checks, those whose rows are missing (measured None) left out."""
    return [
        {"target": t, "measured": float(x), "pass": bool(ok(x)), "limit": None if lim is None else float(lim)}
        for t, x, ok, lim in checks
        if x is not None
    ]


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"Machine: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), {m['platform']}; "
        f"jax {m['versions']['jax']} on {', '.join(m['devices'])}; {m['mode']} mode, {m['date']}; "
        f"load average {', '.join(f'{x:.1f}' for x in m['load_average_at_start'] or [])} at start.",
        "",
        "| row | n | seconds | steps/s | ratio | vs | note |",
        "|---|---:|---:|---:|---:|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['name']} | {r['n']} | {_fmt(r['seconds'])} | {_fmt(r['steps_per_s'])} | "
            f"{_fmt(r['ratio'])} | {r['vs'] or ''} | {r['note'] or ''} |"
        )
    checks = result.get("targets") or targets(result)
    quick = m["mode"] == "quick"
    if checks:
        lines += [""]
        if quick:  # small sizes, few repeats: the targets are read off the full mode's rows only
            lines += ["Quick mode: small sizes and few repeats; its targets do not count (the full mode's do).", ""]
        lines += [
            "| target | measured | | the most a simulator at the bare product's cost would show |",
            "|---|---:|---|---:|",
        ]
        verdict = (lambda c: "(quick)") if quick else (lambda c: "pass" if c["pass"] else "**fail**")
        lines += [
            f"| {c['target']} | {c['measured']:.3g}x | {verdict(c)} | "
            f"{'' if c.get('limit') is None else format(c['limit'], '.3g') + 'x'} |"
            for c in checks
        ]
    return "\n".join(lines)


def main(
    argv=None, prog: str = "python -m vehjax.bench", groups: dict | None = None, checks=None, description=None
) -> int:
    """The command line of a benchmark of ``groups`` (default :data:`GROUPS`) whose targets
    ``checks(result)`` reads off its rows (default :func:`targets`)."""
    groups = GROUPS if groups is None else groups
    checks = targets if checks is None else checks
    parser = argparse.ArgumentParser(prog=prog, description=description or __doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="small sizes and few repeats, for tests, not for numbers (its targets do not count; a few minutes on 2 "
        "cores, most of it compiling)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a markdown table")
    parser.add_argument("--out", metavar="FILE", help="also write the JSON result to FILE")
    parser.add_argument("--only", metavar="GROUPS", help=f"comma-separated subset of {','.join(groups)} (default: all)")
    args = parser.parse_args(argv)
    settings = Settings.make(args.quick)
    only = None if args.only is None else [g.strip() for g in args.only.split(",") if g.strip()]
    try:
        result = run(settings, progress=lambda msg: print(msg, file=sys.stderr, flush=True), only=only, groups=groups)
    except ValueError as e:
        parser.error(str(e))
    result["targets"] = checks(result)
    if args.out:  # written whole or not at all
        tmp = f"{args.out}.tmp"
        with open(tmp, "w") as f:
            json.dump(result, f, indent=1)
        os.replace(tmp, args.out)
    print(json.dumps(result, indent=1) if args.json else markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
