"""Bump stops in the simulator: against ``scipy.integrate.solve_ivp`` (DOP853, tight tolerance,
every switch of the stop law located as an event and the integration restarted there), the
energy through contacts, gradients against finite differences, and a model without stops
unchanged (against the numbers the code gave before stops existed)."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import model_from
from scipy.integrate import solve_ivp
from test_bumpstop import CURVE, cab_on_frame

import vehjax
from vehjax import bumpstop, control, simulate
from vehjax.assembly import as_jax

DATA = Path(__file__).parent / "data"


class StopLaw:
    """The stop law written out in NumPy for the oracle (vehjax.bumpstop's docstring)."""

    def __init__(self, stop):
        self.cp, self.cf = np.asarray(stop["curve_p"]), np.asarray(stop["curve_f"])
        self.comp, self.reb, self.damp = (np.asarray(stop[k]) for k in ("compression", "rebound", "damping"))
        self.slope = (self.cf[:, -1] - self.cf[:, -2]) / (self.cp[:, -1] - self.cp[:, -2])

    def F(self, j, p):
        if p <= self.cp[j, -1]:
            return float(np.interp(p, self.cp[j], self.cf[j]))
        return self.cf[j, -1] + self.slope[j] * (p - self.cp[j, -1])

    def __call__(self, s, sd):
        h = np.zeros_like(s)
        for j in range(len(s)):
            pr, pc = s[j] - self.reb[j], -self.comp[j] - s[j]
            if pr > 0:
                h[j] = max(self.F(j, pr) + self.damp[j] * sd[j], 0.0)
            elif pc > 0:
                h[j] = min(-self.F(j, pc) + self.damp[j] * sd[j], 0.0)
        return h

    def levels(self, j):
        """The strokes where stop j's law switches: both clearances and the curve's breakpoints."""
        return [self.reb[j] + p for p in self.cp[j][:-1]] + [-self.comp[j] - p for p in self.cp[j][:-1]]


def oracle(sys, road, dt, c, x0=None):
    """States (N+1, 2n) and accelerations at every sample of the road's first-order hold, dampers at
    fixed coefficients ``c``: each step by DOP853 (rtol 1e-11), stopped at every switch of the stop
    law (an event) and restarted just past it."""
    Minv = np.asarray(sys.Minv)
    K, C, Kr, Cr, b, l, bs, ls = (np.asarray(a) for a in (sys.K, sys.C, sys.Kr, sys.Cr, sys.b, sys.l, sys.bs, sys.ls))
    dc = np.asarray(c) - np.asarray(sys.c_nom)
    law = StopLaw(sys.stop)
    n = K.shape[0]
    x = np.zeros(2 * n) if x0 is None else np.asarray(x0, float)
    xs, accs = [x.copy()], []
    for k in range(road.shape[0] - 1):
        u0, ud, t_k = road[k], (road[k + 1] - road[k]) / dt, k * dt

        def f(t, x, u0=u0, ud=ud, t_k=t_k):
            q, qd = x[:n], x[n:]
            u = u0 + ud * (t - t_k)
            h = law(bs @ q - ls @ u, bs @ qd - ls @ ud)
            g = dc * (b @ qd - l @ ud)
            return np.concatenate([qd, Minv @ (-K @ q - C @ qd + Kr @ u + Cr @ ud - b.T @ g - bs.T @ h)])

        events = []
        for j in range(bs.shape[0]):
            for level in law.levels(j):

                def event(t, x, j=j, level=level, u0=u0, ud=ud, t_k=t_k):
                    return bs[j] @ x[:n] - ls[j] @ (u0 + ud * (t - t_k)) - level

                event.terminal = True
                events.append(event)
        accs.append(f(t_k, x)[n:])  # at t_k⁺, the step's road slope (the simulator's outputs)
        t, t1 = t_k, t_k + dt
        while t1 - t > 1e-13:
            sol = solve_ivp(f, (t, t1), x, method="DOP853", rtol=1e-11, atol=1e-12, events=events)
            x, t = sol.y[:, -1], sol.t[-1]
            if sol.status == 1 and t1 - t > 1e-13:
                hair = min(1e-9, t1 - t)
                x = solve_ivp(f, (t, t + hair), x, method="DOP853", rtol=1e-11, atol=1e-12).y[:, -1]
                t += hair
        xs.append(x.copy())
    return np.array(xs), np.array(accs)


def rel_rms(a, b):
    return np.sqrt(np.mean((a - b) ** 2, axis=0)) / np.sqrt(np.mean(b**2, axis=0))


def _road(dt, T, phase=0.7):
    t = np.arange(int(round(T / dt)) + 1) * dt
    left = 0.04 * np.sin(2 * np.pi * 1.7 * t) * (t > 0.2) + 0.05 * np.exp(-(((t - 0.8) / 0.05) ** 2))
    right = 0.04 * np.sin(2 * np.pi * 1.7 * t + phase) * (t > 0.2)
    return np.stack([left, right], 1)


MODELS = {
    # one linear stop, and a curve with compression != rebound and contact damping
    "curve-asymmetric": {
        0: {"axis": "z", "clearance": 0.006, "stiffness": 4e5},
        1: {"axis": "z", "clearance": [0.004, 0.008], "curve": CURVE, "damping": 2e3},
    },
    # stops on the frame's tyre mounts too (the road end moves), a semi-active cab damper at max
    "road-mounts-semi-active": {
        0: {"axis": "z", "clearance": [0.008, 0.005], "curve": [[0, 0], [0.003, 500.0], [0.01, 9000.0]]},
        2: {"axis": "z", "clearance": 0.01, "stiffness": 2e6},
        3: {"axis": "z", "clearance": 0.012, "stiffness": 2e6},
    },
}


def _model(name):
    doc = cab_on_frame(MODELS[name])
    if name == "road-mounts-semi-active":
        doc["mount"][1]["semi_active"] = {"axis": "z", "min": 300.0, "max": 9000.0}
    return model_from(doc)


def _simulate(model, road, dt, command):
    sys, disc = simulate.discrete_system(model.topology, as_jax(model.params), dt)
    config = simulate.SimConfig(dt=dt, damper_lag=0.0, velocity_tau=0.0)
    ctrl, cp = control.BY_NAME["passive"], {"c": jnp.asarray(command)}
    traj = simulate.rollout(sys, disc, config, jnp.asarray(road), ctrl, cp)
    return sys, traj


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MODELS))
def test_stops_against_solve_ivp_with_events(name, x64):
    """At the control step dt = 0.01 s: strokes and body displacements within 1 % relative r.m.s.,
    point accelerations within 2 %, with the stops in contact a good part of the time; the error
    falls as dt falls."""
    model = _model(name)
    errors = {}
    for dt in (0.01, 0.005):
        road = _road(dt, 1.5)
        n_sa = len(model.topology.semi_active)
        command = np.full(n_sa, 9000.0) if n_sa else np.zeros(0)
        sys, traj = _simulate(model, road, dt, command)
        xs = np.asarray(traj.x)
        ref, ref_acc = oracle(sys, road, dt, command)
        n = model.topology.n_dof
        bs, ls = np.asarray(sys.bs), np.asarray(sys.ls)
        s_sim, s_ref = xs[:, :n] @ bs.T - road @ ls.T, ref[:, :n] @ bs.T - road @ ls.T
        stop = {k: np.asarray(v) for k, v in sys.stop.items()}
        contact = ((s_ref > stop["rebound"]) | (s_ref < -stop["compression"])).mean(axis=0)
        assert np.all(contact > 0.15), contact  # in contact a good part of the time
        acc = np.asarray(simulate.trajectory_accelerations(sys, traj))[:-1]
        P = np.asarray(sys.P).reshape(-1, n)  # every point's (and no point: the cab) acceleration
        rows = P if P.size else np.eye(n)[[2, 8]]
        errors[dt] = (
            rel_rms(s_sim, s_ref).max(),
            rel_rms(xs[:, :n][:, [2, 8]], ref[:, :n][:, [2, 8]]).max(),  # cab and frame heave
            rel_rms(acc @ rows.T, ref_acc @ rows.T).max(),
        )
    strokes, bodies, accelerations = errors[0.01]
    assert strokes <= 0.01 and bodies <= 0.01 and accelerations <= 0.02, errors
    # second order without contact damping; its jump at first contact leaves first order (about half)
    assert all(e2 < 0.8 * e1 for e1, e2 in zip(errors[0.01], errors[0.005])), errors


def test_energy_is_conserved_through_contacts(x64):
    """No damping, no road, no semi-active damper: from a displacement that drives the cab through
    its stops (about twenty contacts in 3 s), kinetic + elastic (mounts and stops) energy stays
    constant to the integrator's accuracy, about second order in dt (the error is the stop force's
    linear-in-time treatment across each first contact; without contact the discretisation is exact)."""
    doc = cab_on_frame(
        {
            0: {"axis": "z", "clearance": 0.01, "stiffness": 4e5},
            1: {"axis": "z", "clearance": [0.008, 0.012], "curve": CURVE},
        }
    )
    for m in doc["mount"]:
        m["damping"] = [0.0, 0.0, 0.0]
    model = model_from(doc)
    n = model.topology.n_dof
    drift = {}
    for dt in (0.01, 0.0025):
        sys, disc = simulate.discrete_system(model.topology, as_jax(model.params), dt)
        x0 = np.zeros(2 * n)
        x0[2], x0[4] = 0.04, 0.01  # cab heave 40 mm, pitch 10 mrad: both stops hit, both ways
        state = simulate.initial_state(sys)._replace(x=jnp.asarray(x0))
        state = state._replace(qdd=simulate.accelerations(sys, state.x, jnp.zeros(2), jnp.zeros(2), sys.c_nom))
        road = jnp.zeros((int(round(3.0 / dt)) + 1, 2))
        traj, _, _ = simulate.rollout_from(
            sys, disc, simulate.SimConfig(dt=dt, damper_lag=0.0), road, control.passive(), {"c": sys.c_nom}, state, ()
        )
        x = np.asarray(traj.x)
        q, qd = x[:, :n], x[:, n:]
        M, K = np.asarray(sys.M), np.asarray(sys.K)
        s = q @ np.asarray(sys.bs).T
        stops = np.asarray(jax.vmap(lambda si, st=sys.stop: bumpstop.energy(st, si).sum())(jnp.asarray(s)))
        E = 0.5 * np.einsum("ki,ij,kj->k", qd, M, qd) + 0.5 * np.einsum("ki,ij,kj->k", q, K, q) + stops
        assert stops.max() > 0.2 * E[0], "the stops must take a good share of the energy"
        drift[dt] = np.max(np.abs(E - E[0])) / E[0]
    assert drift[0.01] < 0.02 and drift[0.0025] < 0.25 * drift[0.01], drift


def _contact_loss():
    """d(mean squared cab heave acceleration) of (stop stiffness, stop clearance, mount stiffness)
    scales, through a run in and out of contact."""
    model = _model("curve-asymmetric")
    road = jnp.asarray(_road(0.01, 1.0))
    params = as_jax(model.params)

    def loss(theta):
        p = {
            **params,
            "bump_stop": {
                **params["bump_stop"],
                "curve_f": params["bump_stop"]["curve_f"].at[0].multiply(theta[0]),
                "rebound": params["bump_stop"]["rebound"].at[1].multiply(theta[1]),
            },
            "mount": {**params["mount"], "stiffness": params["mount"]["stiffness"].at[0, 2].multiply(theta[2])},
        }
        sys, disc = simulate.discrete_system(model.topology, p, 0.01)
        config = simulate.SimConfig(dt=0.01, damper_lag=0.0)
        traj = simulate.rollout(sys, disc, config, road, control.passive(), {"c": sys.c_nom})
        acc = simulate.trajectory_accelerations(sys, traj)
        return jnp.mean(acc[:, 2] ** 2)

    return loss


@pytest.mark.slow
def test_gradient_through_contacts_matches_finite_differences(x64):
    """The gradient (reverse mode) and the Jacobian (forward mode) against central differences."""
    loss = _contact_loss()
    theta = jnp.ones(3)
    g = jax.grad(loss)(theta)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(np.asarray(jax.jacfwd(loss)(theta)), np.asarray(g), rtol=1e-9)
    for i in range(3):
        h = 1e-6
        e = jnp.zeros(3).at[i].set(h)
        fd = (float(loss(theta + e)) - float(loss(theta - e))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=2e-3), i


@pytest.mark.slow
def test_implicit_contact_derivative_equals_differentiating_newton(x64, monkeypatch):
    """The stops' forces differentiated implicitly at the root (``_contact_forces``' rule) give the
    gradient that differentiating through its Newton iterations gives, where Newton converges."""
    loss = _contact_loss()
    theta = jnp.ones(3)
    implicit = np.asarray(jax.grad(loss)(theta))
    monkeypatch.setattr(simulate._contact, "_contact_forces", simulate._contact._contact_forces.fun)
    through = np.asarray(jax.grad(loss)(theta))
    assert np.abs(through).min() > 0
    np.testing.assert_allclose(implicit, through, rtol=1e-7)


def test_batched_stop_parameters_equal_single_runs(x64):
    model = _model("curve-asymmetric")
    road = jnp.asarray(_road(0.01, 0.5))
    params = as_jax(model.params)
    scales = jnp.asarray([0.5, 1.0, 2.0])

    def run(scale):
        p = {**params, "bump_stop": {**params["bump_stop"], "curve_f": params["bump_stop"]["curve_f"] * scale}}
        sys, disc = simulate.discrete_system(model.topology, p, 0.01)
        return simulate.rollout(sys, disc, simulate.SimConfig(), road, control.passive(), {"c": sys.c_nom}).x

    batched = jax.jit(jax.vmap(run))(scales)
    for i, s in enumerate(scales):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(run(s)), rtol=1e-12, atol=1e-15)
    assert not np.allclose(np.asarray(batched[0]), np.asarray(batched[2]))


def test_a_model_without_stops_simulates_as_before(x64):
    """truck48 with its bump stops removed (``vehjax.without_bump_stops``, the truck before they
    existed) over a class-D road, open loop (passive) and closed loop (skyhook): the states and
    outputs the code gave before bump stops existed (tests/data/no_stops_reference.json, written at
    commit 14b66ab), to 1e-12."""
    ref = json.loads((DATA / "no_stops_reference.json").read_text())
    model = vehjax.without_bump_stops(vehjax.load_model("truck48"))
    assert not model.topology.bump_stops
    sys, disc = simulate.discrete_system(model.topology, as_jax(model.params), 0.01)
    road = jnp.asarray(ref["road"])
    for name, ctrl, cp in (
        ("passive", control.passive(), control.passive_params(model)),
        ("skyhook", control.skyhook(), {"c_sky": np.full(4, 4000.0)}),
    ):
        traj = simulate.rollout(sys, disc, simulate.SimConfig(), road, ctrl, as_jax(cp))
        x = np.asarray(traj.x)[::40]
        np.testing.assert_allclose(x, ref[name]["x"], rtol=0, atol=1e-12 * np.abs(x).max())
        out = np.asarray(simulate.outputs(sys, traj))[-1]
        np.testing.assert_allclose(out, ref[name]["outputs_last"], rtol=1e-12, atol=1e-12 * np.abs(out).max())


def test_cli_reports_stop_contacts_from_its_own_outputs(tmp_path, capsys):
    """``vehjax simulate --json``: per stop, the contact time, largest penetration and peak force,
    as computed here from the run's own CSV (strokes and ``<mount>.stop_force``), the stop force
    being k × penetration for a linear stop; modes name the stops they leave out."""
    import tomli_w
    from test_bumpstop import _definition

    from vehjax.cli import main

    doc = cab_on_frame(
        {
            0: {"axis": "z", "clearance": 0.006, "stiffness": 4e5},
            1: {"axis": "z", "clearance": [0.004, 0.008], "curve": CURVE},
        }
    )
    path = tmp_path / "stops.toml"
    path.write_text(tomli_w.dumps(doc))
    out = tmp_path / "run.csv"
    argv = ["simulate", str(path), "--road", "D", "--speed", "80", "--duration", "2", "--json", "--out", str(out)]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    header = out.read_text().splitlines()[0].split(",")
    values = np.loadtxt(out, delimiter=",", skiprows=1)
    table = {name: values[:, i] for i, name in enumerate(header)}
    for st, (clearance, curve) in zip(
        report["bump_stops"], (((0.006, 0.006), [[0, 0], [1, 4e5]]), ((0.004, 0.008), CURVE))
    ):
        s, force = table[f"{st['mount']}.strokez"], table[f"{st['mount']}.stop_force"]
        pen = np.maximum(np.maximum(s - clearance[1], -clearance[0] - s), 0.0)
        assert st["contact_s"] == pytest.approx(np.count_nonzero(pen > 0) * 0.01) and st["contact_s"] > 0.2
        assert st["max_penetration"] == pytest.approx(pen.max(), rel=1e-6)
        assert st["peak_force"] == pytest.approx(np.abs(force).max(), rel=1e-6)
        np.testing.assert_allclose(np.abs(force), _definition(curve, pen), rtol=1e-6, atol=1e-6)
    assert main(["simulate", str(path), "--road", "D", "--speed", "80", "--duration", "2"]) == 0
    text = capsys.readouterr().out
    assert "bump stop" in text and "cab_F" in text and "peak force [kN]" in text
    assert main(["modes", str(path)]) == 0
    assert "free-stroke" in capsys.readouterr().err


@pytest.mark.slow
def test_cabride_on_a_truck_with_stops(tmp_path):
    """CabRide on truck48 with asymmetric stops on its cab mounts: the stroke limits are the stops'
    clearances, the stops push back (strokes stay near them on a rough road where the stopless
    truck goes far past), the reward's penalty uses both limits, and info reports each stop's
    contact time and peak force as computed here from the episode's states."""
    import gymnasium as gym

    import envs  # noqa: F401

    # a progressive polyurethane cab-mount stop (N at m)
    curve = [[0.0, 0.0], [0.005, 500.0], [0.01, 1500.0], [0.015, 4000.0], [0.02, 10000.0], [0.025, 25000.0]]
    base = vehjax.without_bump_stops(vehjax.load_model("truck48"))
    doc = json.loads(json.dumps(base.document))
    for st in base.topology.semi_active:
        doc["mount"][st.mount]["bump_stop"] = {"axis": "z", "clearance": [0.03, 0.02], "curve": curve}
    path, plain_path = tmp_path / "truck_stops.toml", tmp_path / "truck_no_stops.toml"
    path.write_text(vehjax.dumps_model(doc))
    plain_path.write_text(vehjax.dumps_model(base.document))
    kwargs = {"duration": 3.0, "stroke_limit": 0.05}
    env = gym.make("CabRide-v0", model=str(path), **kwargs)
    plain = gym.make("CabRide-v0", model=str(plain_path), **kwargs)
    limits = np.asarray(env.unwrapped.params.stroke_limits)
    np.testing.assert_allclose(limits, [[0.03] * 4, [0.02] * 4], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(plain.unwrapped.params.stroke_limits), 0.05, rtol=1e-6)
    options = {"road_class": "D", "speed": 80.0, "road_seed": 3}
    soft = -np.ones(4, np.float32)  # the softest damping: the largest strokes
    strokes, plain_strokes, rewards, forces = [], [], [], []
    env.reset(seed=0, options=options)
    plain.reset(seed=0, options=options)
    for _ in range(env.unwrapped.config.n_steps):
        _, r, _, _, info = env.step(soft)
        _, _, _, _, plain_info = plain.step(soft)
        strokes.append(info["strokes"])
        plain_strokes.append(plain_info["strokes"])
        rewards.append(r)
        forces.append(info["stop_forces"])
    s, forces = np.array(strokes), np.array(forces)
    assert np.abs(np.array(plain_strokes)).max() > 0.06  # without stops: far past the clearances
    # the stops push back: under half the stopless truck's largest strokes (115-200 mm here)
    assert np.all(np.abs(s).max(axis=0) < 0.5 * np.abs(np.array(plain_strokes)).max(axis=0))
    in_contact = (s > 0.02) | (s < -0.03)
    np.testing.assert_allclose(info["stop_contact_s"], in_contact.sum(axis=0) * 0.01, atol=0.011)
    np.testing.assert_allclose(info["peak_stop_force"], np.abs(forces).max(axis=0), rtol=1e-6)
    assert in_contact.any(axis=0).all() and np.all(info["peak_stop_force"] > 0)
    # the penalty term: max(0, s/rebound - 1, -s/compression - 1)^2, from the info's strokes
    over = np.maximum(np.maximum(s / 0.02, -s / 0.03) - 1.0, 0.0)
    penalty = 10.0 * (over**2).sum(axis=1)
    assert np.all(-np.array(rewards) >= penalty - 1e-4) and penalty.max() > 0
    # the vector env (NEXT_STEP autoreset): the last step reports the episode's contacts, the
    # reset step after it the new episode's, none yet
    vec = gym.make_vec("CabRide-v0", num_envs=2, model=str(path), duration=1.0, stroke_limit=0.05)
    vec.reset(seed=0, options={"road_class": "D", "speed": 80.0})
    for _ in range(vec.unwrapped.config.n_steps):
        _, _, _, truncated, info = vec.step(np.tile(soft, (2, 1)))
    assert truncated.all() and np.all(info["stop_contact_s"].sum(axis=1) > 0)
    _, _, _, _, info = vec.step(np.tile(soft, (2, 1)))
    assert np.all(info["stop_contact_s"] == 0) and np.all(info["peak_stop_force"] == 0)


def test_frequency_domain_refuses_stop_forces():
    """The linear, free-stroke FRF has no bump-stop force channel: asking for one is an error, not
    another channel's response."""
    from vehjax import frf

    model = _model("curve-asymmetric")
    with pytest.raises(ValueError, match="not in the linear, free-stroke system"):
        frf.frf(model, ["road.L"], ["cab_F.stop_force"], np.array([1.0, 2.0]))
    H = frf.frf(model, ["road.L"], ["cab_F.strokez", "fr_R.strokez"], np.array([1.0, 2.0]))
    assert not np.allclose(H[:, 0], H[:, 1])


def test_lqg_design_scales_strokes_by_the_stops_clearances():
    """The environment's LQG weighs the strokes against the stops' clearances where the model has
    stops: the config's ``stroke_limit`` then changes nothing (no second constant to keep in step);
    on the truck without stops it is the scale."""
    import dataclasses

    from envs import core

    truck = vehjax.load_model("truck48")
    config = core.CabRideConfig()
    loose = dataclasses.replace(config, stroke_limit=0.5)
    K = np.asarray(core.design_lqg(config, truck, 1.0)["K"])
    np.testing.assert_array_equal(np.asarray(core.design_lqg(loose, truck, 1.0)["K"]), K)
    linear = vehjax.without_bump_stops(truck)  # the same 50 mm as the stops' clearances: the same design
    np.testing.assert_allclose(
        np.asarray(core.design_lqg(config, linear, 1.0)["K"]), K, rtol=1e-9, atol=1e-9 * np.abs(K).max()
    )
    assert np.abs(np.asarray(core.design_lqg(loose, linear, 1.0)["K"]) - K).max() > 0.01 * np.abs(K).max()


def test_stop_newton_jacobian_needs_no_pivoting(x64):
    """The stops' Newton step solves J δ = r without pivoting (``simulate._stop_solve``). On
    truck48, with the dampers at every combination of their limits and random contact sets (slopes
    up to three times the curves', contact damping on or off), every pivot of the elimination is
    its row's largest entry, and the float32 solve agrees with float64's."""
    import itertools

    from vehjax import bumpstop

    model = vehjax.load_model("truck48")
    sys, disc = simulate.discrete_system(model.topology, as_jax(model.params), 0.01)
    sm = simulate.stop_matrices(sys, disc, 0.01)
    nst, ns = sys.bs.shape[0], sys.b.shape[0]
    slopes = np.cumsum(np.asarray(bumpstop.hinges(sys.stop["curve_p"], sys.stop["curve_f"])[1]), axis=-1)
    S, VEs1, RE1, REs1 = (np.asarray(a) for a in (sm.S, sm.VEs1, sm.RE1, sm.REs1))
    rng = np.random.default_rng(0)
    worst_pivot, Js = np.inf, []
    for ends in itertools.product([0, 1], repeat=ns):
        dc1 = np.where(np.array(ends), np.asarray(sys.c_max), np.asarray(sys.c_min)) - np.asarray(sys.c_nom)
        Z_h = np.linalg.solve(np.eye(ns) - S * dc1[None], VEs1)
        sig_h = REs1 + (RE1 * dc1[None]) @ Z_h
        for _ in range(50):
            on = rng.random(nst) < 0.6
            segment = rng.integers(0, slopes.shape[1], nst)
            k = np.where(on, slopes[np.arange(nst), segment] * rng.uniform(0.5, 3.0, nst), 0.0)
            c = np.where(on & (rng.random(nst) < 0.7), np.asarray(sys.stop["damping"]), 0.0)
            J = np.eye(nst) - k[:, None] * sig_h[:nst] - c[:, None] * sig_h[nst:]
            M = J.copy()
            for i in range(nst):  # Gaussian elimination without pivoting: each pivot against its row
                worst_pivot = min(worst_pivot, abs(M[i, i]) / np.abs(M[i]).max())
                M[i + 1 :] -= np.outer(M[i + 1 :, i] / M[i, i], M[i])
            Js.append(J)
    Js, rs = np.array(Js), rng.normal(size=(len(Js), nst))
    want = np.linalg.solve(Js, rs[..., None])[..., 0]
    got = np.asarray(jax.vmap(simulate._stop_solve)(jnp.asarray(Js, jnp.float32), jnp.asarray(rs, jnp.float32)))
    worst_error = np.max(np.abs(got - want).max(axis=1) / np.abs(want).max(axis=1))
    assert worst_pivot >= 1.0 - 1e-12 and worst_error < 1e-5, (worst_pivot, worst_error)
