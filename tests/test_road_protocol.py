"""The road protocol of the environments (envs.core's roads): the spec's grammar and errors, event
roads against the event's formula along each tyre's path, measured roads against the file they
come from, and the one draw rule of random episodes."""

from pathlib import Path

import jax
import numpy as np
import pytest

import envs  # noqa: F401  (registers CabRide-v0)
from envs import core
from envs.cabride import EpisodeSampler
from vehjax.road import iso8608_gd0

RIDE12 = str(Path(__file__).parent / "data" / "ride12.toml")  # the tests' small CabRide model
_reset = jax.jit(core.reset, static_argnums=0)


def test_road_specs_parse_and_bad_ones_name_the_term():
    assert core.parse_road("iso8608") == core.Road()
    road = core.parse_road("iso8608 + pothole(depth=0.05, length=0.6, at=30) + step(height=0.02, at=40, rise=0.5)")
    assert road.base == "iso8608"
    assert road.events == (core.Event("bump", -0.05, 0.6, 30.0), core.Event("step", 0.02, 0.5, 40.0))
    assert core.parse_road("bump(height=0.1, length=0.4, at=5, track='left')").events[0].track == "left"
    assert core.parse_road("measured('a/b.csv') + bump(height=0.1, length=0.4, at=5)").path == "a/b.csv"
    bad = {
        "bump(height=0.1)": "road term bump(height=0.1): missing length, at",
        "bump(height=0.1, length=0.4, at=5, width=2)": "unknown width",
        "pothole(depth=-0.1, length=0.4, at=5)": "depth must be > 0",
        "bump(height=0.1, length=0.4, at=5, track='up')": "track must be one of",
        "iso8608 + measured('x.csv')": "two base roads",
        "measured(3)": "measured takes one file path",
        "speedbump": "unknown 'speedbump'",
        "bump(0.1, 0.4, 5)": "give its values by keyword",
        "iso8608 +": "not a road spec",
        "": "road must be a road spec",
    }
    for spec, message in bad.items():
        with pytest.raises(ValueError, match="^[^\n]*$") as err:
            core.parse_road(spec)
        assert message in str(err.value), (spec, str(err.value))
    with pytest.raises(ValueError, match="road term speedbump"):
        core.make(core.CabRideConfig(model=RIDE12, road="speedbump"))


def _road(config, key, speed, gd0=0.0):
    spec, params = core.make_cached(config)[1:]
    return np.asarray(_reset(spec, params, key, gd0, speed)[1].road, np.float64), spec


def test_event_road_is_the_event_on_each_tyres_path_over_the_random_profile():
    key, v, dt = jax.random.PRNGKey(3), 10.0, 0.01
    events = "bump(height=0.08, length=0.5, at=4) + pothole(depth=0.05, length=0.6, at=9, track='left')"
    with_events = core.CabRideConfig(model=RIDE12, road=f"iso8608 + {events}", duration=2.0, road_classes=("B",))
    plain = core.CabRideConfig(model=RIDE12, duration=2.0, road_classes=("B",))
    gd0 = float(iso8608_gd0("B"))
    u, spec = _road(with_events, key, v, gd0)
    u0, _ = _road(plain, key, v, gd0)
    x, y = np.asarray(spec.x_tyre), np.asarray(spec.y_tyre)
    t = dt * np.arange(u.shape[0])[:, None]
    s = v * t - (x.max() - x)  # each tyre's distance travelled past the front tyres' start (m)

    def bump(s, h, length, at):
        tau = (s - at) / length
        return np.where((tau >= 0) & (tau <= 1), 0.5 * h * (1 - np.cos(2 * np.pi * tau)), 0.0)

    expected = bump(s, 0.08, 0.5, 4.0) + np.where(y > 0, 1.0, 0.0) * bump(s, -0.05, 0.6, 9.0)
    # float32 positions (up to 20 m: 1e-6 m) on slopes up to pi h / length = 0.5 m/m
    np.testing.assert_allclose(u - u0, expected, atol=2e-6)
    assert (u - u0).max() > 0.07 and (u - u0)[:, y > 0].min() < -0.049 and (u - u0)[:, y < 0].min() > -1e-6


def _measured_csv(path, dt, n, channels=("FL", "FR", "RL", "RR")):
    t = dt * np.arange(n)
    rng = np.random.default_rng(0)
    u = np.cumsum(rng.normal(0, 1e-3, (n, len(channels))), axis=0)
    u[0] = 0.0
    header = ",".join(["t", *(f"road.{c}" for c in channels)])
    np.savetxt(path, np.column_stack([t, u]), delimiter=",", header=header, comments="", fmt="%.12g")
    return u


def test_measured_road_is_a_window_of_the_file_from_rest(tmp_path):
    file = tmp_path / "road.csv"
    u = _measured_csv(file, 0.005, 1201)  # 6 s at 200 Hz; the environment steps at 100 Hz
    config = core.CabRideConfig(model=RIDE12, road=f"measured({str(file)!r})", duration=2.0)
    spec, params = core.make(config)
    every_other = u[::2]  # the file's samples on the environment's 0.01 s grid (resampling exact there)
    starts = set()
    for seed in range(12):
        road = np.asarray(_reset(spec, params, jax.random.PRNGKey(seed), 0.0, 12.0)[1].road, np.float64)
        assert road.shape == (spec.road_steps + 1, 4)
        start = int(np.argmin([np.abs(road - (every_other[k : k + 201] - every_other[k])).max() for k in range(401)]))
        np.testing.assert_allclose(road, every_other[start : start + 201] - every_other[start], atol=1e-6)
        starts.add(start)
    assert len(starts) > 6 and max(starts) <= 400  # windows drawn by the road key, all within the record
    short = tmp_path / "short.csv"
    _measured_csv(short, 0.01, 150)
    with pytest.raises(ValueError, match=r"short.csv: 1.49 s of road, shorter than an episode \(2 s\)"):
        core.make(core.CabRideConfig(model=RIDE12, road=f"measured({str(short)!r})", duration=2.0))
    with pytest.raises(ValueError, match="missing column 'road.RR'"):
        _measured_csv(short, 0.01, 300, channels=("FL", "FR", "RL"))
        core.make(core.CabRideConfig(model=RIDE12, road=f"measured({str(short)!r})", duration=2.0))


def test_the_sampler_draws_by_the_one_rule():
    config = core.CabRideConfig(model=RIDE12, fleet="", road_classes=("B", "C", "D"), speed_range=(30.0, 90.0))
    key = jax.random.PRNGKey(11)
    d = core.draw_episodes(config, key, 64)
    infos = EpisodeSampler(config).draws(key, 64)
    assert [i["road_class"] for i in infos] == [config.road_classes[int(c)] for c in d.road_class]
    assert [i["speed_kmh"] for i in infos] == [float(v) for v in d.speed_kmh]
    assert [i["road_seed"] for i in infos] == [int(s) for s in d.road_seed]
    assert {i["road_class"] for i in infos} == {"B", "C", "D"}
    assert all(30 <= i["speed_kmh"] <= 90 and i["road_seed"] >= core.RESERVED_ROAD_SEEDS for i in infos)


SHAC_SETTINGS = dict(iterations=3, num_envs=3, horizon=10, net=(16, 16), eval_every=3, eval_roads=2)
SHAC_SETTINGS.update(critic_iters=2, critic_minibatches=2, env={})


def test_shacs_reset_draws_the_samplers_episodes():
    from train import shac

    config = core.CabRideConfig(model=RIDE12, duration=0.2)
    trainer = shac.Trainer(config, shac.PROFILES["quick"].replace(**SHAC_SETTINGS))
    ts, _ = trainer.init(0)
    key = jax.random.PRNGKey(7)
    reset = jax.jit(trainer.reset)(trainer.params, ts, key)
    infos = EpisodeSampler(config).draws(key, trainer.n)
    spec, params = core.make_cached(config)[1:]
    for i, info in enumerate(infos):
        speed = np.float32(info["speed_kmh"]) * np.float32(core.KMH)
        gd0 = iso8608_gd0(info["road_class"])
        _, state = _reset(spec, params, jax.random.PRNGKey(info["road_seed"]), gd0, speed)
        np.testing.assert_array_equal(np.asarray(reset.env.speed[i]), np.asarray(state.speed))
        # the same road (another seed's would differ wholly); float32 sums fused otherwise in the vmapped reset
        np.testing.assert_allclose(np.asarray(reset.env.road[i]), np.asarray(state.road), rtol=1e-4, atol=1e-7)
        assert np.abs(np.asarray(state.road)).max() > 1e-3


@pytest.mark.parametrize("kind", ["measured", "event"])
def test_shac_trains_and_evaluates_on_a_measured_and_an_event_road(kind, tmp_path):
    from train import shac
    from train.common import roads_by_seed
    from train.evaluate import LearnedPolicy
    from train.registry import run

    if kind == "measured":
        _measured_csv(tmp_path / "road.csv", 0.01, 400)
        road = f"measured({str(tmp_path / 'road.csv')!r})"
    else:
        road = "iso8608 + pothole(depth=0.04, length=0.5, at=2)"
    plain_env = dict(model=RIDE12, duration=0.2, observation="sensors", action="damping")  # (the road is the subject)
    config = core.CabRideConfig(road=road, **plain_env)
    trainer = shac.Trainer(config, shac.PROFILES["quick"].replace(**SHAC_SETTINGS))
    (tmp_path / "run").mkdir()
    shac.train(trainer, tmp_path / "run", 0, False, lambda *a: None)
    policy = LearnedPolicy(tmp_path / "run" / "policy.zip")
    roads = roads_by_seed(config, [1000, 1001, 1002])
    out = run(policy.controller(config), roads)
    plain = run(policy.controller(core.CabRideConfig(**plain_env)), roads)
    assert out["score"].shape == (3,) and np.all(np.isfinite(out["score"]))
    assert np.all(np.abs(out["score"] - plain["score"]) > 1e-3 * plain["score"])  # another road than ISO 8608's
