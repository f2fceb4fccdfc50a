"""Road-test identification (examples/roadtest_truck48, shortened): the cab mounts, the cab's payload
and its stops from frame- and cab-side accelerations, no road; the data made by the full truck48
with its stops at a finer time step and resampled, not by the cab-only model being fitted."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import vehjax
from vehjax import sysid
from vehjax.cli import main
from vehjax.data import write_csv
from vehjax.prescribed import substructure

EXAMPLE = Path(__file__).parents[1] / "examples" / "roadtest_truck48"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("make_example", EXAMPLE / "make_example.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def case(example):
    """The loaded truck, the true cab on its frame, the fit's start, 6.5 s of the example's
    record (its stops are touched at about 6 s) and that record's channels without noise."""
    truck = example.loaded_truck()
    clean = example.response(truck, duration=6.5)
    return truck, substructure(truck, ["cab"], "frame"), example.start_model(truck), example.record(clean), clean


def truth_of(model, names):
    plist = sysid.parameters.lookup(model.topology, names)
    return np.array([sysid.parameters.value(model.params, p) for p in plist])


def test_road_test_fit_recovers_the_mounts_the_payload_and_the_stops(example, case):
    truck, true_cab, start, record, _ = case
    result = sysid.fit(start, record, example.FREE)
    assert result.converged
    truth = dict(zip(result.names, truth_of(true_cab, result.names)))
    got = dict(zip(result.names, result.value))
    for c in ("FL", "FR", "RL", "RR"):
        assert got[f"cab_{c}.stiffness.z"] == pytest.approx(truth[f"cab_{c}.stiffness.z"], rel=0.03)
        assert got[f"cab_{c}.damping.z"] == pytest.approx(truth[f"cab_{c}.damping.z"], rel=0.05)
    assert got["cab.mass"] == pytest.approx(truth["cab.mass"], rel=0.02)
    for ax in "xyz":
        assert abs(got[f"cab.cg.{ax}"] - truth[f"cab.cg.{ax}"]) < 0.020
    # the start was 30 % light and 30-57 mm off: the fit moved them
    assert abs(start.params["body"]["mass"][0] / truth["cab.mass"] - 1) > 0.25
    # each stop's contact in the fitted motion is reported; a clearance the data do not need is a
    # lower bound, open above (FR and RR: the record's truck never touched them)
    assert [st["mount"] for st in result.stops] == ["cab_FL", "cab_FR", "cab_RL", "cab_RR"]
    for c in ("FR", "RR"):
        k = result.names.index(f"cab_{c}.bump_stop.clearance.compression")
        assert result.ci95[k, 1] == np.inf and any(f"'{result.names[k]}'" in w for w in result.warnings)
        assert result.value[k] <= truth[result.names[k]]
    assert max(result.nrmse.values()) < 0.04  # the record's noise is 3 % of each channel


def test_road_test_intervals_cover_the_truth(example, case):
    """Twelve noise draws of the shortened record (3 % on the cab's channels and on the frame's,
    whose noise enters as the input's): the 95 % intervals of the mounts, the mass and the centre
    of gravity hold the true values in about 95 % of the cases, and the errors over the standard
    errors spread as a unit normal. The fits start at the truth, with the inertia and the stops'
    clearances there: the statistics at the optimum are the subject (the search from 30-50 % off
    is the test above; ``make_example.py coverage`` gives every parameter of the example's fit)."""
    truck, true_cab, start, _, clean = case
    free = ["cab_*.stiffness.z", "cab_*.damping.z", "cab.mass", "cab.cg"]
    draws = [example.record(clean, noise_seed=100 + k) for k in range(12)]
    results = sysid.fit_batch(true_cab, draws, free)
    assert all(r.converged for r in results)
    plist = sysid.parameters.lookup(true_cab.topology, results[0].names)
    truth = truth_of(true_cab, results[0].names)
    values, se, ci = (np.array([getattr(r, f) for r in results]) for f in ("value", "stderr", "ci95"))
    inside = (ci[..., 0] <= truth) & (truth <= ci[..., 1])
    assert 0.90 <= inside.mean(), inside.mean()
    linear = np.array([p.linear for p in plist])
    z = np.where(linear, (values - truth) / se, np.log(values / truth) / (se / values))
    assert 0.8 < z.std() < 1.25, z.std()


def test_a_linear_fit_names_the_stops_the_record_touched(example, case, tmp_path, capsys):
    truck, true_cab, start, (columns, values), _ = case
    write_csv(tmp_path / "roadtest.csv", columns, values)
    vehjax.write_model(tmp_path / "cab.toml", start)
    sysid_free = [f"--free={f}" for f in example.FREE if "bump_stop" not in f and "product" not in f]
    args = ["fit", str(tmp_path / "cab.toml"), str(tmp_path / "roadtest.csv"), "--linear", "--json", *sysid_free]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    touched = [w for w in out["warnings"] if w.startswith("a linear model: the fitted motion would have touched")]
    assert any("'cab_FL'" in w for w in touched) and any("'cab_RL'" in w for w in touched), out["warnings"]
    assert {st["mount"] for st in out["bump_stops"] if st["compression_s"] > 0} >= {"cab_FL", "cab_RL"}
    # and its values are near the truth still: the contacts are short
    fitted = {n: v["value"] for n, v in out["parameters"].items()}
    assert fitted["cab_FL.stiffness.z"] == pytest.approx(truth_of(true_cab, ["cab_FL.stiffness.z"])[0], rel=0.05)
    # a stop's own parameters have no place in a linear fit
    assert main([*args, "--free", "cab_FL.bump_stop.clearance.compression"]) == 2
    assert "a linear fit leaves the bump stops out" in capsys.readouterr().err


def test_stop_clearances_and_force_scales_are_fitted_where_the_stops_act():
    """The cab on its frame shaken hard enough to hit every stop on both sides: clearances and
    force-law scales from 30 % off come back (the model that made the data, at its own time
    step: the gradients through the contacts are the subject)."""
    from vehjax.simulate import SimConfig, simulate

    cab = substructure(vehjax.load_model("truck48"), ["cab"], "frame")
    dt, t = 2e-3, np.arange(0, 4.0, 2e-3)
    a = np.zeros((len(t), 6))
    a[:, 2] = 9.0 * np.sin(2 * np.pi * 1.8 * t) * np.minimum(t, 1.0)  # bounce into the stops
    a[:, 3] = 4.0 * np.sin(2 * np.pi * 2.6 * t) * np.minimum(t, 1.0)  # and roll, side by side
    names, y = simulate(cab, a, config=SimConfig(dt=dt, damper_lag=0.0, velocity_tau=0.0))
    channels = [f"cab_at_{c}.az" for c in ("FL", "FR", "RL", "RR")] + ["driver_seat.az"]
    columns = ["t", *cab.topology.input_channels, *channels]
    values = np.column_stack([t, a, y[:, [list(names).index(c) for c in channels]]])
    free = ["cab_FL.bump_stop.clearance", "cab_RR.bump_stop.clearance", "cab_FL.bump_stop.scale", "cab_*.stiffness.z"]
    names_free = sysid.select(cab, free)
    truth = truth_of(cab, names_free)
    start = sysid.set_parameters(
        cab, {n: v * (0.7 if k % 2 else 1.3) for k, (n, v) in enumerate(zip(names_free, truth))}
    )
    result = sysid.fit(start, (columns, values), free)
    assert result.converged
    np.testing.assert_allclose(result.value, truth, rtol=1e-4)
    assert all(
        st["compression_s"] > 0.1 and st["rebound_s"] > 0.1
        for st in result.stops
        if st["mount"] in ("cab_FL", "cab_RR")
    )


def test_a_record_that_does_not_start_at_rest_is_fitted_after_it_settles(case):
    """The record from t = 1.5 s: the cab is moving at its first sample and the model starts at
    rest, so its first second is a start-up transient the data do not hold; ``settle`` leaves it
    out of the residuals (2 s of it: the transient decays as the slowest mode does, 1.2 Hz at
    13 %, to e^-2 in 2 s; what is left of it keeps the NRMSE above the noise)."""
    truck, true_cab, start, (columns, values), _ = case
    cut = values[values[:, 0] >= 1.5].copy()
    cut[:, 0] -= cut[0, 0]
    data = sysid.load_data((columns, cut), true_cab)
    err = np.abs(sysid.predict(true_cab, data) - data.values) / np.sqrt(np.mean(data.values**2, axis=0))
    n = int(round(1.0 / data.dt))
    assert err[:n].max() > 10 * np.sqrt(np.mean(err[n:] ** 2))  # the transient, then the noise
    free = ["cab_*.stiffness.z", "cab_*.damping.z"]
    names = sysid.select(true_cab, free)
    truth = truth_of(true_cab, names)
    guess = sysid.set_parameters(
        true_cab, {k: v * (1.3 if i % 2 else 0.7) for i, (k, v) in enumerate(zip(names, truth))}
    )
    result = sysid.fit(guess, data, free, settle=2.0)
    assert result.converged
    np.testing.assert_allclose(result.value[:4], truth[:4], rtol=0.03)  # the targets
    np.testing.assert_allclose(result.value[4:], truth[4:], rtol=0.05)
    with pytest.raises(ValueError, match="settle 9 s: must be >= 0 and shorter than the record"):
        sysid.fit(guess, data, free, settle=9.0)


def test_the_frames_noise_is_in_the_intervals_not_a_warning():
    """The cab on its frame without stops, the frame's motion through its four accelerometers
    with 10 % noise and the cab's channels exact: every residual is the model's response to the
    input's noise, correlated in time. With the input noise's covariance the fit does not warn
    of correlated residuals and its standard errors hold the scatter of repeated draws; with the
    inputs taken as exact it warns, and its standard errors are far smaller."""
    from vehjax.simulate import SimConfig, simulate

    cab = vehjax.without_bump_stops(substructure(vehjax.load_model("truck48"), ["cab"], "frame"))
    dt, n = 2e-3, 1500
    rng = np.random.default_rng(5)
    kernel = np.exp(-0.5 * (np.arange(-40, 41) * dt / 0.01) ** 2)  # band-limited body motion
    a = np.column_stack([np.convolve(rng.normal(size=n), kernel, "same") for _ in range(6)])
    a *= np.array([1.0, 1.0, 2.0, 0.5, 0.5, 0.3]) / a.std(axis=0)
    a[0] = 0.0
    names, y = simulate(cab, a, config=SimConfig(dt=dt, damper_lag=0.0, velocity_tau=0.0))
    frame = [f"frame_at_{c}.a{ax}" for c in ("FL", "FR", "RL", "RR") for ax in "xyz"]
    outputs = [f"cab_at_{c}.az" for c in ("FL", "FR", "RL", "RR")] + ["driver_seat.az"]
    clean = y[:, [list(names).index(c) for c in frame + outputs]]
    free = ["cab_*.stiffness.z", "cab_*.damping.z"]
    truth = truth_of(cab, sysid.select(cab, free))

    def draw(k):
        noisy = clean.copy()
        noisy[:, :12] += np.random.default_rng(k).normal(size=(n, 12)) * 0.1 * clean[:, :12].std(axis=0)
        return sysid.load_data((["t", *frame, *outputs], np.column_stack([dt * np.arange(n), noisy])), cab)

    draws = [draw(k) for k in range(8)]
    *results, exact = sysid.fit_batch(cab, [*draws, draws[0]._replace(input_noise=None)], free)
    correlated = "residuals are correlated in time"
    assert not any(w.startswith(correlated) for r in results for w in r.warnings)
    assert any(w.startswith(correlated) for w in exact.warnings)
    z = np.log(np.array([r.value for r in results]) / truth) / np.array([r.stderr / r.value for r in results])
    assert 0.6 < z.std() < 1.5, z.std()
    assert np.all(exact.stderr < 0.2 * results[0].stderr)
