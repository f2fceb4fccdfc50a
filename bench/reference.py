"""The references the library is timed against, and checked against: M, C, K in plain NumPy
(:func:`numpy_matrices`), the passive step in NumPy on the same discretised matrices
(:class:`NumpySim`), ``scipy.integrate.solve_ivp`` of the continuous system (:func:`solve_ivp_run`),
and :func:`check_numpy_reference`, which raises unless the NumPy step reproduces the JAX rollout
(every run checks it first; so does tests/test_bench.py)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .workload import DT, class_c_roads, linear_truck, truck_system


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


def solve_ivp_run(sys, road, steps):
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


def check_numpy_reference(steps: int = 100):
    """The NumPy reference reproduces the JAX rollout (float64, one environment), at the nominal
    command (the benchmarked one) and at the dampers' maxima (where the semi-active update, its
    solve and the lag from nominal to the command do work)."""
    from vehjax import control
    from vehjax.simulate import SimConfig, rollout

    sys, disc = truck_system(np.float64)
    road = class_c_roads(1, steps, seed=7)[0]
    cfg = SimConfig(dt=DT)
    nps = NumpySim(sys, disc, cfg)
    nominal = np.asarray(control.passive_params(linear_truck())["c"], np.float64)
    for command in (nominal, np.asarray(sys.c_max, np.float64)):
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
