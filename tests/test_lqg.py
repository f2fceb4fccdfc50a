"""The clipped-optimal LQG controller: its model against the simulator, its gain against the cost
it claims to minimise, its Kalman filter against the true state, and its ride against skyhook."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

import vehjax
from vehjax import comfort, control
from vehjax.assembly import as_jax
from vehjax.simulate import SimConfig, discrete_system, initial_state, observe, step

DT = 0.01


@pytest.fixture(scope="module")
def truck():
    model = vehjax.load_model("truck48")
    with jax.enable_x64(True):
        sys, disc = discrete_system(model.topology, as_jax(model.params), DT)
        sys, disc = (jax.tree_util.tree_map(np.asarray, t) for t in (sys, disc))
    seat = model.topology.point_names.index("driver_seat")
    return model, sys, disc, np.asarray(sys.P[seat, 2])


_observe, _step = jax.jit(observe, static_argnums=1), jax.jit(step, static_argnums=2)  # compiled once per dtype


def _run(sys, disc, c, road, dc_lag=0.0):
    """A float64 run at fixed coefficients c, stepped in a Python loop: states, sensors at t_k-."""
    config = SimConfig(dt=DT, damper_lag=dc_lag, velocity_tau=0.0)
    with jax.enable_x64(True):
        state = initial_state(sys, c)
        states, sensors = [state], []
        for k in range(road.shape[0] - 1):
            o = _observe(sys, config, state, road[k])
            sensors.append(np.concatenate([o.a_body, o.a_to, o.d_rel, o.v_rel]))
            state = _step(sys, disc, config, state, road[k], road[k + 1], c)
            states.append(state)
    return states, np.array(sensors)


def _road(n_road, steps, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(0.004 * rng.standard_normal((steps + 1, n_road)), axis=0) * np.linspace(0, 1, steps + 1)[:, None]


def test_model_is_the_simulators_step_and_the_filter(truck):
    """At the nominal coefficients (g = 0) X_{k+1} = A X_k + W w_k and e_{k+1} = H X_k + J w_k hold
    to rounding against vehjax.simulate.step and comfort.filter_step (the road not leaking:
    road_tau = inf); at other fixed coefficients the sensors y_k = Cy X_k + Dy g⁻_k do."""
    model, sys, disc, seat = truck
    with jax.enable_x64(True):
        wk = jax.tree_util.tree_map(np.asarray, comfort.design_discrete("Wk", DT))
    m = control.lqg_model(sys, disc, DT, seat, wk, road_tau=np.inf)
    n, nr = sys.M.shape[0], sys.Kr.shape[1]
    road = _road(nr, 60)
    for c, check_dynamics in ((sys.c_nom, True), (0.4 * sys.c_nom + 0.6 * sys.c_max, False)):
        states, y = _run(sys, disc, c, road)
        z = np.zeros((wk.A.shape[0], 2))
        X, aw = [], []
        for k, st in enumerate(states):
            if k > 0:
                with jax.enable_x64(True):
                    z, a = comfort.filter_step(wk, z, seat @ np.asarray(st.qdd))
                aw.append(float(a))
            X.append(np.concatenate([st.x, road[k], st.udot, np.asarray(z).reshape(-1)]))
        X, aw = np.array(X), np.array(aw)
        w = np.diff(road, axis=0) / DT
        g_minus = (c - sys.c_nom) * y[:, -sys.b.shape[0] :]
        assert np.allclose(X[:-1] @ m["Cy"].T + g_minus @ m["Dy"].T, y, rtol=0, atol=1e-9 * np.abs(y).max())
        if check_dynamics:
            pred = X[:-1] @ m["A"].T + w @ m["W"].T
            assert np.abs(pred - X[1:]).max() < 1e-9 * np.abs(X).max()
            e = X[:-1] @ m["H"].T + w @ m["J"].T
            strokes = np.array([sys.b @ np.asarray(st.x)[:n] - sys.l @ road[k] for k, st in enumerate(states)])
            assert np.allclose(e[:, 0], aw, rtol=0, atol=1e-9 * np.abs(aw).max())
            assert np.allclose(e[:, 1:], strokes[1:], rtol=0, atol=1e-9 * np.abs(strokes).max())


def test_gain_minimises_the_discounted_cost(truck):
    """The regulator's K is a stationary minimum of the discounted cost J(K) = tr(P_K W Wᵀ),
    P_K from the closed loop's Lyapunov equation (not the Riccati solver the design uses)."""
    model, sys, disc, seat = truck
    kw = dict(output_scale=0.6, stroke_scale=0.05, stroke_weight=0.8, force_weight=0.2, discount=0.99)
    with jax.enable_x64(True):
        wk = jax.tree_util.tree_map(np.asarray, comfort.design_discrete("Wk", DT))
    p = control.lqg_design(sys, disc, DT, seat, wk, control.LqgSettings(**kw))
    m = control.lqg_model(sys, disc, DT, seat, wk)
    ns = sys.b.shape[0]
    scale = np.concatenate([[1 / kw["output_scale"]], np.full(ns, np.sqrt(kw["stroke_weight"]) / kw["stroke_scale"])])[
        :, None
    ]
    H, G = scale * m["H"], scale * m["G"]
    R = G.T @ G + kw["force_weight"] / 1000.0**2 * np.eye(ns)

    def cost(K):
        Acl, Ccl = np.sqrt(kw["discount"]) * (m["A"] - m["B"] @ K), H - G @ K
        P = solve_discrete_lyapunov(Acl.T, Ccl.T @ Ccl + K.T @ (R - G.T @ G) @ K)
        return np.trace(P @ m["W"] @ m["W"].T)

    K = p["K"]
    j0 = cost(K)
    rng = np.random.default_rng(1)
    for _ in range(3):
        D = rng.standard_normal(K.shape) * np.abs(K).mean()
        up, down = cost(K + 1e-2 * D), cost(K - 1e-2 * D)
        assert up > j0 and down > j0
        assert abs(up - down) < 0.05 * (up + down - 2 * j0)  # stationary: the first-order change vanishes


def test_kalman_estimate_tracks_the_true_state():
    """In CabRide, the "estimated" observation's Kalman estimates against the "privileged" one's
    true values on the same road and actions: the cab's vertical, roll and pitch velocities and
    the Wk filter's state within 10 % r.m.s."""
    from envs import core
    from envs.cabride import make_config

    obs = {}
    key = jax.random.PRNGKey(1003)
    for mode in ("estimated", "privileged"):
        model, spec, params = core.make_cached(make_config(observation=mode, duration=4.0))
        # both used within this iteration only: binding the loop variables late is what is meant
        reset = jax.jit(lambda: core.reset(spec, params, key, vehjax.road.iso8608_gd0("C"), 60 / 3.6))  # noqa: B023
        stepf = jax.jit(lambda st, a: core.step(spec, params, st, a))  # noqa: B023
        o, st = reset()
        rng = np.random.default_rng(0)
        out = []
        for _ in range(spec.config.n_steps):
            o, st, *_ = stepf(st, jnp.asarray(rng.uniform(-1, 1, spec.n_dampers), jnp.float32))
            out.append(np.asarray(o))
        obs[mode] = np.array(out)[100:]  # after 1 s
    n, nd = spec.n_dof, 6 * spec.n_dampers
    body = model.topology.point_body[model.topology.point_names.index(spec.config.seat)]
    cab = nd + n + 6 * body + np.array([2, 3, 4])  # q̇ of the seat's body (the cab): z, roll, pitch
    filt = np.arange(spec.frame_size - spec.n_filter_states, spec.frame_size)
    for idx in (cab, filt):
        est, true = obs["estimated"][:, idx], obs["privileged"][:, idx]
        rel = np.sqrt(np.mean((est - true) ** 2, axis=0) / np.mean(true**2, axis=0))
        assert np.all(rel < 0.10), rel


@pytest.mark.slow
def test_tuned_lqg_rides_better_than_tuned_skyhook_and_the_library_rollout_agrees():
    """On held-out roads the tuned LQG beats tuned skyhook in the seat's Wk r.m.s.; and
    vehjax.simulate.rollout with control.lqg() (float64) gives the environment's LQG ride."""
    from envs import core, policies
    from envs.cabride import make_config
    from train.common import roads_by_seed, tuned_controllers
    from train.evaluate import Controller, run, summarise

    config = make_config(duration=6.0)
    model, spec, params = core.make_cached(config)
    tuned = tuned_controllers()
    roads = roads_by_seed(config, [1001, 1004, 1008])
    keys, gd0, speed = roads.keys, roads.gd0, roads.speed
    lqg = policies.lqg_params(spec, params, tuned["lqg"]["gains"], model)
    skyhook = policies.gains_array(spec, tuned["skyhook"]["gains"])
    runs = {
        "lqg": run(Controller(spec, params, policies.lqg(spec, params), lqg, policies.lqg_init(spec, lqg)), roads),
        "skyhook": run(Controller(spec, params, policies.reference(spec, params, "skyhook"), skyhook), roads),
    }
    rms = {k: summarise(v, np.asarray(params.stroke_limits), config.dt)["weighted_rms"] for k, v in runs.items()}
    assert np.all(rms["lqg"] < 0.97 * rms["skyhook"]), rms
    # the library's rollout, in float64, on the first road
    _, state = core.reset(spec, params, keys[0], gd0[0], speed[0])
    road = np.asarray(state.road, np.float64)
    with jax.enable_x64(True):
        sys, disc = discrete_system(model.topology, as_jax(model.params), config.dt)
        lqg64 = {k: jnp.asarray(v, jnp.float64) for k, v in lqg.items()}
        sim = SimConfig(dt=config.dt, damper_lag=config.damper_lag, velocity_tau=config.velocity_tau)
        traj = vehjax.simulate.rollout(sys, disc, sim, jnp.asarray(road), control.lqg(), lqg64)
        qdd = jax.vmap(lambda x, u, ud, c: vehjax.simulate.accelerations(sys, x, u, ud, c))(
            traj.x[1:], traj.u[1:], traj.udot[:-1], traj.c[1:]
        )
        seat = model.topology.point_names.index(config.seat)
        aw = comfort.filter_signal(comfort.design_discrete("Wk", config.dt), qdd @ sys.P[seat, 2])
    assert np.sqrt(np.mean(np.asarray(aw) ** 2)) == pytest.approx(rms["lqg"][0], rel=2e-3)
