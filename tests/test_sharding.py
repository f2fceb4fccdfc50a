"""Scale-out: the sharded batch equals the unsharded one, on 2 CPU devices and on 2 processes.

JAX in the pytest process is already initialised with one CPU device, so the multi-device cases
run in subprocesses with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (or
``jax.distributed`` over two processes) set before JAX starts.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import model_from
from test_sysid import mini_doc

from vehjax import road, sharding

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
COMMON = f"TESTS_DIR = {TESTS_DIR!r}\n" + textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    import vehjax
    from vehjax import control, road, sharding
    from vehjax.simulate import SimConfig, discretize, linear_system, rollout

    # the sharding is the subject: a 12-DOF cab on a frame on four road-driven tyres with four
    # semi-active cab mounts (tests/test_sysid.py's mini model) compiles in a fraction of truck48's
    # time (truck48 and its stops batched: tests/test_bumpstop_sim.py, tests/test_fleet.py)
    sys.path.insert(0, TESTS_DIR)
    from conftest import model_from
    from test_sysid import mini_doc
    model = model_from(mini_doc(), name="mini.toml")
    topo = model.topology

    def variants(n):
        rng = np.random.default_rng(0)
        pb = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (n,) + a.shape).copy(), model.params)
        pb["mount"]["stiffness"] = pb["mount"]["stiffness"] * rng.uniform(0.8, 1.2, pb["mount"]["stiffness"].shape)
        pb["mount"]["damping"] = pb["mount"]["damping"] * rng.uniform(0.8, 1.2, pb["mount"]["damping"].shape)
        return pb

    def roads(n, steps=150):
        x, y = model.road_channel_positions()
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        return np.asarray(road.iso8608_channels_batch(keys, "C", 16.0, 0.01, steps, x, y))

    def rel(a, b):
        a, b = np.asarray(a), np.asarray(b)
        return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))
    """
)

TWO_DEVICES = COMMON + textwrap.dedent(
    """
    out = {"devices": len(jax.devices())}
    one = sharding.default_mesh(jax.devices()[:1])
    cfg = SimConfig(dt=0.01)
    with jax.enable_x64(True):
        for n in (3, 4):  # 3: padded to 4; 4: no padding, the result stays split
            pb, rd = variants(n), roads(n)
            sharded = sharding.simulate_batch(topo, pb, rd, config=cfg)
            single = sharding.simulate_batch(topo, pb, rd, config=cfg, mesh=one)
            idx = [s.mount for s in topo.semi_active], [s.axis for s in topo.semi_active]
            cp = {"c": jnp.asarray(pb["mount"]["damping"][:, idx[0], idx[1]])}

            def run(p, r, c):
                s = linear_system(topo, p)
                return rollout(s, discretize(s, cfg.dt), cfg, r, control.passive(), c)

            plain = jax.jit(jax.vmap(run))(jax.tree_util.tree_map(jnp.asarray, pb), jnp.asarray(rd), cp)
            out[f"sim{n}"] = {
                "shape": list(sharded.x.shape),
                "dtype": str(sharded.x.dtype),
                "vs_one_device": max(rel(a, b) for a, b in zip(sharded, single)),
                "vs_plain": max(rel(a, b) for a, b in zip(sharded, plain)),
                "devices_used": len(sharded.x.sharding.device_set),
                "split": str(sharded.x.sharding.spec) if hasattr(sharded.x.sharding, "spec") else "",
            }
        # one vehicle over many roads (one discretisation, replicated), a state-feedback controller
        rd = roads(5)
        sky, gains = control.skyhook(), {"c_sky": jnp.full(4, 3000.0)}
        sh = sharding.simulate_batch(topo, model.params, rd, sky, gains, config=cfg)
        un = sharding.simulate_batch(topo, model.params, rd, sky, gains, config=cfg, mesh=one)
        out["shared_params"] = max(rel(a, b) for a, b in zip(sh, un))
        # batched controller gains
        g = {"c_sky": jnp.asarray(np.linspace(1000, 8000, 5)[:, None] * np.ones(4))}
        sh = sharding.simulate_batch(topo, model.params, rd, sky, g, config=cfg, ctrl_batched=True)
        un = sharding.simulate_batch(topo, model.params, rd, sky, g, config=cfg, ctrl_batched=True, mesh=one)
        out["batched_gains"] = max(rel(a, b) for a, b in zip(sh, un))
        # the generic helpers: sharded_vmap with a shared argument, and shard_batch + jit (the fit's pattern)
        rng = np.random.default_rng(1)
        A, b = rng.normal(size=(7, 5, 5)), rng.normal(size=5)
        f = lambda A, b: jnp.tanh(A @ b).sum() + jnp.linalg.norm(A)  # noqa: E731
        out["sharded_vmap"] = rel(
            sharding.sharded_vmap(f, in_axes=(0, None))(A, b), jax.vmap(f, in_axes=(0, None))(A, b)
        )
        tree = {"A": A, "z": rng.normal(size=(7, 5))}
        step = jax.jit(jax.vmap(lambda t: {"A": t["A"] * 2, "z": t["A"] @ t["z"]}))
        placed, n = sharding.shard_batch(tree)
        res = step(placed)
        out["fit_pattern_devices"] = len(res["z"].sharding.device_set)
        out["fit_pattern"] = max(
            rel(a, b)
            for a, b in zip(jax.tree_util.tree_leaves(sharding.gather(res, n)), jax.tree_util.tree_leaves(step(tree)))
        )
        # fit_batch: a fleet of 3 records (padded to 4) split over the devices, against one device
        from test_sysid import FACTORS, FREE, guesses, make_time_data
        from vehjax import sysid
        records = [make_time_data(model, s, duration=3.0) for s in (7, 8, 9)]
        start, _ = guesses(model, sysid.select(model, FREE), FACTORS)
        fs = sysid.fit_batch(start, records, FREE)
        fu = sysid.fit_batch(start, records, FREE, mesh=one)
        out["fit"] = max(max(rel(a.value, b.value), rel(a.stderr, b.stderr)) for a, b in zip(fs, fu))
        out["fit_iterations"] = [[a.iterations for a in fs], [b.iterations for b in fu]]
    print("RESULT " + json.dumps(out))
    """
)

PROCESS = COMMON.replace(
    "import json, sys\n",
    "import json, sys\nimport jax\njax.config.update('jax_cpu_collectives_implementation', 'gloo')\n"
    "jax.distributed.initialize(coordinator_address=sys.argv[2], num_processes=2, process_id=int(sys.argv[1]), "
    "local_device_ids=[0])\n",
    1,
) + textwrap.dedent(
    """
    with jax.enable_x64(True):
        traj = sharding.simulate_batch(topo, variants(3), roads(3), config=SimConfig(dt=0.01))
        x = sharding.gather(traj.x)
    print("RESULT " + json.dumps({"devices": len(jax.devices()), "local": len(jax.local_devices()),
                                  "addressable": traj.x.is_fully_addressable, "x": x[:, ::10].tolist()}))
    """
)


def _env(**extra):
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


def _result(proc):
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_pad_batch_repeats_the_last_member():
    tree = {"a": np.arange(5.0), "b": jnp.arange(10.0).reshape(5, 2)}
    padded, n = sharding.pad_batch(tree, 4)
    assert n == 5 and padded["a"].shape == (8,) and padded["b"].shape == (8, 2)
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(np.asarray(padded["b"])[5:], np.tile([8.0, 9.0], (3, 1)))
    assert isinstance(padded["a"], np.ndarray) and isinstance(padded["b"], jax.Array)
    same, n = sharding.pad_batch(tree, 5)
    assert same is tree and n == 5


def test_batch_length_errors():
    with pytest.raises(ValueError, match="different leading lengths"):
        sharding.batch_length({"a": np.zeros(3), "b": np.zeros(4)})
    with pytest.raises(ValueError, match="scalar"):
        sharding.batch_length({"a": np.zeros(3), "b": 1.0})
    with pytest.raises(ValueError, match="0 or None"):
        sharding.sharded_vmap(lambda x: x, in_axes=(1,))(np.zeros((2, 2)))


def test_one_device_is_a_plain_vmap(x64):
    """In this process (one device) the sharded path is jit(vmap): no padding, same numbers."""
    assert len(jax.devices()) == 1
    tree = {"a": np.arange(3.0)}
    placed, n = sharding.shard_batch(tree)
    assert placed is tree and n == 3
    model = model_from(mini_doc(), name="mini.toml")  # as COMMON's
    x, y = model.road_channel_positions()
    rd = np.asarray(road.iso8608_channels_batch(jax.random.split(jax.random.PRNGKey(2), 3), "C", 16.0, 0.01, 50, x, y))
    traj = sharding.simulate_batch(model.topology, model.params, rd)
    assert traj.x.shape == (3, 51, 2 * model.topology.n_dof) and traj.x.dtype == jnp.float64
    with pytest.raises(ValueError, match="roads must have shape"):
        sharding.simulate_batch(model.topology, model.params, rd[0])


@pytest.mark.slow
def test_two_cpu_devices_equal_unsharded():
    proc = subprocess.run(
        [sys.executable, "-c", TWO_DEVICES],
        capture_output=True,
        text=True,
        timeout=900,
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
    )
    out = _result(proc)
    assert out["devices"] == 2
    for n in (3, 4):
        sim = out[f"sim{n}"]
        assert sim["shape"] == [n, 151, 24] and sim["dtype"] == "float64"
        assert sim["vs_one_device"] <= 1e-12 and sim["vs_plain"] <= 1e-12, sim
    assert out["sim4"]["devices_used"] == 2 and "batch" in out["sim4"]["split"]  # the result stays split
    assert out["shared_params"] <= 1e-12 and out["batched_gains"] <= 1e-12
    assert out["sharded_vmap"] <= 1e-12 and out["fit_pattern"] <= 1e-12
    assert out["fit_pattern_devices"] == 2
    assert out["fit"] <= 1e-12 and out["fit_iterations"][0] == out["fit_iterations"][1], out  # fit_batch(mesh=...)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_with_jax_distributed_equal_unsharded(x64, tmp_path):
    """Two hosts' worth of processes (``jax.distributed``, one CPU device each, gloo): each
    simulates its half of the batch; the gathered result equals one unsharded process."""
    address = f"127.0.0.1:{_free_port()}"
    logs = [(open(tmp_path / f"out{i}.txt", "w+"), open(tmp_path / f"err{i}.txt", "w+")) for i in range(2)]
    # output to files, not pipes: a process blocked on a full pipe would stall the other at shutdown
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", PROCESS, str(i), address], stdout=out, stderr=err, text=True, env=_env()
        )
        for i, (out, err) in enumerate(logs)
    ]
    results = []
    try:
        for p, (out, err) in zip(procs, logs):
            p.wait(timeout=900)
            out.seek(0), err.seek(0)
            results.append(_result(subprocess.CompletedProcess(p.args, p.returncode, out.read(), err.read())))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for out, err in logs:
            out.close(), err.close()
    namespace: dict = {}
    exec(COMMON, namespace)  # the same batch, here on one device
    ref = sharding.simulate_batch(namespace["topo"], namespace["variants"](3), namespace["roads"](3))
    for r in results:
        assert r["devices"] == 2 and r["local"] == 1 and not r["addressable"]
        np.testing.assert_allclose(np.array(r["x"]), np.asarray(ref.x)[:, ::10], rtol=1e-12, atol=1e-15)
