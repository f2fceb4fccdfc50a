"""System identification (vehjax.sysid, `vehjax fit`): data validation, parametrisation, exact
Jacobians, recovery of truck48's cab mounts from time and FRF data, intervals, identifiability,
batches, the TOML writer, the CLI and the shipped example."""

import json
import shlex
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import body, model_from, mount, random_model

import vehjax
from vehjax import frf, sysid
from vehjax import road as road_mod
from vehjax import simulate as sim
from vehjax.cli import main
from vehjax.data import DataError, FrfMeasurements, Measurements, read_csv, write_csv, write_frf_csv
from vehjax.sysid import parameters as sysid_params

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "sysid_truck48"
CAB = ["cab_FL", "cab_FR", "cab_RL", "cab_RR"]
TRUCK_CHANNELS = ("driver_seat.az", "cab_at_FL.az", "cab_at_FR.az", "cab_at_RL.az", "cab_at_RR.az")
FREE = ["cab_*.stiffness.z", "cab_*.damping.z"]
FACTORS = np.array([1.5, 0.5, 0.5, 1.5, 0.5, 1.5, 1.5, 0.5])  # ±50 % starts, as the example's guesses


# ---------------------------------------------------------------------------------------------
# A small cab-on-frame-on-tyres model (12 DOF, four road channels): quick to compile


def mini_doc(lateral_damping=800.0):
    corners = {"FL": (1.5, 0.8), "FR": (1.5, -0.8), "RL": (-1.5, 0.8), "RR": (-1.5, -0.8)}
    cab_at = {"FL": (1.4, 0.6), "FR": (1.4, -0.6), "RL": (0.4, 0.7), "RR": (0.4, -0.7)}
    bodies = [
        body("frame", 2000, (0.0, 0.0, 1.0), np.diag([800.0, 3000.0, 3200.0])),
        body("cab", 500, (1.0, 0.0, 2.0), np.diag([300.0, 400.0, 350.0])),
    ]
    mounts = [
        mount(f"tyre_{c}", "frame", "ground", (x, y, 0.5), (2e5, 2e5, 8e5), (500.0, 500.0, 2000.0), road=c)
        for c, (x, y) in corners.items()
    ]
    mounts += [
        mount(
            f"cab_{c}",
            "cab",
            "frame",
            (x, y, 1.5),
            (5e4, 3e4, 2e4),
            (800.0, lateral_damping, 1200.0),
            semi_active={"axis": "z", "min": 100.0, "max": 5000.0},
        )
        for c, (x, y) in cab_at.items()
    ]
    points = [{"name": "seat", "body": "cab", "at": [1.2, 0.3, 2.3]}]
    points += [{"name": f"cab_at_{c}", "body": "cab", "at": [x, y, 1.5]} for c, (x, y) in cab_at.items()]
    return {
        "name": "mini",
        "description": 'cab on frame on tyres, "quoted" ünïcode',
        "body": bodies,
        "mount": mounts,
        "point": points,
    }


MINI_CHANNELS = ("seat.az", "cab_at_FL.az", "cab_at_FR.az", "cab_at_RL.az", "cab_at_RR.az")


@pytest.fixture(scope="module")
def mini():
    return model_from(mini_doc(), name="mini.toml")


def make_time_data(
    model,
    seed,
    *,
    duration=8.0,
    dt=0.01,
    noise=0.05,
    channels=MINI_CHANNELS,
    speed=60.0,
    symmetric=False,
    noise_seed=None,
):
    """A noisy record of ``model`` on a class-C road (``symmetric``: the same profile under every
    tyre at the same time, so nothing rolls or moves sideways)."""
    n = int(round(duration / dt))
    x, y = model.road_channel_positions()
    with jax.enable_x64(True):
        u = np.asarray(road_mod.iso8608_channels(jax.random.PRNGKey(seed), "C", speed / 3.6, dt, n, x, y))
    if symmetric:
        u = np.repeat(u[:, :1], u.shape[1], axis=1)
    names, values = sim.simulate(model, u, config=sim.SimConfig(dt=dt, damper_lag=0.0))
    clean = values[:, [list(names).index(c) for c in channels]]
    rng = np.random.default_rng(seed if noise_seed is None else noise_seed)
    noisy = clean + rng.normal(size=clean.shape) * noise * np.sqrt(np.mean(clean**2, axis=0))
    return Measurements(dt * np.arange(n + 1), u, tuple(channels), noisy, f"seed{seed}")


def make_frf_data(model, f, channels, seed=0, noise=0.05):
    ins = [f"road.{c}" for c in model.topology.road_channels]
    H = frf.frf(model, ins, channels, f)
    pairs = tuple((o, i) for o in channels for i in ins)
    Hp = np.stack([H[:, list(channels).index(o), ins.index(i)] for o, i in pairs], axis=1)
    rng = np.random.default_rng(seed)
    rms = np.sqrt(np.mean(np.abs(Hp) ** 2, axis=0))
    Hp = Hp + (rng.normal(size=Hp.shape) + 1j * rng.normal(size=Hp.shape)) / np.sqrt(2) * noise * rms
    return FrfMeasurements(np.asarray(f, float), pairs, Hp, "frf")


def guesses(model, names, factors):
    truth = np.array([sysid_params.value(model.params, p) for p in sysid_params.lookup(model.topology, names)])
    return sysid.set_parameters(model, dict(zip(names, truth * factors))), truth


# ---------------------------------------------------------------------------------------------
# Parameters, patterns, model files


def test_patterns_pick_parameters_in_order(mini):
    assert sysid.select(mini, ["cab_*.stiffness.z"]) == tuple(f"{m}.stiffness.z" for m in CAB)
    assert sysid.select(mini, ["cab_FL.damping"]) == ("cab_FL.damping.x", "cab_FL.damping.y", "cab_FL.damping.z")
    assert sysid.select(mini, ["cab.mass", "cab.inertia.xx", "cab_FR.damping.z", "cab.mass"]) == (
        "cab.mass",
        "cab.inertia.xx",
        "cab_FR.damping.z",
    )
    assert sysid.select(mini, ["frame.inertia"]) == ("frame.inertia.xx", "frame.inertia.yy", "frame.inertia.zz")
    assert "cab_RR.stiffness.y" in sysid.parameter_names(mini.topology)
    with pytest.raises(ValueError, match=r"'cab_XX\.\*': matches no parameter"):
        sysid.select(mini, ["cab_XX.*"])
    with pytest.raises(ValueError, match="at least one"):
        sysid.select(mini, [])
    zero = model_from(mini_doc(lateral_damping=0.0), name="zero.toml")
    with pytest.raises(ValueError, match=r"'cab_FL\.damping\.y': starts at 0"):
        sysid.select(zero, ["cab_FL.damping"])


def test_set_parameters_updates_params_and_document(mini, tmp_path):
    fitted = sysid.set_parameters(mini, {"cab_FL.stiffness.z": 12345.5, "cab.inertia.yy": 456.0, "frame.mass": 2100.0})
    assert fitted.params["mount"]["stiffness"][4, 2] == 12345.5 and mini.params["mount"]["stiffness"][4, 2] == 2e4
    assert fitted.params["body"]["inertia"][1, 1, 1] == 456.0 and fitted.params["body"]["mass"][0] == 2100.0
    path = tmp_path / "fitted.toml"
    vehjax.write_model(path, fitted, comment="first line\nsecond line")
    back = vehjax.load_model(path)
    assert path.read_text().startswith("# first line\n# second line\n")
    for group in ("body", "mount", "point", "semi_active"):
        for leaf, arr in fitted.params[group].items():
            np.testing.assert_array_equal(back.params[group][leaf], arr)
    assert back.document["description"] == mini.document["description"]
    # principal moments written as a list of three (the presets) are updated in place too
    truck = sysid.set_parameters(vehjax.load_model("truck48"), {"cab.inertia.zz": 975.0, "tyre_RR.damping.z": 1.0})
    assert (
        truck.document["body"][0]["inertia"] == [900.0, 1100.0, 975.0]
        and truck.params["body"]["inertia"][0, 2, 2] == 975.0
    )
    assert vehjax.parse_model(vehjax.dumps_model(truck.document)).params["mount"]["damping"][-1, 2] == 1.0
    # a model read from a file is written back with that file's comments, only the changed values rewritten
    truck_path = tmp_path / "truck.toml"
    vehjax.write_model(truck_path, truck, marks={("body", 0, "inertia"): "changed"})
    written = truck_path.read_text()
    comments = [line.strip() for line in truck.text.splitlines() if line.strip().startswith("#")]
    assert len(comments) > 20 and all(c in written for c in comments)
    assert "inertia = [900.0, 1100.0, 975.0]" in written and "changed" in written.split("inertia = ")[1].split("\n")[0]
    assert sum(a != b for a, b in zip(truck.text.splitlines(), written.splitlines())) == 2  # inertia, tyre damping
    back = vehjax.load_model(truck_path)
    for group in ("body", "mount", "point", "semi_active", "bump_stop"):
        for leaf, arr in truck.params[group].items():
            np.testing.assert_array_equal(back.params[group][leaf], arr)
    with pytest.raises(ValueError, match="unknown parameter 'cab.cg.w'"):
        sysid.set_parameters(mini, {"cab.cg.w": 1.0})
    # a centre of gravity, a product of inertia (principal moments become the tensor) and a stop's
    # clearance and scale are written back too, and parse back to the same values
    moved = sysid.set_parameters(
        vehjax.load_model("truck48"),
        {
            "cab.cg.x": -0.25,
            "cab.inertia_product.xz": -12.5,
            "cab_RL.bump_stop.clearance.rebound": 0.041,
            "cab_RL.bump_stop.scale": 1.25,
        },
    )
    assert moved.document["body"][0]["inertia"][0][2] == moved.document["body"][0]["inertia"][2][0] == -12.5
    assert moved.params["body"]["inertia"][0, 2, 0] == moved.params["body"]["inertia"][0, 0, 2] == -12.5
    again = vehjax.parse_model(vehjax.dumps_model(moved.document))
    for group in ("body", "bump_stop"):
        for leaf, arr in moved.params[group].items():
            np.testing.assert_array_equal(again.params[group][leaf], arr)
    assert again.params["body"]["cg"][0, 0] == -0.25 and again.params["bump_stop"]["rebound"][2] == 0.041
    # params changed behind the document's back are refused, not silently dropped
    stale = mini.replace_params(fitted.params)
    with pytest.raises(vehjax.ModelError, match="does not hold"):
        vehjax.write_model(tmp_path / "stale.toml", stale)


@pytest.mark.parametrize("source", ["cab6", "cabframe12", "truck48", "random"])
def test_toml_writer_round_trips(source, presets):
    if source == "random":
        doc = random_model(np.random.default_rng(3), n_bodies=3, n_mounts=9, road=True)  # 3x3 inertia tensors
        doc["description"] = 'tab\there, quote " backslash \\ del \x7f'
        model = model_from(doc)
    else:
        model = presets[source]
    back = vehjax.parse_model(vehjax.dumps_model(model.document))
    assert back.topology == model.topology and back.document == model.document
    for group in model.params:
        for leaf, arr in model.params[group].items():
            np.testing.assert_array_equal(back.params[group][leaf], arr)


def test_phi_discretisation_matches_van_loan_expm(mini, presets):
    """simulate.discretize (φ-functions of A dt) against scipy's expm of the Van Loan matrix."""
    from scipy.linalg import expm

    for model in (mini, presets["truck48"]):
        with jax.enable_x64(True):
            system = jax.jit(sim.linear_system, static_argnums=0)(model.topology, vehjax.assembly.as_jax(model.params))
            disc = jax.jit(sim.discretize, static_argnums=1)(system, 0.01)
        n = system.M.shape[0]
        Minv = np.linalg.inv(np.asarray(system.M))
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ np.asarray(system.K), -Minv @ np.asarray(system.C)]])
        m = 2 * n
        F = np.zeros((3 * m, 3 * m))
        F[:m, :m], F[:m, m : 2 * m], F[m : 2 * m, 2 * m :] = A, np.eye(m), np.eye(m)
        Ed = expm(F * 0.01)
        for ours, ref in (
            (disc.Phi, Ed[:m, :m]),
            (
                disc.E1,
                Ed[:m, 2 * m :]
                / 0.01
                @ np.concatenate([np.zeros((n, system.b.shape[0])), -Minv @ np.asarray(system.b).T]),
            ),
        ):
            assert np.max(np.abs(np.asarray(ours) - ref)) <= 1e-12 * np.max(
                np.abs(ref)
            )  # truck48: 2e-14 (unbalanced: 3e-11)


def test_prediction_follows_a_changed_semi_active_damping(mini):
    """The fit's simulation uses the traced damping as the passive command: a changed semi-active
    damping must give what `simulate` gives for a model file with that value."""
    data = make_time_data(mini, 1, duration=3.0, noise=0.0)
    changed = sysid.set_parameters(
        mini, {"cab_FL.damping.z": 3000.0, "cab_RR.damping.z": 300.0, "cab_FR.stiffness.z": 3e4}
    )
    names, ref = sim.simulate(changed, data.road, config=sim.SimConfig(dt=0.01, damper_lag=0.0))
    ref = ref[:, [list(names).index(c) for c in MINI_CHANNELS]]
    ours = sysid.predict(changed, data)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-8 * np.abs(ref).max())
    assert np.abs(sysid.predict(mini, data) - ref).max() > 1e-2 * np.abs(ref).max()  # and it does matter


# ---------------------------------------------------------------------------------------------
# Exact Jacobians


@pytest.mark.slow
def test_jacobian_matches_finite_differences(mini):
    data = make_time_data(mini, 2, duration=2.0)
    free = [
        "cab_FL.stiffness.z",
        "cab_RR.damping.z",
        "cab_FL.damping.x",
        "cab.mass",
        "cab.inertia.xx",
        "tyre_FL.stiffness.z",
    ]
    problems = [
        sysid.Problem(
            mini,
            data,
            free,
            bounds={"cab.mass": (300.0, 900.0), "cab_FL.damping.x": (100.0, None), "cab.inertia.xx": (None, 1e3)},
        ),
        sysid.Problem(mini, make_frf_data(mini, np.linspace(0.5, 15, 30), MINI_CHANNELS[:2]), free),
    ]
    # none; the semi-active range; a lower bound only; both; an upper bound only
    assert problems[0]._spec.bound_code == (0, 1, 2, 1, 3, 0) and problems[1]._spec.bound_code == (0, 1, 0, 0, 0, 0)
    for pr in problems:
        z = pr.z0 + np.linspace(-0.2, 0.2, len(free))
        J = pr.jacobian(z)
        h = 1e-5
        fd = np.column_stack([(pr.residuals(z + h * e) - pr.residuals(z - h * e)) / (2 * h) for e in np.eye(len(free))])
        scale = np.abs(J).max(axis=0)
        assert np.all(scale > 0)
        np.testing.assert_allclose(J / scale, fd / scale, rtol=0, atol=2e-6)
        # the cost gradient J^T r as well
        r = pr.residuals(z)
        g_fd = np.array(
            [
                (0.5 * np.sum(pr.residuals(z + h * e) ** 2) - 0.5 * np.sum(pr.residuals(z - h * e) ** 2)) / (2 * h)
                for e in np.eye(len(free))
            ]
        )
        np.testing.assert_allclose(J.T @ r, g_fd, rtol=1e-5, atol=1e-8 * np.abs(g_fd).max())
    # the bounded coordinates map back to the model's values at z0
    start = [sysid_params.value(mini.params, p) for p in sysid_params.lookup(mini.topology, free)]
    for pr in problems:
        np.testing.assert_allclose(np.exp(pr.log_values(pr.z0)), start, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# Fits on the small model


def test_mini_fit_recovers_and_reports(mini):
    data = make_time_data(mini, 3, duration=6.0)
    names = sysid.select(mini, FREE)
    start, truth = guesses(mini, names, FACTORS)
    seen = []
    res = sysid.fit(start, data, FREE, progress=lambda it, cost, done, total: seen.append((it, cost, done, total)))
    assert res.converged and res.names == names and res.warnings == []
    np.testing.assert_allclose(res.value, truth, rtol=0.03)
    np.testing.assert_array_equal(res.initial, truth * FACTORS)
    assert np.all(res.stderr > 0) and np.all(res.stderr < 0.05 * res.value)
    assert np.all(res.ci95[:, 0] < res.value) and np.all(res.value < res.ci95[:, 1])
    np.testing.assert_allclose(np.log(res.ci95[:, 1] / res.value), 1.959964 * res.stderr / res.value, rtol=1e-6)
    assert set(res.nrmse) == set(MINI_CHANNELS) and all(0.045 < v < 0.055 for v in res.nrmse.values())
    np.testing.assert_allclose(np.diag(res.correlation), 1.0)
    np.testing.assert_allclose(res.correlation, res.correlation.T, atol=1e-12)
    assert [s[0] for s in seen] == list(range(1, res.iterations + 1)) and seen[-1][2] == 1
    assert all(b[1] <= a[1] for a, b in zip(seen, seen[1:]))  # LM never accepts a worse point
    d = json.loads(res.to_json())
    assert set(d["parameters"][names[0]]) == {"initial", "value", "stderr", "ci95"}
    assert d["converged"] is True and d["warnings"] == [] and set(d["nrmse"]) == set(MINI_CHANNELS)
    # the fitted model reproduces the fitted response and carries the values into its document
    assert res.model.document["mount"][4]["stiffness"][2] == pytest.approx(res.value[0])
    assert sysid.predict(res.model, data).shape == data.values.shape


@pytest.mark.slow
def test_sandwich_covariance_weights_a_noisier_channel(mini):
    """With one channel five times noisier (relative to its r.m.s.) than the others, pooled
    s² (JᵀJ)⁻¹ would be wrong; the sandwich gives standard errors that match the scatter of the
    estimates over noise draws."""
    names = sysid.select(mini, ["cab_FL.stiffness.z", "cab_RL.damping.z"])
    draws = []
    for seed in range(8):
        data = make_time_data(mini, 5, duration=4.0, noise=0.0, noise_seed=seed)
        rng = np.random.default_rng(100 + seed)
        rms = np.sqrt(np.mean(data.values**2, axis=0))
        level = np.array([0.02, 0.02, 0.02, 0.02, 0.25])
        draws.append(data._replace(values=data.values + rng.normal(size=data.values.shape) * level * rms))
    res = sysid.fit_batch(mini, draws, names)
    est = np.log(np.array([r.value for r in res]))
    se = np.array([r.stderr / r.value for r in res])
    ratio = est.std(axis=0, ddof=1) / se.mean(axis=0)
    assert np.all((0.5 < ratio) & (ratio < 1.8)), ratio


@pytest.mark.slow
def test_unidentifiable_parameter_gets_its_warning(mini):
    # the same road under every tyre at once: bounce and pitch only, nothing moves sideways, and a
    # change of the cab's mass keeps it so: no channel responds to the lateral dampings at all
    data = make_time_data(mini, 4, duration=6.0, symmetric=True)
    res = sysid.fit(mini, data, ["cab.mass", "cab_*.damping.y"])
    lost = [w for w in res.warnings if w.startswith("not identifiable")]
    assert len(lost) == 4 and all("no measured channel responds" in w for w in lost)
    assert [w.split("'")[1] for w in lost] == [f"{m}.damping.y" for m in CAB]
    assert res.converged and res.value[0] == pytest.approx(500.0, rel=0.03) and np.isfinite(res.stderr[0])
    np.testing.assert_array_equal(res.value[1:], 800.0)  # never moved
    assert np.all(np.isinf(res.stderr[1:])) and np.all(np.isnan(res.ci95[1:])) and np.all(np.isnan(res.correlation[1:]))
    d = json.loads(res.to_json())
    assert d["parameters"]["cab_FL.damping.y"]["stderr"] is None and d["parameters"]["cab_FL.damping.y"]["ci95"] is None
    # fitting the four vertical stiffnesses separately lets the cab roll a little: the lateral
    # damping is then barely seen, and still flagged, while the stiffnesses are not
    free = ["cab_*.stiffness.z", "cab_FL.damping.y"]
    res = sysid.fit(mini, data, free)
    lost = [w for w in res.warnings if w.startswith("not identifiable")]
    assert len(lost) == 1 and "'cab_FL.damping.y'" in lost[0]
    np.testing.assert_allclose(res.value[:4], 2e4, rtol=0.1)
    # on the ordinary (rolling) road the same lateral damping is seen, and nothing is flagged
    res = sysid.fit(mini, make_time_data(mini, 4, duration=6.0), free)
    assert not any(w.startswith("not identifiable") for w in res.warnings) and res.stderr[4] < 0.5 * res.value[4]


@pytest.mark.slow
def test_parameters_acting_only_together_are_flagged(tmp_path):
    """Two mounts at the same point along the same axes: only their sum is identifiable."""
    doc = mini_doc()
    doc["mount"].append(dict(doc["mount"][4], name="cab_FL_twin"))
    twin = model_from(doc, name="twin.toml")
    data = make_time_data(twin, 5, duration=4.0)
    res = sysid.fit(twin, data, ["cab_FL.stiffness.z", "cab_FL_twin.stiffness.z", "cab_RR.stiffness.z"])
    lost = [w for w in res.warnings if w.startswith("not identifiable")]
    assert len(lost) == 2 and all("only a combination" in w for w in lost)
    assert "with 'cab_FL_twin.stiffness.z'" in lost[0] and "with 'cab_FL.stiffness.z'" in lost[1]
    assert (
        np.all(np.isinf(res.stderr[:2])) and np.isfinite(res.stderr[2]) and res.value[2] == pytest.approx(2e4, rel=0.03)
    )
    assert res.value[0] + res.value[1] == pytest.approx(4e4, rel=0.03)  # the sum is what the data fix


def test_weakly_identified_parameter_is_flagged(mini):
    # 40 % noise on a short record, and a damping the vertical accelerations barely see
    data = make_time_data(mini, 6, duration=3.0, noise=0.4)
    res = sysid.fit(mini, data, ["cab_FL.stiffness.z", "tyre_FL.damping.x"])
    flagged = [w for w in res.warnings if w.startswith("not identifiable")]
    assert len(flagged) == 1 and "'tyre_FL.damping.x'" in flagged[0] and "relative standard error" in flagged[0]
    assert res.stderr[1] / res.value[1] > 0.8 and res.stderr[0] / res.value[0] < 0.2
    assert np.all(np.isfinite(res.ci95)) and res.ci95[1, 0] < 500.0 < res.ci95[1, 1]
    # the threshold is the caller's
    assert not [
        w
        for w in sysid.fit(mini, data, ["cab_FL.stiffness.z", "tyre_FL.damping.x"], max_rse=5.0).warnings
        if w.startswith("not identifiable")
    ]


def test_batch_equals_single_fits_and_multistart(mini):
    datasets = [make_time_data(mini, s, duration=6.0) for s in (7, 8, 9)]
    names = sysid.select(mini, FREE)
    start, truth = guesses(mini, names, FACTORS)
    batch = sysid.fit_batch(start, datasets, FREE)
    for data, res in zip(datasets, batch):
        single = sysid.fit(start, data, FREE)
        np.testing.assert_allclose(res.value, single.value, rtol=1e-7)
        np.testing.assert_allclose(res.stderr, single.stderr, rtol=1e-5)
        assert res.iterations == single.iterations and res.converged
    # one start model per dataset: a fleet with its own guesses
    other, _ = guesses(mini, names, 1 / FACTORS)
    mixed = sysid.fit_batch([start, other, start], datasets, FREE)
    np.testing.assert_allclose(mixed[1].initial, truth / FACTORS)
    np.testing.assert_allclose(mixed[1].value, batch[1].value, rtol=1e-5)
    multi = sysid.fit(start, datasets[0], FREE, n_starts=3, seed=1)
    assert multi.starts == 3 and multi.converged
    np.testing.assert_allclose(multi.value, batch[0].value, rtol=1e-5)
    with pytest.raises(ValueError, match="same kind, channels, length"):
        sysid.fit_batch(start, [datasets[0], make_time_data(mini, 1, duration=4.0)], FREE)


def test_bounds(mini):
    data = make_time_data(mini, 3, duration=6.0)
    start = sysid.set_parameters(mini, {"cab_FL.stiffness.z": 1.6e4, "cab_FR.damping.z": 5000.0})
    res = sysid.fit(
        start, data, ["cab_FL.stiffness.z", "cab_FR.damping.z"], bounds={"cab_FL.stiffness.z": (1.5e4, 1.8e4)}
    )
    assert 1.5e4 < res.value[0] <= 1.8e4 and res.value[0] == pytest.approx(1.8e4, rel=1e-3)
    assert any("'cab_FL.stiffness.z' ended at its upper bound 18000 (bounds)" in w for w in res.warnings)
    with pytest.raises(ValueError, match="starting value 20000 lies outside"):
        sysid.fit(mini, data, ["cab_FL.stiffness.z"], bounds={"cab_FL.stiffness.z": (1e3, 1e4)})
    with pytest.raises(ValueError, match="need 0 <= lo < hi"):
        sysid.fit(mini, data, ["cab_FL.stiffness.z"], bounds={"cab_FL.stiffness.z": (5e4, 1e4)})
    with pytest.raises(ValueError, match="matches no free parameter"):
        sysid.fit(mini, data, ["cab_FL.stiffness.z"], bounds={"tyre_*": (1.0, 2.0)})
    # a semi-active damping stays inside its [min, max] without being told, and starts inside it
    assert 100.0 < res.value[1] < 5000.0 and res.value[1] == pytest.approx(1200.0, rel=0.05)
    assert sysid.Problem(start, data, ["cab_FR.damping.z"])._spec.bound_code == (1,)


# ---------------------------------------------------------------------------------------------
# Bad data: one clear error naming the column and row


def _write(path, header, rows):
    path.write_text("\n".join([",".join(header)] + [",".join(str(v) for v in r) for r in rows]) + "\n")
    return path


def _good_rows(n=12, channels=2):
    t = 0.01 * np.arange(n)
    rows = []
    for k in range(n):
        rows.append(
            [f"{t[k]:.2f}"]
            + ["0" if k == 0 else f"{1e-3 * np.sin(k + j):.6f}" for j in range(4)]
            + [f"{np.cos(k + j):.6f}" for j in range(channels)]
        )
    return rows


ROAD = ["road.FL", "road.FR", "road.RL", "road.RR"]


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing_t", "missing column 't'"),
        ("missing_road", "missing column 'road.RR'"),
        ("unknown", "unknown column 'speed'"),
        ("cannot_produce", "column 'cab_at_XX.az': the model cannot produce this channel"),
        ("unknown_road", "column 'road.XX': the model has no road channel 'XX'"),
        ("nan", "column 'seat.az', row 5: not finite"),
        ("inf", "column 'road.FR', row 7: not finite"),
        ("not_a_number", "column 'seat.az', row 4: not a number"),
        ("not_increasing", "column 't', row 6: time does not increase"),
        ("non_uniform", "column 't', row 9: non-uniform time step"),
        ("too_few", "column 't': 5 samples, need at least 10"),
        ("not_at_rest", "column 'road.FL', row 2: must start at 0"),
        ("all_zero", "column 'cab_at_FL.az': all zero"),
        ("no_channels", "no measured channel"),
        ("ragged", "row 3: 6 cells, the header has 7"),
    ],
)
def test_bad_time_data(case, message, mini, tmp_path):
    header = ["t"] + ROAD + ["seat.az", "cab_at_FL.az"]
    rows = _good_rows()
    if case == "missing_t":
        header, rows = header[1:], [r[1:] for r in rows]
    elif case == "missing_road":
        header, rows = header[:4] + header[5:], [r[:4] + r[5:] for r in rows]
    elif case == "unknown":
        header[-1] = "speed"
    elif case == "cannot_produce":
        header[-1] = "cab_at_XX.az"
    elif case == "unknown_road":
        header[-1] = "road.XX"
    elif case == "nan":
        rows[3][5] = "nan"
    elif case == "inf":
        rows[5][2] = "-inf"
    elif case == "not_a_number":
        rows[2][5] = ""
    elif case == "not_increasing":
        rows[4][0] = rows[3][0]
    elif case == "non_uniform":
        rows[7][0] = "0.0705"
    elif case == "too_few":
        rows = rows[:5]
    elif case == "not_at_rest":
        rows[0][1] = "0.001"
    elif case == "all_zero":
        for r in rows:
            r[6] = "0"
    elif case == "no_channels":
        header, rows = header[:5], [r[:5] for r in rows]
    elif case == "ragged":
        rows[1] = rows[1][:-1]
    path = _write(tmp_path / "data.csv", header, rows)
    with pytest.raises(DataError) as err:
        sysid.load_data(path, mini)
    text = str(err.value)
    assert message in text and text.startswith(str(path)) and "\n" not in text


def test_tables_given_in_memory_name_their_first_non_finite_value():
    """The validators check arrays that no reader has seen (the readers check their own files)."""
    from vehjax.data import frf_measurements, time_measurements

    rows = np.array(_good_rows(), dtype=float)
    rows[4, 5] = np.inf
    cols = ["t"] + ROAD + ["seat.az", "cab_at_FL.az"]
    with pytest.raises(DataError, match=r"^given: column 'seat\.az', row 6: not finite: inf$"):
        time_measurements("given", cols, rows, ("FL", "FR", "RL", "RR"), ("seat.az", "cab_at_FL.az"))
    f = np.linspace(1, 10, 8)
    values = np.column_stack([f, np.cos(f), np.sin(f)])
    values[2, 2] = np.nan
    with pytest.raises(DataError, match=r"^given\.npz: column 'seat\.az/road\.FL\.im', index 2: not finite: nan$"):
        frf_measurements(
            "given.npz", ["f_hz", "seat.az/road.FL.re", "seat.az/road.FL.im"], values, ("road.FL",), ("seat.az",)
        )


def test_bad_npz_and_frf_data(mini, tmp_path):
    rows = np.array(_good_rows(), dtype=float)
    cols = ["t"] + ROAD + ["seat.az", "cab_at_FL.az"]
    good = tmp_path / "good.npz"
    np.savez(good, **{c: rows[:, j] for j, c in enumerate(cols)})
    data = sysid.load_data(good, mini)
    assert data.channels == ("seat.az", "cab_at_FL.az") and data.values.shape == (12, 2)
    bad = rows.copy()
    bad[6, 5] = np.nan
    np.savez(tmp_path / "nan.npz", **{c: bad[:, j] for j, c in enumerate(cols)})
    with pytest.raises(DataError, match=r"nan\.npz: column 'seat\.az', index 6: not finite"):
        sysid.load_data(tmp_path / "nan.npz", mini)
    np.savez(tmp_path / "short.npz", **{c: rows[: (11 if c == "seat.az" else 12), j] for j, c in enumerate(cols)})
    with pytest.raises(DataError, match="column 'seat.az': 11 samples, column 't' has 12"):
        sysid.load_data(tmp_path / "short.npz", mini)
    # FRF files
    f = np.linspace(1, 10, 8)
    H = np.exp(1j * f)[:, None] * np.array([1.0, 2.0])
    ok = tmp_path / "frf.csv"
    write_frf_csv(ok, f, [("seat.az", "road.FL"), ("cab.z", "road.RR")], H)
    d = sysid.load_data(ok, mini)
    assert d.pairs == (("seat.az", "road.FL"), ("cab.z", "road.RR")) and d.channels == (
        "seat.az/road.FL",
        "cab.z/road.RR",
    )
    np.testing.assert_allclose(d.H, H, rtol=1e-9)
    header, values = read_csv(ok)
    cases = [
        (
            lambda h, v: (h[:2] + h[3:], np.delete(v, 2, axis=1)),
            "missing column 'seat.az/road.FL.im' (the imaginary part of 'seat.az/road.FL.re')",
        ),
        (lambda h, v: (["freq"] + h[1:], v), "missing column 'f_hz'"),
        (
            lambda h, v: (h[:1] + ["seat.az/road.XX.re", "seat.az/road.XX.im"] + h[3:], v),
            "the model has no FRF input 'road.XX'",
        ),
        (
            lambda h, v: (h[:1] + ["seat.ax2/road.FL.re", "seat.ax2/road.FL.im"] + h[3:], v),
            "the model cannot produce output 'seat.ax2'",
        ),
        (lambda h, v: (h[:1] + ["seat.az.re"] + h[2:], v), "unknown column 'seat.az.re'"),
        (lambda h, v: (h, np.vstack([v[:3], v[2:3], v[4:]])), "column 'f_hz', row 5: frequency does not increase"),
        (lambda h, v: (h, v[:1]), "column 'f_hz': 1 frequencies, need at least 2"),
    ]
    for k, (edit, message) in enumerate(cases):
        h, v = edit(list(header), values.copy())
        path = tmp_path / f"bad{k}.csv"
        write_csv(path, h, v)
        with pytest.raises(DataError) as err:
            sysid.load_data(path, mini)
        assert message in str(err.value), (k, str(err.value))
    # a response the model cannot give at its starting values (0 Hz with a free rolling mode)
    doc = mini_doc()
    for m in doc["mount"][:4]:
        m["stiffness"][0] = m["damping"][0] = 0.0
    rolling = model_from(doc, name="rolling.toml")
    with pytest.raises(ValueError, match="response at the starting values is not finite"):
        sysid.fit(rolling, make_frf_data(mini, np.array([0.0, 1.0, 2.0]), ("seat.az",)), ["cab_FL.stiffness.z"])
    # a record too short for the number of parameters is refused by the fit
    with pytest.raises(ValueError, match="4 residuals for 6 free parameters"):
        sysid.fit(
            mini,
            FrfMeasurements(np.array([1.0, 2.0]), (("seat.az", "road.FL"),), np.array([[1 + 1j], [2.0]])),
            ["cab_FL.stiffness", "cab_FL.damping"],
        )


# ---------------------------------------------------------------------------------------------
# truck48: the criteria


def test_truck48_frf_fit_recovers_cab_mounts(presets):
    truck = presets["truck48"]
    data = make_frf_data(truck, np.arange(0.5, 20.01, 0.25), TRUCK_CHANNELS, seed=0)
    names = sysid.select(truck, FREE)
    start, truth = guesses(truck, names, FACTORS)
    res = sysid.fit(start, data, FREE)
    assert res.converged and res.warnings == []
    np.testing.assert_allclose(res.value, truth, rtol=0.03)
    assert np.all((res.ci95[:, 0] < truth * 1.01) & (truth * 0.99 < res.ci95[:, 1]))
    assert len(res.nrmse) == 20 and all(0.04 < v < 0.06 for v in res.nrmse.values())


def test_example_dataset_is_what_its_command_makes(tmp_path, capsys):
    """examples/sysid_truck48/measured.csv is the output of the `vehjax simulate` line in
    make_example.sh."""
    script = (EXAMPLE / "make_example.sh").read_text().replace("\\\n", " ")
    line = next(line for line in script.splitlines() if line.strip().startswith("vehjax simulate"))
    argv = shlex.split(line)[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "remade.csv")
    argv[1] = str(EXAMPLE / argv[1])  # the model file, beside the script
    assert main(argv) == 0
    cols, remade = read_csv(tmp_path / "remade.csv")
    cols0, shipped = read_csv(EXAMPLE / "measured.csv")
    assert cols == cols0 == ["t"] + ROAD + list(TRUCK_CHANNELS) and shipped.shape == (2001, 10)
    np.testing.assert_allclose(remade, shipped, rtol=1e-7, atol=1e-12)
    # 5 % noise: the residual of the noise-free response is 5 % of each channel's r.m.s.
    names, clean = sim.simulate(vehjax.load_model(EXAMPLE / "truck48_linear.toml"), shipped[:, 1:5])
    clean = clean[:, [list(names).index(c) for c in TRUCK_CHANNELS]]
    ratio = np.sqrt(np.mean((shipped[:, 5:] - clean) ** 2, axis=0) / np.mean(clean**2, axis=0))
    np.testing.assert_allclose(ratio, 0.05, rtol=0.05)


def test_truck48_cli_fit_of_the_example(tmp_path, capsys, presets):
    """The issue's criterion: 20 s of driver_seat.az and the four cab-mount-point accelerations,
    5 % noise, class-C road at 60 km/h; eight parameters started ±50 % off; each within 3 %, in
    under 60 s (compilation included)."""
    guess = vehjax.load_model(EXAMPLE / "truck48_guess.toml")
    truth = np.array(
        [
            sysid_params.value(presets["truck48"].params, p)
            for p in sysid_params.lookup(guess.topology, sysid.select(guess, FREE))
        ]
    )
    start = np.array(
        [sysid_params.value(guess.params, p) for p in sysid_params.lookup(guess.topology, sysid.select(guess, FREE))]
    )
    np.testing.assert_allclose(start / truth, FACTORS)
    out = tmp_path / "fitted.toml"
    code = main(
        [
            "fit",
            str(EXAMPLE / "truck48_guess.toml"),
            str(EXAMPLE / "measured.csv"),
            "--free",
            FREE[0],
            "--free",
            FREE[1],
            "--json",
            "--out",
            str(out),
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    d = json.loads(captured.out)
    assert set(d) >= {"parameters", "nrmse", "converged", "warnings"} and d["converged"] and d["warnings"] == []
    names = list(d["parameters"])
    assert names == [f"{m}.stiffness.z" for m in CAB] + [f"{m}.damping.z" for m in CAB]
    value = np.array([d["parameters"][n]["value"] for n in names])
    np.testing.assert_allclose(value, truth, rtol=0.03)
    progress = [line for line in captured.err.splitlines() if line.startswith("fit: iteration")]
    assert len(progress) == d["iterations"] >= 3
    fitted = vehjax.load_model(out)
    np.testing.assert_allclose(
        [sysid_params.value(fitted.params, p) for p in sysid_params.lookup(fitted.topology, names)], value, rtol=1e-12
    )
    assert fitted.topology == guess.topology
    # the starting file's comments kept, each fitted line marked, the description no longer the guess's
    text = out.read_text()
    assert all(line in text for line in guess.text.splitlines() if line.startswith("#"))
    assert (
        text.count("# fitted: stiffness.z ") == 4 and text.count("; damping.z ") + text.count("fitted: damping.z") == 4
    )
    assert fitted.document["description"].startswith("fitted by vehjax fit to ")


@pytest.mark.slow
def test_truck48_intervals_cover_the_truth():
    """Repeated noise draws (and roads): each fit recovers the eight parameters from ±50 % within
    3 % and the 95 % intervals contain the true values in at least 90 % of the cases. (truck48
    without its bump stops: the linear least-squares statistics are the subject, and twenty fits
    through the stops' sub-stepped step would cost the suite minutes.)"""
    truck = vehjax.without_bump_stops(vehjax.load_model("truck48"))
    draws = [
        make_time_data(truck, seed, duration=10.0, channels=TRUCK_CHANNELS, noise_seed=1000 + seed)
        for seed in range(20)
    ]
    names = sysid.select(truck, FREE)
    start, truth = guesses(truck, names, FACTORS)
    results = sysid.fit_batch(start, draws, FREE)
    assert all(r.converged for r in results)
    values = np.array([r.value for r in results])
    np.testing.assert_allclose(values, np.broadcast_to(truth, values.shape), rtol=0.03)
    inside = np.array([(r.ci95[:, 0] <= truth) & (truth <= r.ci95[:, 1]) for r in results])
    assert inside.mean() >= 0.90, inside.mean()
    # and the standard errors are the scatter: z-scores of unit spread
    zscores = (np.log(values) - np.log(truth)) / np.array([r.stderr / r.value for r in results])
    assert 0.7 < zscores.std() < 1.3


# ---------------------------------------------------------------------------------------------
# CLI


@pytest.fixture(scope="module")
def mini_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("mini")
    model_path = d / "mini.toml"
    model = model_from(mini_doc(), d, name="mini.toml")
    data_path = d / "data.csv"
    assert (
        main(
            [
                "simulate",
                str(model_path),
                "--road",
                "C",
                "--duration",
                "6",
                "--seed",
                "3",
                "--noise",
                "26.02",
                "--outputs",
                ",".join(MINI_CHANNELS),
                "--out",
                str(data_path),
            ]
        )
        == 0
    )
    return model, model_path, data_path


def test_cli_fit(mini_files, tmp_path, capsys):
    model, model_path, data_path = mini_files
    capsys.readouterr()
    out, plot = tmp_path / "fitted.toml", tmp_path / "fit.png"
    free = ["--free", "cab_F*.stiffness.z", "--free", "cab_FL.damping.y", "--free", "cab.mass"]
    assert (
        main(["fit", str(model_path), str(data_path)] + free + ["--out", str(out), "--json", "--plot", str(plot)]) == 0
    )
    captured = capsys.readouterr()
    d = json.loads(captured.out)
    assert list(d["parameters"]) == ["cab_FL.stiffness.z", "cab_FR.stiffness.z", "cab_FL.damping.y", "cab.mass"]
    for name, p in d["parameters"].items():
        assert set(p) == {"initial", "value", "stderr", "ci95"}
        assert p["initial"] == pytest.approx(
            sysid_params.value(model.params, sysid_params.lookup(model.topology, [name])[0])
        )
        # the data were made by the model itself: the fit stays at the truth, within its intervals
        assert p["ci95"][0] < p["initial"] < p["ci95"][1] and p["value"] == pytest.approx(p["initial"], rel=0.03)
    assert (
        isinstance(d["converged"], bool) and isinstance(d["warnings"], list) and set(d["nrmse"]) == set(MINI_CHANNELS)
    )
    assert captured.err.count("fit: iteration") == d["iterations"]
    fitted = vehjax.load_model(out)
    assert fitted.params["body"]["mass"][1] == pytest.approx(d["parameters"]["cab.mass"]["value"], rel=1e-12)
    assert out.read_text().startswith("# Fitted by vehjax fit to ")
    assert plot.stat().st_size > 10000
    # the readable table
    assert main(["fit", str(model_path), str(data_path)] + free) == 0
    text = capsys.readouterr().out
    assert text.startswith("parameter") and "cab_FL.damping.y" in text and "NRMSE" in text and "converged after" in text


def test_cli_fit_frf_data_and_errors(mini_files, tmp_path, capsys):
    model, model_path, data_path = mini_files
    frf_path = tmp_path / "frf.csv"
    data = make_frf_data(model, np.linspace(0.5, 12, 40), ("seat.az",), seed=2)
    write_frf_csv(frf_path, data.f_hz, data.pairs, data.H)
    capsys.readouterr()
    assert (
        main(
            [
                "fit",
                str(model_path),
                str(frf_path),
                "--free",
                "cab_RL.damping.z",
                "--json",
                "--plot",
                str(tmp_path / "frf.png"),
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert set(d["nrmse"]) == {f"seat.az/road.{c}" for c in ("FL", "FR", "RL", "RR")} and d["converged"]
    for argv, message in [
        (["--free", "nothing.*"], "free parameter 'nothing.*': matches no parameter"),
        (["--free", "cab_FL.stiffness.z", "--bound", "cab_FL.stiffness.z=1e3"], "--bound: expected PATTERN=LO:HI"),
        (["--free", "cab_FL.stiffness.z", "--starts", "0"], "--starts and --max-iter must be >= 1"),
    ]:
        assert main(["fit", str(model_path), str(data_path)] + argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and err.startswith("vehjax fit: error:")
    bad = tmp_path / "bad.csv"
    bad.write_text(data_path.read_text().replace("seat.az", "seat.azz", 1))
    assert main(["fit", str(model_path), str(bad), "--free", "cab_FL.stiffness.z"]) == 2
    err = capsys.readouterr().err
    assert "column 'seat.azz': the model cannot produce this channel" in err and err.count("\n") == 1
