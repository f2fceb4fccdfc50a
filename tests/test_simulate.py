"""Time-domain simulation against solve_ivp, stability, batching, gradients, output conventions."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import vehjax
from vehjax import control, road
from vehjax.assembly import as_jax, assemble, mount_jacobians, point_jacobians, road_input_matrices
from vehjax.simulate import (
    SimConfig,
    discretize,
    linear_system,
    output_names,
    outputs,
    rollout,
    simulate,
)

DT = 0.01


@pytest.fixture(scope="module")
def truck():
    """truck48 without its bump stops: the linear step's machinery is what these tests check
    (the stops' step: tests/test_bumpstop_sim.py)."""
    return vehjax.without_bump_stops(vehjax.load_model("truck48"))


@pytest.fixture(scope="module")
def road_c60(truck):
    """10 s of class-C road at 60 km/h for truck48's four tyres (float64)."""
    x, y = truck.road_channel_positions()
    with jax.enable_x64(True):
        return np.asarray(road.iso8608_channels(jax.random.PRNGKey(1), "C", 60 / 3.6, DT, 1000, x, y))


def reference_seat_az(model, u, commands, lag):
    """solve_ivp (DOP853, rtol 1e-10) of M q̈ + C q̇ + K q = K_r u + C_r u̇ − Σ_j b_j c_j(t) v_j on
    the piecewise-linear road, one integration per step; c_j(t) piecewise constant or, with a lag,
    the exact exponential approach to each step's command. Returns driver_seat.az at t_k⁺."""
    topo = model.topology
    p = copy.deepcopy(model.params)
    for s in topo.semi_active:
        p["mount"]["damping"][s.mount, s.axis] = 0.0  # the semi-active part is added explicitly below
    M, C, K = assemble(model.replace_params(p))
    with jax.enable_x64(True):
        Kr, Cr = (np.asarray(a) for a in road_input_matrices(topo, as_jax(p)))
        B = np.asarray(mount_jacobians(topo, as_jax(p)))
        P = np.asarray(point_jacobians(topo, as_jax(p)))[topo.point_names.index("driver_seat"), 2]
    b = np.array([B[s.mount, s.axis] for s in topo.semi_active])
    Minv, n = np.linalg.inv(M), M.shape[0]
    x = np.zeros(2 * n)
    c_act = control.passive_params(model)["c"]
    out = []
    for k in range(len(u) - 1):
        ud = (u[k + 1] - u[k]) / DT
        ck, cc = c_act, commands[k]

        def coeff(t):
            return cc + (ck - cc) * np.exp(-t / lag) if lag > 0 else cc  # noqa: B023 (called only in this iteration)

        def rhs(t, x):
            q, qd = x[:n], x[n:]
            f = -K @ q - C @ qd + Kr @ (u[k] + ud * t) + Cr @ ud - b.T @ (coeff(t) * (b @ qd))  # noqa: B023 (as coeff)
            return np.concatenate([qd, Minv @ f])

        out.append(P @ rhs(0.0, x)[n:])
        x = solve_ivp(rhs, (0.0, DT), x, method="DOP853", rtol=1e-10, atol=1e-12).y[:, -1]
        c_act = coeff(DT)
    return np.array(out)


def rel_rms(a, b):
    return np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b**2))


@pytest.mark.slow
@pytest.mark.parametrize(
    "ctrl, lag, observes",
    [("passive", 0.0, False), ("alternating", 0.0, False), ("alternating", 0.015, False), ("alternating", 0.015, True)],
)
def test_driver_seat_acceleration_matches_solve_ivp(truck, road_c60, ctrl, lag, observes):
    """Both loops of the rollout: open loop (a controller that does not observe: its commands and
    the step's solves computed first) and closed loop (the same commands, as an observing law)."""
    cfg = SimConfig(dt=DT, damper_lag=lag, velocity_tau=0.0)
    law = dataclasses.replace(control.BY_NAME[ctrl], observes=observes)
    names, y = simulate(truck, road_c60, law, control.default_params(ctrl, truck), cfg)
    sa = truck.params["semi_active"]
    n_steps = len(road_c60) - 1
    if ctrl == "passive":
        commands = [control.passive_params(truck)["c"]] * n_steps
    else:
        commands = [sa["min"] if k % 2 == 0 else sa["max"] for k in range(n_steps)]
    ref = reference_seat_az(truck, road_c60, commands, lag)
    err = rel_rms(y[:n_steps, names.index("driver_seat.az")], ref)
    assert err < (1e-8 if ctrl == "passive" else 0.01), err


def step_map(sys, disc, c):
    """The linear map x_k -> x_{k+1} of one step at constant coefficients c (no lag, no road)."""
    dc = c - sys.c_nom
    lhs = jnp.eye(disc.Phi.shape[0]) - disc.E1 @ (dc[:, None] * disc.V)
    return jnp.linalg.solve(lhs, disc.Phi + disc.E0 @ (dc[:, None] * disc.V))


def test_stable_for_any_damping_in_the_ranges(truck, x64):
    sys = linear_system(truck.topology, as_jax(truck.params))
    disc = discretize(sys, DT)
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(sys.c_min), np.asarray(sys.c_max)
    trials = [lo, hi, np.where(np.arange(len(lo)) % 2, lo, hi)] + [rng.uniform(lo, hi) for _ in range(5)]
    for c in trials:
        rho = np.abs(np.linalg.eigvals(np.asarray(step_map(sys, disc, jnp.asarray(c))))).max()
        assert rho <= 1 + 1e-9, (c, rho)  # = 1 only for the free (zero-frequency) motions


def test_lifted_road_lifts_the_truck(truck, x64):
    """All four channels rise 2 cm (smoothly) and stay: the truck ends 2 cm higher, unstrained."""
    t = np.arange(4001) * DT  # 40 s: the lightly damped cab sway (0.9 Hz, 5 %) has settled
    u = np.repeat(np.asarray(road.step(t, 0.02, 0.5, 0.3))[:, None], 4, axis=1)
    names, y = simulate(truck, u, config=SimConfig(dt=DT, damper_lag=0.0))
    final = dict(zip(names, y[-1]))
    for b in truck.topology.body_names:
        assert np.isclose(final[f"{b}.z"], 0.02, atol=1e-6)
    for m in truck.topology.mount_names:
        assert abs(final[f"{m}.strokez"]) < 1e-6
    assert abs(final["driver_seat.az"]) < 1e-4


def test_damper_lag_is_exact(truck, x64):
    sys = linear_system(truck.topology, as_jax(truck.params))
    disc = discretize(sys, DT)
    u = jnp.zeros((51, 4))
    lag = 0.015
    traj = rollout(sys, disc, SimConfig(dt=DT, damper_lag=lag), u, control.passive(), {"c": sys.c_max})
    k = np.arange(51)
    expected = sys.c_max + (sys.c_nom - sys.c_max)[None, :] * np.exp(-k * DT / lag)[:, None]
    np.testing.assert_allclose(np.asarray(traj.c), expected, rtol=1e-12)


def test_output_channels_are_consistent(truck, road_c60, x64):
    names, y = simulate(truck, road_c60[:301], control.skyhook(), control.default_params("skyhook", truck))
    assert names == output_names(truck.topology) and y.shape == (301, len(names))
    col = {n: y[:, i] for i, n in enumerate(names)}
    # the tyre stroke is wheel motion minus road; the seat velocity integrates the seat acceleration
    np.testing.assert_allclose(col["tyre_FL.strokez"], col["wheel_FL.z"] - road_c60[:301, 0], atol=1e-12)
    v = col["driver_seat.vz"]
    np.testing.assert_allclose(
        np.diff(v) / DT,
        0.5 * (col["driver_seat.az"][1:] + col["driver_seat.az"][:-1]),
        atol=0.05 * np.abs(col["driver_seat.az"]).max(),
    )
    # damper force = c · (relative velocity of its two ends along its axis), c within [min, max]
    v_rel = col["cab_at_FL.vz"] - col["frame_at_FL.vz"]
    moving = np.abs(v_rel) > 1e-4
    c = col["cab_FL.forcez"][moving] / v_rel[moving]
    assert np.all(c >= 200 * (1 - 1e-9)) and np.all(c <= 8000 * (1 + 1e-9))
    assert c.min() < 300 and c.max() > 7000  # skyhook uses the range


@pytest.fixture(scope="module")
def batch_fn(truck):
    topo = truck.topology
    cfg = SimConfig(dt=DT)
    ctrl = control.skyhook()

    def run(params, u, cp):
        sys = linear_system(topo, params)
        traj = rollout(sys, discretize(sys, DT), cfg, u, ctrl, cp)
        return outputs(sys, traj)[:, output_names(topo).index("driver_seat.az")]

    return jax.jit(run), jax.jit(jax.vmap(run))


def test_batch_equals_single_runs(truck, road_c60, batch_fn, x64):
    single, batched = batch_fn
    rng = np.random.default_rng(3)
    params = [copy.deepcopy(truck.params) for _ in range(3)]
    for p in params:
        p["mount"]["stiffness"] = p["mount"]["stiffness"] * rng.uniform(0.8, 1.2, p["mount"]["stiffness"].shape)
    roads = np.stack([road_c60[:201], 0.5 * road_c60[:201], road_c60[100:301]])
    gains = np.array([2000.0, 4000.0, 8000.0])
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack(xs)), *params)
    out = batched(stacked, jnp.asarray(roads), {"c_sky": jnp.asarray(gains[:, None] * np.ones(4))})
    for i in range(3):
        one = single(as_jax(params[i]), jnp.asarray(roads[i]), {"c_sky": jnp.full(4, gains[i])})
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(one), rtol=1e-10, atol=1e-10)


def test_gradient_of_time_domain_loss_matches_finite_differences(truck, road_c60, x64):
    """d(mean seat az²)/d(cab mount kz, cz, frame mass) through the rollout (the open loop's own
    derivative rule, with semi-active switching), vs central differences."""
    topo = truck.topology
    cfg = SimConfig(dt=DT)
    u = jnp.asarray(road_c60[:301])
    base = as_jax(truck.params)
    iz = output_names(topo).index("driver_seat.az")
    cab = [topo.mount_names.index(f"cab_{c}") for c in ("FL", "FR", "RL", "RR")]

    def loss(theta):
        p = jax.tree_util.tree_map(lambda x: x, base)
        p["mount"] = dict(p["mount"])
        scale_k = jnp.ones_like(p["mount"]["stiffness"]).at[cab, 2].set(theta[0])
        scale_c = jnp.ones_like(p["mount"]["damping"]).at[cab, 2].set(theta[1])
        p["mount"]["stiffness"] = p["mount"]["stiffness"] * scale_k
        p["mount"]["damping"] = p["mount"]["damping"] * scale_c
        p["body"] = dict(p["body"], mass=p["body"]["mass"] * jnp.ones(8).at[1].set(theta[2]))
        sys = linear_system(topo, p)
        # commands that do not depend on the state keep the loss smooth (skyhook's switch at
        # v_rel = 0 makes it piecewise, where finite differences mean nothing)
        traj = rollout(sys, discretize(sys, DT), cfg, u, control.alternating(), {})
        return jnp.mean(outputs(sys, traj)[:, iz] ** 2)

    theta = jnp.array([1.0, 1.0, 1.0])
    g = jax.jit(jax.grad(loss))(theta)
    f = jax.jit(loss)
    # fourth-order central differences. The loss's float64 rounding noise sets the step: with the
    # balanced matrix exponential (7 squarings on truck48) h = 1e-3 agrees to 3e-10, 3e-7 and
    # 1e-10; the unbalanced one (19 squarings) agreed only to 8e-7, 8e-4 and needed h = 1e-2
    h = 1e-3
    for i in range(3):
        e = jnp.zeros(3).at[i].set(h)
        fd = (-f(theta + 2 * e) + 8 * f(theta + e) - 8 * f(theta - e) + f(theta - 2 * e)) / (12 * h)
        assert np.isclose(float(g[i]), float(fd), rtol=1e-5), (i, float(g[i]), float(fd))


def test_model_without_semi_active_dampers_equals_passive_setting(x64):
    """No semi-active damper (ns = 0: no solve in the step) against the same mounts declared
    semi-active and driven at their own damping (the semi-active path at its passive point)."""
    from conftest import model_from
    from test_sysid import mini_doc

    plain_doc, semi_doc = mini_doc(), mini_doc()
    for m in plain_doc["mount"]:
        m.pop("semi_active", None)
    plain, semi = model_from(plain_doc), model_from(semi_doc)
    assert not plain.topology.semi_active and len(semi.topology.semi_active) == 4
    x, y = plain.road_channel_positions()
    u = np.asarray(road.iso8608_channels(jax.random.PRNGKey(3), "C", 16.0, DT, 300, x, y))
    names_p, vp = simulate(plain, u, config=SimConfig(dt=DT, damper_lag=0.0))
    names_s, vs = simulate(semi, u, config=SimConfig(dt=DT, damper_lag=0.0))
    common = [n for n in names_p if n in names_s]
    assert "seat.az" in common and len(common) > 20
    a = vp[:, [list(names_p).index(n) for n in common]]
    b = vs[:, [list(names_s).index(n) for n in common]]
    assert np.abs(a).max() > 0.1
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.abs(b).max())


def test_step_carries_the_eom_accelerations_and_damper_velocities(truck, x64):
    """The step's stacked maps are a second writing of the EOM: after semi-active steps with a lag
    and random commands, ``qdd`` equals :func:`accelerations` at the new state, ``vx`` equals V x,
    ``a_end`` (what the sensors read) equals :func:`damper_end_accelerations` of ``qdd``, and the
    velocity estimates follow their recurrence on those accelerations."""
    from vehjax.simulate import accelerations, damper_end_accelerations, initial_state, observe, step

    cfg = SimConfig(dt=DT, damper_lag=0.015)
    sys = linear_system(truck.topology, as_jax(truck.params))
    disc = discretize(sys, DT)
    x, y = truck.road_channel_positions()
    u = np.asarray(road.iso8608_channels(jax.random.PRNGKey(5), "D", 20.0, DT, 40, x, y))
    rng = np.random.default_rng(0)
    state = initial_state(sys)
    alpha = np.exp(-DT / cfg.velocity_tau)
    v_est, ends_before = np.zeros((2, sys.b.shape[0])), np.zeros((2, sys.b.shape[0]))
    for k in range(40):
        cmd = rng.uniform(np.asarray(sys.c_min), np.asarray(sys.c_max))
        state = step(sys, disc, cfg, state, jnp.asarray(u[k]), jnp.asarray(u[k + 1]), jnp.asarray(cmd))
        # the estimators integrate the trapezoidal mean of the end accelerations from the EOM
        ends_after = np.asarray(
            damper_end_accelerations(sys, accelerations(sys, state.x, jnp.asarray(u[k + 1]), state.udot, state.c))
        )
        v_est = alpha * v_est + cfg.velocity_tau * (1 - alpha) * 0.5 * (ends_before + ends_after)
        ends_before = ends_after
    np.testing.assert_allclose(state.v_est, v_est, rtol=0, atol=1e-9 * np.abs(v_est).max())
    obs = observe(sys, cfg, state, jnp.asarray(u[40]))
    np.testing.assert_allclose(
        np.stack([obs.a_body, obs.a_to]), ends_before, rtol=0, atol=1e-9 * np.abs(ends_before).max()
    )
    want = accelerations(sys, state.x, jnp.asarray(u[40]), state.udot, state.c)
    assert float(jnp.abs(want).max()) > 0.1
    np.testing.assert_allclose(state.qdd, want, rtol=0, atol=1e-9 * float(jnp.abs(want).max()))
    np.testing.assert_allclose(state.vx, disc.V @ state.x, rtol=0, atol=1e-12 * float(jnp.abs(disc.V @ state.x).max()))
    ends = damper_end_accelerations(sys, want)
    assert float(jnp.abs(ends).max()) > 0.1
    np.testing.assert_allclose(state.a_end, ends, rtol=0, atol=1e-9 * float(jnp.abs(ends).max()))


@pytest.mark.parametrize("ctrl", ["passive", "alternating"])
def test_open_loop_rollout_equals_the_closed_loop_one(truck, road_c60, ctrl, x64):
    """A controller that does not observe runs open loop (commands, lag and the step's solves first;
    no sensor signals): the same trajectory, final state (q̈ included) and gradient as the closed
    loop on the same commands, at a damping off the nominal one (so the solves do work). The closed
    loop's gradient is also the same with each step rematerialised (``checkpoint``)."""
    from vehjax.simulate import accelerations, initial_state, rollout_from

    sys = linear_system(truck.topology, as_jax(truck.params))
    disc = discretize(sys, DT)
    cfg = SimConfig(dt=DT, damper_lag=0.015)
    u = jnp.asarray(road_c60[:201])
    open_law = control.BY_NAME[ctrl]
    closed_law = dataclasses.replace(open_law, observes=True)
    assert not open_law.observes

    def run(scale, law, cfg=cfg):
        cp = {"c": sys.c_nom * scale} if ctrl == "passive" else {}
        init = initial_state(sys, sys.c_nom * scale)
        traj, last, cstate = rollout_from(sys, disc, cfg, u, law, cp, init, law.init(cp, 4))
        return jnp.mean(outputs(sys, traj)[:, 0] ** 2), (traj, last, cstate)

    value_and_grad = jax.jit(jax.value_and_grad(run, has_aux=True), static_argnums=(1, 2))
    for scale in (1.7, 0.6):
        (l_open, (t_open, s_open, cs_open)), g_open = value_and_grad(scale, open_law)
        (l_closed, (t_closed, s_closed, cs_closed)), g_closed = value_and_grad(scale, closed_law)
        g_remat = value_and_grad(scale, closed_law, dataclasses.replace(cfg, checkpoint=True))[1]
        np.testing.assert_allclose(float(g_remat), float(g_closed), rtol=1e-12)
        x_ref = np.asarray(t_closed.x)
        assert np.abs(x_ref).max() > 1e-3
        np.testing.assert_allclose(np.asarray(t_open.x), x_ref, rtol=0, atol=1e-11 * np.abs(x_ref).max())
        np.testing.assert_allclose(np.asarray(t_open.c), np.asarray(t_closed.c), rtol=1e-13)
        np.testing.assert_allclose(float(g_open), float(g_closed), rtol=1e-9)
        assert float(g_closed) != 0
        np.testing.assert_allclose(
            np.asarray(s_open.x), np.asarray(s_closed.x), rtol=0, atol=1e-11 * np.abs(x_ref).max()
        )
        np.testing.assert_allclose(
            np.asarray(s_open.vx), np.asarray(s_closed.vx), rtol=0, atol=1e-11 * np.abs(np.asarray(s_closed.vx)).max()
        )
        np.testing.assert_array_equal(np.asarray(s_open.udot), np.asarray(s_closed.udot))
        np.testing.assert_allclose(np.asarray(s_open.c), np.asarray(s_closed.c), rtol=1e-14)
        jax.tree_util.tree_map(
            np.testing.assert_array_equal, cs_open, cs_closed
        )  # the controller's state (alternating: its step count)
        qdd = accelerations(sys, s_closed.x, u[-1], s_closed.udot, s_closed.c)
        for s in (s_open, s_closed):
            np.testing.assert_allclose(
                np.asarray(s.qdd), np.asarray(qdd), rtol=0, atol=1e-9 * float(jnp.abs(qdd).max())
            )
        assert np.all(np.isnan(np.asarray(s_open.a_end))) and np.all(np.isnan(np.asarray(s_open.v_est)))
        assert np.all(np.isfinite(np.asarray(s_closed.v_est)))


def test_open_loop_derivative_rule_equals_differentiating_its_loop(truck, road_c60, x64):
    """The open loop (its states written in place) and its own derivative (its tangent as the same
    recursion, forced from outside the loop) equal the loop with the states stacked by the scan and
    JAX's derivative of it, forward and reverse, in every input at once (random directions), on a
    schedule off the nominal damping with the lag."""
    from vehjax.simulate import step_matrices
    from vehjax.simulate._linalg import _small_solve
    from vehjax.simulate._rollout import _open_loop, _open_loop_rows
    from vehjax.simulate._step import _input_row

    sys = linear_system(truck.topology, as_jax(truck.params))
    disc = discretize(sys, DT)
    mats = step_matrices(sys, disc, DT, sensors=False)
    u = jnp.asarray(road_c60[:121])
    n_steps = u.shape[0] - 1
    lag = np.exp(-DT / 0.015)
    c = [np.asarray(sys.c_nom)]
    for k in range(n_steps):  # toward alternating commands through the lag
        cmd = np.asarray(sys.c_max if k % 7 < 3 else sys.c_min)
        c.append(cmd + (c[-1] - cmd) * lag)
    c = jnp.asarray(np.array(c))
    dc0s, dc1s = c[:-1] - sys.c_nom, c[1:] - sys.c_nom
    eye = jnp.eye(4)
    inverses = jax.vmap(lambda d: _small_solve(eye - disc.S * d[None, :], eye))(dc1s)
    udots = (u[1:] - u[:-1]) / DT
    after = tuple(jnp.concatenate([a[1:], a[-1:]]) for a in (u[:-1], udots, dc0s, dc1s))
    x0 = jnp.asarray(np.random.default_rng(0).normal(size=disc.Phi.shape[0]) * 1e-3)
    rng = np.random.default_rng(1)
    # truck48's road does not reach its cab dampers (l = 0): a made-up l, so every term works
    lT = jnp.asarray(rng.normal(size=mats.lT.shape))
    v0 = _input_row(lT, x0, disc.V @ x0, u[0], udots[0], dc0s[0], dc1s[0])
    primals = (v0, mats.big, mats.corr, lT, dc1s, inverses, after)
    tangents = jax.tree_util.tree_map(
        lambda a: jnp.asarray(rng.normal(size=a.shape)) * (jnp.abs(a).max() + 1e-3), primals
    )

    def rule(*args):
        return _open_loop(1, *args)

    def plain(*args):  # the states stacked by the scan: JAX differentiates it
        v_last, vs = _open_loop_rows(1, *args)
        m = mats.corr.shape[1]
        return v_last, jnp.concatenate([vs[:, :m], v_last[None, :m]])

    # not differentiated, the loop writes its states in place (under differentiation the rule's
    # stacked loop gives the primal): the same to the last bit
    for a, b in zip(
        jax.tree_util.tree_leaves(jax.jit(rule)(*primals)), jax.tree_util.tree_leaves(jax.jit(plain)(*primals))
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    out_r, tan_r = jax.jit(lambda p, t: jax.jvp(rule, p, t))(primals, tangents)
    out_p, tan_p = jax.jit(lambda p, t: jax.jvp(plain, p, t))(primals, tangents)
    assert np.abs(np.asarray(out_p[1])).max() > 1e-3
    for a, b in zip(jax.tree_util.tree_leaves((out_r, tan_r)), jax.tree_util.tree_leaves((out_p, tan_p))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * np.abs(np.asarray(b)).max())
    cot = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=a.shape)), out_p)
    g_r = jax.jit(lambda p: jax.vjp(rule, *p)[1](cot))(primals)
    g_p = jax.jit(lambda p: jax.vjp(plain, *p)[1](cot))(primals)
    for a, b in zip(jax.tree_util.tree_leaves(g_r), jax.tree_util.tree_leaves(g_p)):
        assert np.abs(np.asarray(b)).max() > 0
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * np.abs(np.asarray(b)).max())


def test_step_without_sensor_columns_moves_the_state_alike(truck, x64):
    """``step_matrices(..., sensors=False)``: the same state as with the sensor columns; the sensor
    signals (damper-end accelerations, velocity estimates) NaN, not stale."""
    from vehjax.simulate import initial_state, step, step_matrices

    cfg = SimConfig(dt=DT, damper_lag=0.015)
    sys = linear_system(truck.topology, as_jax(truck.params))
    disc = discretize(sys, DT)
    x, y = truck.road_channel_positions()
    u = jnp.asarray(road.iso8608_channels(jax.random.PRNGKey(6), "D", 20.0, DT, 20, x, y))
    full, bare = step_matrices(sys, disc, DT), step_matrices(sys, disc, DT, sensors=False)
    assert bare.big.shape[1] == full.big.shape[1] - 8
    a = b = initial_state(sys)
    for k in range(20):
        cmd = jnp.where(k % 2, sys.c_max, sys.c_min)
        a, b = (step(sys, disc, cfg, s, u[k], u[k + 1], cmd, m) for s, m in ((a, full), (b, bare)))
    assert np.abs(np.asarray(a.x)).max() > 1e-4
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=0, atol=1e-13 * np.abs(np.asarray(a.x)).max())
    assert np.all(np.isnan(np.asarray(b.a_end))) and np.all(np.isnan(np.asarray(b.v_est)))
    assert np.all(np.isfinite(np.asarray(a.a_end)))


@pytest.mark.parametrize("rows", [0, 1, 4, 8, 9])
def test_thin_product_is_the_matrix_product(rows, x64):
    """The step's unrolled short products equal ``a @ M`` (batched, any contraction length)."""
    from vehjax.simulate._linalg import _thin_product

    rng = np.random.default_rng(rows)
    a, M = rng.normal(size=(3, 5, rows)), rng.normal(size=(rows, 7))
    got = np.asarray(_thin_product(jnp.asarray(a), jnp.asarray(M)))
    assert got.shape == (3, 5, 7)
    np.testing.assert_allclose(got, a @ M, rtol=1e-13, atol=1e-13)


def test_unrolled_rollout_and_its_gradient_equal_the_rolled_ones(truck, road_c60, x64):
    """``SimConfig.unroll`` changes how the loop is compiled, not what it computes: the same
    trajectory (a step count that is not a multiple of the unroll included) and the same gradient."""
    sys = linear_system(truck.topology, as_jax(truck.params))
    disc = discretize(sys, DT)
    u = jnp.asarray(road_c60[:203])

    def loss(c, config):
        traj = rollout(sys, disc, config, u, control.passive(), {"c": c})
        return jnp.mean(traj.x[:, :48] ** 2), traj

    c = sys.c_nom * 1.3
    (l1, t1), g1 = jax.value_and_grad(loss, has_aux=True)(c, SimConfig(dt=DT))
    (l4, t4), g4 = jax.value_and_grad(loss, has_aux=True)(c, SimConfig(dt=DT, unroll=4))
    assert np.abs(np.asarray(t1.x)).max() > 0
    np.testing.assert_allclose(np.asarray(t4.x), np.asarray(t1.x), rtol=0, atol=1e-12 * np.abs(np.asarray(t1.x)).max())
    np.testing.assert_allclose(np.asarray(g4), np.asarray(g1), rtol=1e-10)
    assert np.abs(np.asarray(g1)).max() > 0


def test_balancing_matches_lapack_and_keeps_the_exponential_exact(x64):
    """``balance`` on a badly scaled matrix X = S N S⁻¹ (N random, S = diag(2^±20)): exact powers of
    two, LAPACK's (``scipy.linalg.matrix_balance``) balanced 1-norm to 10 %, and the φ-functions of
    X equal S φ(N) S⁻¹, φ(N) from scipy's expm of N's well-scaled Van Loan matrix (scipy's expm of
    X itself is off by 2e-14 there)."""
    from scipy.linalg import expm, matrix_balance

    from vehjax.simulate import balance, phi_functions

    rng = np.random.default_rng(4)
    m = 12
    scales = 2.0 ** rng.integers(-20, 21, m)
    N = 0.5 * rng.normal(size=(m, m))
    X = N * scales[:, None] / scales[None, :]
    d = np.asarray(balance(jnp.asarray(X), sweeps=4))
    assert np.all(np.log2(d) == np.round(np.log2(d)))
    ours = np.abs(X * d[None, :] / d[:, None]).sum(0).max()
    lapack = np.abs(matrix_balance(X, permute=False)[0]).sum(0).max()
    assert np.abs(X).sum(0).max() > 1e4 * lapack and ours <= 1.1 * lapack
    p0, p1, p2 = (np.asarray(p) for p in phi_functions(jnp.asarray(X)))
    F = np.zeros((3 * m, 3 * m))
    F[:m, :m], F[:m, m : 2 * m], F[m : 2 * m, 2 * m :] = N, np.eye(m), np.eye(m)
    E = expm(F)
    unscale = scales[None, :] / scales[:, None]  # S⁻¹ (.) S, entrywise
    for got, ref in ((p0, E[:m, :m]), (p1, E[:m, m : 2 * m]), (p2, E[:m, 2 * m :])):
        np.testing.assert_allclose(got * unscale, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
