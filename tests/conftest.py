"""Shared fixtures: float64 for analysis tests, model builders, loaded presets."""

import os
import sysconfig

# tests run console scripts (``vehjax``) by name: they are found where this interpreter's install
# scheme puts them (a virtual environment's bin/), as its activation would, activated or not
os.environ["PATH"] = os.pathsep.join([sysconfig.get_path("scripts"), os.environ.get("PATH", os.defpath)])
# the suite compiles afresh (no persistent compilation cache: its workers would write one entry at
# once; tests/test_cli.py and the bench's start rows turn it on where it is the subject)
os.environ.setdefault("VEHJAX_COMPILE_CACHE", "0")
# the suite is mostly XLA compiling (docs/performance.md, "The test suite"): its two workers share
# two cores, so one thread each, and the CPU backend's optimisation off (a quarter off the time;
# the programs' results are what the tests check, not their speed: benchmarks run without this)
os.environ.setdefault(
    "XLA_FLAGS",
    "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1 --xla_backend_optimization_level=0",
)

import jax  # noqa: E402
import numpy as np
import pytest
import tomli_w

import vehjax


@pytest.fixture(scope="module", autouse=True)
def _fresh_compilations_per_module():
    """Each test module's compiled programs are dropped after it (``jax.clear_caches``): a worker
    that runs many modules otherwise holds every program it compiled, and two full runs of the
    suite on 2 workers each lost a worker inside XLA's compiler late in the run (a segfault, an
    abort) in a module that passes alone."""
    yield
    jax.clear_caches()


@pytest.fixture
def x64():
    """Run the test body with JAX float64 enabled (the library never flips it globally)."""
    with jax.enable_x64(True):
        yield


def model_from(doc: dict, tmp_path=None, name="model.toml") -> vehjax.Model:
    """Build a Model from a Python dict in the TOML schema (written to a file when tmp_path given)."""
    text = tomli_w.dumps(doc)
    if tmp_path is None:
        return vehjax.parse_model(text, source=name)
    path = tmp_path / name
    path.write_text(text)
    return vehjax.load_model(path)


def body(name, mass, cg, inertia):
    return {
        "name": name,
        "mass": float(mass),
        "cg": [float(v) for v in cg],
        "inertia": np.asarray(inertia, float).tolist(),
    }


def mount(name, body_, to, at, k, c=(0.0, 0.0, 0.0), **extra):
    out = {
        "name": name,
        "body": body_,
        "to": to,
        "at": [float(v) for v in at],
        "stiffness": [float(v) for v in k],
        "damping": [float(v) for v in c],
    }
    out.update(extra)
    return out


def random_rotation(rng) -> np.ndarray:
    """A uniformly random proper rotation matrix (QR of a Gaussian matrix, sign-fixed)."""
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q @ np.diag(np.sign(np.diag(R)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def random_inertia(rng) -> np.ndarray:
    """A physical inertia tensor: random principal moments obeying the triangle inequality, rotated."""
    p = rng.uniform(1.0, 2.0, size=3)  # any three numbers in [1, 2] satisfy I1 + I2 >= I3
    Q = random_rotation(rng)
    return Q @ np.diag(p * rng.uniform(50, 500)) @ Q.T


def random_model(rng, n_bodies=3, n_mounts=8, ground_mounts=3, with_axes=True, road=False) -> dict:
    """A random, valid model document: bodies connected in a chain plus random extra mounts."""
    bodies = [body(f"b{i}", rng.uniform(50, 2000), rng.uniform(-2, 2, 3), random_inertia(rng)) for i in range(n_bodies)]
    mounts = []
    for j in range(n_mounts):
        a = j % n_bodies
        if j < ground_mounts:
            to = "ground"
        else:
            to = f"b{(a + 1 + rng.integers(n_bodies - 1)) % n_bodies}" if n_bodies > 1 else "ground"
        extra = {}
        if with_axes:
            extra["axes"] = random_rotation(rng).tolist()
        if road and to == "ground":
            extra["road"] = f"r{j % 2}"
        mounts.append(
            mount(
                f"m{j}", f"b{a}", to, rng.uniform(-2, 2, 3), rng.uniform(1e3, 1e5, 3), rng.uniform(10, 1e3, 3), **extra
            )
        )
    return {
        "body": bodies,
        "mount": mounts,
        "point": [{"name": "p0", "body": "b0", "at": rng.uniform(-2, 2, 3).tolist()}],
    }


@pytest.fixture(scope="session")
def presets():
    return {name: vehjax.load_model(name) for name in vehjax.preset_names()}


@pytest.fixture(scope="session")
def linear_truck48(tmp_path_factory) -> str:
    """A model file of truck48 without bump stops (``vehjax.without_bump_stops``), for CabRide
    configs (their ``model`` is a preset name or a path): the linear truck, whether or not the
    preset has stops."""
    path = tmp_path_factory.mktemp("truck") / "truck48_no_stops.toml"
    path.write_text(vehjax.dumps_model(vehjax.without_bump_stops(vehjax.load_model("truck48")).document))
    return str(path)


def seat_weighted_rms(model, roads, dt: float, skip: int = 1000) -> float:
    """The time-domain oracle of a PSD's figure: the driver seat's Wk r.m.s. over the road
    channels ``roads`` (n_roads, n_steps + 1, n_road), the passive model simulated without damper
    lag, the mean square over the roads after the first ``skip`` samples (the fade-in)."""
    import jax.numpy as jnp

    from vehjax import comfort
    from vehjax.simulate import SimConfig, simulate

    filt = comfort.design_discrete("Wk", dt)
    mean_squares = []
    for u in roads:
        names, out = simulate(model, u, config=SimConfig(dt=dt, damper_lag=0.0))
        with jax.enable_x64(True):
            aw = np.asarray(comfort.filter_signal(filt, jnp.asarray(out[:, names.index("driver_seat.az")])))
        mean_squares.append(np.mean(aw[skip:] ** 2))
    return float(np.sqrt(np.mean(mean_squares)))


def step_loop(spec, params, act, roads):
    """An oracle for the one rollout (``envs.core.rollout``): the episodes of ``roads``
    (``train.common.Roads``) stepped in a Python loop over the jitted, vmapped ``core.step``, the
    actions from ``act(obs) -> actions`` (batched NumPy; ``act.reset(n)`` first where it has a
    state): per-step weighted seat accelerations, strokes, rewards, vertical seat accelerations and
    the actions as applied, (roads, steps, ...)."""
    import jax.numpy as jnp

    from envs import core

    reset = jax.jit(jax.vmap(lambda k, g, s: core.reset(spec, params, k, g, s)))
    step = jax.jit(jax.vmap(lambda st, a: core.step(spec, params, st, a)))
    obs, state = reset(roads.keys, roads.gd0, roads.speed)
    if hasattr(act, "reset"):
        act.reset(len(roads.keys))
    seat = jax.jit(jax.vmap(lambda st: params.seat_rows[2] @ st.sim.qdd))
    out = {"aw": [], "stroke": [], "reward": [], "az": [], "action": []}
    for _ in range(spec.config.n_steps):
        obs, state, r, _, info = step(state, jnp.asarray(np.asarray(act(np.asarray(obs)), np.float32)))
        out["aw"].append(np.asarray(info.weighted_acceleration))
        out["stroke"].append(np.asarray(info.strokes))
        out["reward"].append(np.asarray(r))
        out["az"].append(np.asarray(seat(state)))
        out["action"].append(np.asarray(state.last_action))
    return {k: np.stack(v, axis=1) for k, v in out.items()}
