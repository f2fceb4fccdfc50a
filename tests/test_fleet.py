"""The fleet (vehjax.fleet) and CabRide on a fleet: every drawn truck against its own model file,
the payload against a block of point masses, its static stroke against a float64 solve."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vehjax
from envs import cabride, core
from vehjax import fleet as fleet_mod
from vehjax.assembly import STANDARD_GRAVITY, as_jax
from vehjax.simulate import linear_system

N_TRUCKS = 3
N_STEPS = 60


@pytest.fixture(scope="module")
def truck48():
    return vehjax.load_model("truck48")


@pytest.fixture(scope="module")
def fleet(truck48):
    return fleet_mod.load_fleet("default", truck48)


def _values(fleet, model, **payload):
    """Drawn values with every spread at its model value and the given payload fields."""
    targets = fleet_mod._spread_targets(model)
    v = np.array([targets[n][1] if n in targets else 0.0 for n in fleet.names])
    for k, x in payload.items():
        v[fleet.names.index(f"payload.{k}")] = x
    return v


def test_payload_is_a_block_of_point_masses(fleet, truck48):
    """The laden frame's mass, CG and inertia tensor (about its CG, tensor sign) equal those of the
    frame plus a 5.0 x 2.3 x 1.0 m block summed as 40 x 20 x 10 point masses."""
    m, r = 4000.0, np.array([-3.1, 0.15, 1.9])
    truck = fleet_mod.truck_model(fleet, truck48, _values(fleet, truck48, mass=m, x=r[0], y=r[1], z=r[2]))
    b = truck48.topology.body_names.index("frame")
    M0, c0, J0 = (truck48.params["body"][k][b] for k in ("mass", "cg", "inertia"))
    n = (40, 20, 10)
    axes = [(np.arange(k) + 0.5) / k - 0.5 for k in n]
    pts = np.stack(np.meshgrid(*[a * s for a, s in zip(axes, fleet.payload_size)], indexing="ij"), -1).reshape(-1, 3)
    pts = pts + r
    dm = m / len(pts)
    mass = M0 + m
    cg = (M0 * c0 + dm * pts.sum(0)) / mass
    d0 = c0 - cg
    J = J0 + M0 * (d0 @ d0 * np.eye(3) - np.outer(d0, d0))
    dp = pts - cg
    J = J + dm * (np.einsum("pi,pi->p", dp, dp).sum() * np.eye(3) - dp.T @ dp)
    assert truck.params["body"]["mass"][b] == pytest.approx(mass, rel=1e-12)
    np.testing.assert_allclose(truck.params["body"]["cg"][b], cg, rtol=1e-12)
    # the grid's second moments are (1 - 1/n^2) of the block's: 1/100 of the block's own inertia at most
    np.testing.assert_allclose(truck.params["body"]["inertia"][b], J, atol=1e-2 * m * 5.0**2 / 12)
    others = [i for i in range(len(truck48.topology.body_names)) if i != b]
    np.testing.assert_array_equal(truck.params["body"]["mass"][others], truck48.params["body"]["mass"][others])


def test_payload_moves_the_stops_by_its_static_stroke(fleet, truck48):
    """Clearances shift by the stops' strokes under the payload's weight (a float64 least-squares
    solve of K x = f on the laden truck's file, independent of the refinement): the laden rear
    axle about 40 mm nearer its jounce stops, the cab's stops unmoved."""
    v = _values(fleet, truck48, mass=5800.0, x=-3.3, y=0.2, z=1.8)
    v[fleet.names.index("tyre_RL.stiffness.z")] *= 0.85  # a spread too: the truck's own K, not the model's
    truck = fleet_mod.truck_model(fleet, truck48, v)
    with jax.enable_x64(True):
        sys = linear_system(truck.topology, as_jax(truck.params))
        K, bs = np.asarray(sys.K), np.asarray(sys.bs)
    b = truck.topology.body_names.index("frame")
    arm = np.array([-3.3, 0.2, 1.8]) - truck.params["body"]["cg"][b]
    w = 5800.0 * STANDARD_GRAVITY
    f = np.zeros(K.shape[0])
    f[6 * b + 2 : 6 * b + 5] = -w, -w * arm[1], w * arm[0]
    s = bs @ np.linalg.lstsq(K, f, rcond=None)[0]
    stop0, stop = truck48.params["bump_stop"], truck.params["bump_stop"]
    np.testing.assert_allclose(stop["compression"], stop0["compression"] + s, atol=1e-7)
    np.testing.assert_allclose(stop["rebound"], stop0["rebound"] - s, atol=1e-7)
    names = [truck.topology.mount_names[st.mount] for st in truck.topology.bump_stops]
    cab = [i for i, n in enumerate(names) if n.startswith("cab")]
    rear = [i for i, n in enumerate(names) if n.startswith("shock_R")]
    assert np.all(np.abs(s[cab]) < 1e-4)
    assert -0.045 < s[rear].mean() < -0.035 and np.all(s[rear] < -0.030)  # 0.2 m off centre: one side more


def test_float32_build_agrees_with_the_files_float64_build(fleet, truck48):
    """The jitted float32 build of a truck (what the environments use) against make()'s float64
    build from the truck's model file: the measured precision of the float32 discretisation."""
    config = core.CabRideConfig()
    spec, params = core.make(dataclasses.replace(config, fleet="default"), truck48)
    values, arrays = jax.jit(core.draw_truck, static_argnums=0)(
        spec, fleet_mod.nominal(truck48, jnp.float32), core.truck_key(11)
    )
    truck = fleet_mod.truck_model(fleet, truck48, np.asarray(values, np.float64))
    _, ref = core.make(config, truck)
    tol = {"sys": 1e-5, "disc": 1e-4, "mats": 1e-4, "seat_rows": 1e-6, "stroke_limits": 1e-5}
    for field in core.TRUCK_FIELDS:
        for a, b in zip(jax.tree_util.tree_leaves(arrays[field]), jax.tree_util.tree_leaves(getattr(ref, field))):
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            assert np.abs(a - b).max() <= tol[field] * max(np.abs(b).max(), 1e-30), field


@pytest.fixture(scope="module")
def fleet_vec():
    env = cabride.CabRideVectorEnv(num_envs=N_TRUCKS, fleet="default", duration=1.0)
    yield env
    env.close()


@pytest.mark.slow
def test_vector_fleet_equals_single_envs_from_each_trucks_file(fleet_vec, fleet, truck48, tmp_path):
    """N fleet trucks in one vector env against N single environments, each built (make(), float64)
    from its truck's model file as the model writer wrote it and loaded it back: info["vehicle"]
    matches the file, and the episodes agree to the float32 build's precision (make()'s float64
    build) and to float32 rounding (the file's parameters through the same float32 build)."""
    obs, info = fleet_vec.reset(seed=123)
    assert info["_vehicle"].all()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (N_STEPS, N_TRUCKS, 4)).astype(np.float32)
    vec_obs, vec_rew = [obs], []
    for a in actions:
        o, r, *_ = fleet_vec.step(a)
        vec_obs.append(o)
        vec_rew.append(r)
    vec_obs, vec_rew = np.array(vec_obs), np.array(vec_rew)

    config = dataclasses.replace(fleet_vec.config, fleet="")
    step = jax.jit(core.step, static_argnums=0)
    frame = truck48.topology.body_names.index("frame")
    for i in range(N_TRUCKS):
        values = np.array([info["vehicle"][n][i] for n in fleet.names])
        path = tmp_path / f"truck{i}.toml"
        vehjax.write_model(path, fleet_mod.truck_model(fleet, truck48, values), comment=f"truck {i}")
        model = vehjax.load_model(path)
        drawn = dict(zip(fleet.names, values))
        assert model.params["body"]["mass"][frame] == pytest.approx(
            truck48.params["body"]["mass"][frame] + drawn["payload.mass"], rel=1e-12
        )
        j = model.topology.mount_names.index("tyre_FR")
        assert model.params["mount"]["stiffness"][j, 2] == pytest.approx(drawn["tyre_FR.stiffness.z"], rel=1e-12)
        s = model.topology.mount_names.index("cab_RL")
        k = [sa.mount for sa in model.topology.semi_active].index(s)
        assert model.params["semi_active"]["max"][k] == pytest.approx(drawn["cab_RL.semi_active.max"], rel=1e-12)

        spec, params = core.make(config, model)
        params = params._replace(a_ref=fleet_vec.params.a_ref)  # a fleet's reward scale is the model's, by design
        draw = {k: info[k][i] for k in ("road_class", "speed_kmh", "road_seed")}
        key = jax.random.PRNGKey(int(draw["road_seed"]))
        gd0 = vehjax.road.iso8608_gd0(str(draw["road_class"]))

        def episode(params, spec=spec, i=i, key=key, gd0=gd0, speed=draw["speed_kmh"] * core.KMH):
            o, state = core.reset(spec, params, key, gd0, speed)
            obs, rew = [np.asarray(o)], []
            for a in actions[:, i]:
                o, state, r, _, _ = step(spec, params, state, jnp.asarray(a))
                obs.append(np.asarray(o))
                rew.append(float(r))
            return np.array(obs), np.array(rew)

        # make()'s float64 build: the float32 build's error (within 1e-4, test above) grows to about 1e-3 of the
        # signals' size in 60 steps; a truck built from other values (a_ref's 5 % from one drawn
        # truck to the model) fails it
        single_obs, single_rew = episode(params)
        np.testing.assert_allclose(vec_obs[:, i], single_obs, rtol=0, atol=2e-3 * np.abs(single_obs).max())
        np.testing.assert_allclose(vec_rew[:, i], single_rew, rtol=0, atol=2e-3 * np.abs(single_rew).max())
        # the file's parameters through the environments' own float32 build: float32 rounding
        arrays = core.model_arrays(model.topology, spec.seat_index, config, as_jax(model.params, jnp.float32))
        single_obs, single_rew = episode(params._replace(**arrays))
        np.testing.assert_allclose(vec_obs[:, i], single_obs, rtol=0, atol=2e-5 * np.abs(single_obs).max())
        np.testing.assert_allclose(vec_rew[:, i], single_rew, rtol=0, atol=2e-5 * np.abs(single_rew).max())


def test_seeds_fix_trucks(fleet_vec):
    """One truck seed, one truck; another seed, another truck; sub-env i of reset(seed=s) is the
    single environment's truck of reset(seed=s + i)."""
    _, a = fleet_vec.reset(seed=7)
    _, b = fleet_vec.reset(seed=7)
    _, c = fleet_vec.reset(seed=8)
    for name in a["vehicle"]:
        np.testing.assert_array_equal(a["vehicle"][name], b["vehicle"][name])
    assert a["truck_seed"][1] == c["truck_seed"][0]
    assert a["vehicle"]["payload.mass"][0] != c["vehicle"]["payload.mass"][0]
    single = cabride.CabRideEnv(fleet="default", duration=1.0)
    _, info = single.reset(seed=8)
    assert info["truck_seed"] == a["truck_seed"][1]
    for name, value in info["vehicle"].items():
        assert value == pytest.approx(float(a["vehicle"][name][1]), rel=1e-6)
    _, fixed = single.reset(seed=1, options={"truck_seed": 42})
    _, again = single.reset(seed=2, options={"truck_seed": 42})
    assert fixed["vehicle"] == again["vehicle"] and fixed["road_seed"] != again["road_seed"]


def test_no_fleet_draws_the_same_episodes(fleet_vec):
    """Without a fleet the sampler draws exactly as before (no truck seed from the generator)."""
    sampler = cabride.EpisodeSampler(core.CabRideConfig())
    with_fleet = cabride.EpisodeSampler(core.CabRideConfig(fleet="default"))
    a = sampler.draw(np.random.default_rng(5))[3]
    b = with_fleet.draw(np.random.default_rng(5))[3]
    assert "truck_seed" not in a and a == {k: b[k] for k in a}
    with pytest.raises(ValueError, match="truck_seed needs a fleet"):
        sampler.draw(np.random.default_rng(5), {"truck_seed": 3})


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"spread": {"cab_*.stifness": [0.9, 1.1]}}, "matches no parameter"),
        ({"spread": {"cab_*.stiffness": [1.1, 0.9]}}, r"lo <= hi"),
        ({"spread": {"cab_*.stiffness": [0.0, 0.9]}}, r"0 < lo"),
        (
            {"payload": {"body": "chassis", "mass": [0, 1], "x": [0, 0], "y": [0, 0], "z": [0, 0], "size": [1, 1, 1]}},
            "not a body",
        ),
        ({"payload": {"body": "frame", "mass": [0, 1]}}, "missing size, x, y, z"),
        (
            {
                "payload": {
                    "body": "frame",
                    "mass": [0, 30000],
                    "x": [-3, -3],
                    "y": [0, 0],
                    "z": [2, 2],
                    "size": [1, 1, 1],
                }
            },
            "no clearance left",
        ),
        ({"spread": {"cab_*.damping.z": [0.05, 1.0]}}, "outside its semi-active range"),
        ({"payloads": {}}, "unknown table"),
    ],
)
def test_bad_fleets_are_named(truck48, doc, match):
    with pytest.raises(ValueError, match=match):
        fleet_mod.resolve(doc, truck48, "my_fleet.toml")


@pytest.mark.slow
def test_named_road_sets_carry_their_trucks():
    """On a fleet a named road's truck has the road's seed (so evaluation, tuning and fitting
    trucks are as disjoint as their roads, and apart from the random draws at or above
    RESERVED_ROAD_SEEDS), its drawn values in the road's info; episodes run each on its truck."""
    from train import common

    config = core.CabRideConfig(fleet="default", duration=0.2)
    roads = common.roads_by_seed(config, [1000, 1001])
    assert [r["truck_seed"] for r in roads.infos] == [1000, 1001]
    assert roads.trucks["sys"].M.shape[0] == 2
    masses = [r["vehicle"]["payload.mass"] for r in roads.infos]
    assert masses[0] != masses[1]
    _, single = cabride.CabRideEnv(fleet="default", duration=0.2).reset(options={"truck_seed": 1001})
    assert single["vehicle"]["payload.mass"] == pytest.approx(masses[1], rel=1e-6)
    model, spec, params = core.make_cached(config)
    zero = lambda p, o, s, k: (jnp.zeros(spec.n_dampers), s)  # noqa: E731
    run = common.episodes(spec, params, zero, None, None, roads.keys, roads.gd0, roads.speed, trucks=roads.trucks)
    same = common.episodes(spec, params, zero, None, None, roads.keys, roads.gd0, roads.speed)
    assert not np.allclose(np.asarray(run.rewards), np.asarray(same.rewards))  # the trucks, not the model, ran


def test_sb3_adapter_reports_each_trucks_values(fleet_vec):
    """The SB3 adapter's reset_infos carry each sub-env's drawn truck (a nested info)."""
    from envs.sb3 import CabRideVecEnv

    sb3 = CabRideVecEnv(num_envs=N_TRUCKS, fleet="default", duration=1.0)
    sb3.seed(5)
    sb3.reset()
    _, info = fleet_vec.reset(seed=5)
    for i in range(N_TRUCKS):
        assert sb3.reset_infos[i]["vehicle"]["payload.mass"] == info["vehicle"]["payload.mass"][i]
        assert sb3.reset_infos[i]["truck_seed"] == info["truck_seed"][i]


def test_trucks_shared_by_groups_of_sub_envs():
    """trucks_per_batch = 2 over 6 sub-envs: sub-envs 0-2 share one truck and 3-5 another, the
    two trucks differ, the same seed draws the same trucks, a reset of all of a truck's sub-envs
    draws it anew and one sub-env reset alone keeps its truck; the shared truck's sub-envs step as
    the single environment does on that truck (its truck_seed) and its sub-env's road."""
    env = cabride.CabRideVectorEnv(num_envs=6, fleet="default", duration=0.2, trucks_per_batch=2)
    _, info = env.reset(seed=11)
    payload, seeds = info["vehicle"]["payload.mass"], info["truck_seed"]
    assert len(set(payload[:3])) == 1 and len(set(payload[3:])) == 1 and payload[0] != payload[3]
    assert len(set(seeds[:3])) == 1 and seeds[0] != seeds[3]
    assert len(set(info["road_seed"])) == 6  # the roads stay each sub-env's own
    _, again = env.reset(seed=11)
    np.testing.assert_array_equal(again["vehicle"]["payload.mass"], payload)
    _, other = env.reset(seed=12)
    assert other["vehicle"]["payload.mass"][0] != payload[0]
    # one sub-env reset alone: its truck stays, and its info says which
    _, alone = env.reset(seed=[None] * 5 + [99], options={"reset_mask": np.arange(6) == 5})
    assert alone["truck_seed"][5] == other["truck_seed"][3]
    assert alone["vehicle"]["payload.mass"][5] == other["vehicle"]["payload.mass"][3]
    # sub-env 4 against the single environment with its road and its truck
    _, info = env.reset(seed=30)
    actions = np.random.default_rng(0).uniform(-1, 1, (10, 6, 4)).astype(np.float32)
    vec = np.array([env.step(a)[0][4] for a in actions])
    single = cabride.CabRideEnv(fleet="default", duration=0.2)
    options = {k: info[k][4] for k in ("road_class", "road_seed", "truck_seed")}
    single.reset(options={**options, "speed": float(info["speed_kmh"][4])})
    ref = np.array([single.step(a[4])[0] for a in actions])
    np.testing.assert_allclose(vec, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    with pytest.raises(ValueError, match="trucks_per_batch must divide num_envs = 6"):
        cabride.CabRideVectorEnv(num_envs=6, fleet="default", trucks_per_batch=4)
    with pytest.raises(ValueError, match="trucks_per_batch needs a fleet"):
        cabride.CabRideVectorEnv(num_envs=6, trucks_per_batch=2)
    assert [core.trucks_per_batch_of(n, None) for n in (3, 256, 1000, 4096)] == [3, 256, 250, 256]
