"""A prescribed body (the frame under truck48's cab, driven by its measured accelerations) against
the full model it comes from: the frame's motion imposed on the cab–frame equations in absolute
coordinates (a partition of the full matrices, solved directly in the frequency domain and by
``solve_ivp`` in time), and the model file's and the record's one-line errors."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w
from scipy.integrate import solve_ivp

import vehjax
from vehjax import frf
from vehjax.assembly import as_jax, mount_jacobians, point_jacobians
from vehjax.cli import main
from vehjax.data import DataError, read_csv, write_csv
from vehjax.model import ModelError
from vehjax.prescribed import body_accelerations, motion_noise, read_motion, substructure
from vehjax.simulate import SimConfig, simulate

DOF = ("x", "y", "z", "roll", "pitch", "yaw")


def cab_on_frame(doc: dict, **frame) -> dict:
    """truck48's cab on its prescribed frame as a document (``substructure``'s), ``frame``'s
    fields changed."""
    out = copy.deepcopy(doc)
    out["body"][1].update(frame)
    return out


@pytest.fixture(scope="module")
def truck():
    return vehjax.load_model("truck48")


@pytest.fixture(scope="module")
def sub(truck):
    return substructure(truck, ["cab"], "frame")


@pytest.fixture(scope="module")
def partition(truck):
    """The full model's matrices and Jacobians, the cab's and the frame's DOFs."""
    M, C, K = vehjax.assemble(truck)
    with jax.enable_x64(True):
        P = np.asarray(point_jacobians(truck.topology, as_jax(truck.params)))
        B = np.asarray(mount_jacobians(truck.topology, as_jax(truck.params)))
    cab = [truck.dofs.index(f"cab.{s}") for s in DOF]
    frame = [truck.dofs.index(f"frame.{s}") for s in DOF]
    return M, C, K, P, B, cab, frame


def test_the_model_file_prescribes_the_frame(sub):
    topo = sub.topology
    assert topo.body_names == ("cab",) and topo.prescribed == "frame" and sub.dofs == tuple(f"cab.{s}" for s in DOF)
    assert topo.input_channels == tuple(f"frame.a{s}" for s in DOF)
    assert set(topo.mount_to) == {-1} and not topo.road_channels
    frame_points = [p for p, b in zip(topo.point_names, topo.point_body) if b < 0]
    assert frame_points == ["frame_at_FL", "frame_at_FR", "frame_at_RL", "frame_at_RR"]
    # the modes of the cab on a frame held still: the full model's cab rows and columns
    M, K = (np.asarray(a) for a in vehjax.assemble(sub)[::2])
    f_hz = np.sort(np.sqrt(np.linalg.eigvals(np.linalg.solve(M, K)).real)) / (2 * np.pi)
    assert np.allclose(vehjax.modes(sub).natural_frequency_hz, f_hz, rtol=1e-10)


def test_frf_is_the_full_models_with_the_frames_motion_imposed(sub, partition):
    M, C, K, P, B, cab, frame = partition
    names = sub.topology.point_names
    truck_points = vehjax.load_model("truck48").topology.point_names
    outputs = ["driver_seat.az", "driver_seat.ax", "cab_at_FL.ay", "frame_at_RR.az", "cab_FL.strokez", "cab.pitch"]
    f = np.array([0.6, 1.7, 3.1, 7.5, 20.0])
    H = frf.frf(sub, sub.topology.input_channels, outputs, f)
    for k, fk in enumerate(f):
        w = 2 * np.pi * fk
        Z = K - w**2 * M + 1j * w * C
        for j in range(6):
            qf = np.zeros(6, complex)
            qf[j] = -1 / w**2  # the frame's displacement for a unit acceleration
            qc = np.linalg.solve(Z[np.ix_(cab, cab)], -Z[np.ix_(cab, frame)] @ qf)
            q = np.zeros(M.shape[0], complex)
            q[cab], q[frame] = qc, qf
            acc = {p: -(w**2) * (P[truck_points.index(p)] @ q) for p in ("driver_seat", "cab_at_FL", "frame_at_RR")}
            # relative DOFs: the cab's motion less the rigid one that deforms none of its mounts
            mounts = B[:4].reshape(12, -1)
            rigid = np.linalg.lstsq(mounts[:, cab], -mounts[:, frame] @ qf, rcond=None)[0]
            pitch = qc[4] - rigid[4]
            expect = [
                acc["driver_seat"][2],
                acc["driver_seat"][0],
                acc["cab_at_FL"][1],
                acc["frame_at_RR"][2],
                (B[0] @ q)[2],
                pitch,
            ]
            assert np.allclose(H[k, :, j], expect, rtol=1e-9, atol=1e-12 * np.max(np.abs(expect))), (fk, j)
    assert "frame_at_FL.fz" not in frf.input_names(sub.topology) and names  # a force on the driven frame is no input


def frame_motion(t):
    """A smooth frame motion from rest: q(0) = q'(0) = 0, every DOF a beat of two sines."""
    amp = jnp.array([0.004, 0.003, 0.012, 0.004, 0.003, 0.002])
    w1 = 2 * jnp.pi * jnp.array([1.1, 0.9, 1.6, 2.3, 1.9, 2.9])
    w2 = 2 * jnp.pi * jnp.array([3.7, 5.3, 4.4, 6.1, 3.3, 4.9])
    return amp * (1 - jnp.cos(w1 * t)) * jnp.sin(w2 * t)


def test_time_response_matches_solve_ivp_on_the_full_equations(sub, truck, partition, tmp_path):
    """The cab of the full model with the frame's motion imposed (absolute coordinates, its
    displacement and velocity entering through the mounts) by solve_ivp, against the prescribed
    model driven by the frame's accelerations only, read by least squares from four
    accelerometers on the frame through ``vehjax simulate --input``."""
    M, C, K, P, B, cab, frame = partition
    with jax.enable_x64(True):
        q = jax.jit(jax.vmap(frame_motion))
        qd = jax.jit(jax.vmap(jax.jacfwd(frame_motion)))
        qdd = jax.jit(jax.vmap(jax.jacfwd(jax.jacfwd(frame_motion))))
        Mc, Cc, Kc = M[np.ix_(cab, cab)], C[np.ix_(cab, cab)], K[np.ix_(cab, cab)]
        Cf, Kf = C[np.ix_(cab, frame)], K[np.ix_(cab, frame)]

        def rhs(t, x):
            force = -(Cf @ np.asarray(qd(jnp.array([t]))[0]) + Kf @ np.asarray(q(jnp.array([t]))[0]))
            return np.concatenate([x[6:], np.linalg.solve(Mc, force - Cc @ x[6:] - Kc @ x[:6])])

        dt, n = 1e-3, 3000
        t = dt * np.arange(n + 1)
        sol = solve_ivp(rhs, (0, t[-1]), np.zeros(12), t_eval=t, rtol=1e-11, atol=1e-14, method="DOP853")
        x = sol.y.T
        a_frame = np.asarray(qdd(jnp.asarray(t)))
        qdd_cab = np.linalg.solve(
            Mc,
            (
                -(Cf @ np.asarray(qd(jnp.asarray(t))).T + Kf @ np.asarray(q(jnp.asarray(t))).T)
                - Cc @ x[:, 6:].T
                - Kc @ x[:, :6].T
            ),
        ).T
    truck_points = truck.topology.point_names
    full_q = np.zeros((len(t), M.shape[0]))
    full_q[:, cab] = x[:, :6]
    full_q[:, frame] = np.asarray(q(jnp.asarray(t)))
    full_qdd = np.zeros_like(full_q)
    full_qdd[:, cab], full_qdd[:, frame] = qdd_cab, a_frame
    columns, cols = ["t"], [t]
    for p in ("frame_at_FL", "frame_at_FR", "frame_at_RL", "frame_at_RR"):
        a = full_qdd @ P[truck_points.index(p)].T
        columns += [f"{p}.a{ax}" for ax in "xyz"]
        cols += list(a.T)
    write_csv(tmp_path / "record.csv", columns, np.column_stack(cols))
    t_read, a_read = read_motion(tmp_path / "record.csv", sub)
    assert np.allclose(a_read, a_frame, rtol=0, atol=1e-8 * np.abs(a_frame).max())  # the CSV's 10 digits
    names, y = simulate(sub, a_read, config=SimConfig(dt=dt))
    for channel, expect in [
        ("driver_seat.az", full_qdd @ P[truck_points.index("driver_seat")][2]),
        ("cab_at_RL.ay", full_qdd @ P[truck_points.index("cab_at_RL")][1]),
        ("frame_at_FR.az", full_qdd @ P[truck_points.index("frame_at_FR")][2]),
        ("cab_RR.strokez", full_q @ B[3][2]),
        ("cab_FL.strokex", full_q @ B[0][0]),
    ]:
        got = y[:, names.index(channel)]
        err = np.sqrt(np.mean((got - expect) ** 2)) / np.sqrt(np.mean(expect**2))
        assert err < 2e-4, (channel, err)  # the inputs' first-order hold at 1 kHz: O((w dt)^2)
    (tmp_path / "sub.toml").write_text(sub.text)
    out = tmp_path / "out.csv"
    assert (
        main(["simulate", str(tmp_path / "sub.toml"), "--input", str(tmp_path / "record.csv"), "--out", str(out)]) == 0
    )
    out_cols, out = read_csv(out)
    assert out_cols[1:7] == list(sub.topology.input_channels)
    assert np.allclose(
        out[:, out_cols.index("driver_seat.az")], y[:, names.index("driver_seat.az")], rtol=1e-8, atol=1e-9
    )


def test_model_file_errors_are_one_line(sub):
    doc = sub.document

    def fails(d, *words):
        with pytest.raises(ModelError) as e:
            vehjax.parse_model(tomli_w.dumps(d), source="m.toml")
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith("m.toml: ") and all(w in msg for w in words), msg

    d = cab_on_frame(doc)
    d["body"][0]["prescribed"] = "measured"
    fails(d, "body[1] 'frame'", "only one body can be prescribed", "body[0] 'cab'")
    fails(cab_on_frame(doc, prescribed="shaker"), "body[1] 'frame'", "field 'prescribed'", "'shaker'")
    d = cab_on_frame(doc)
    d["mount"][2]["to"] = "ground"
    fails(d, "mount[2] 'cab_RL'", "field 'to'", "no ground or road")
    d = cab_on_frame(doc)
    d["gravity"] = True
    fails(d, "top level", "field 'gravity'", "prescribed body")
    d = cab_on_frame(doc)
    d["body"] = [d["body"][1]]
    d["mount"], d["point"] = [], []
    fails(d, "body[0] 'frame'", "a body besides the prescribed one")


def record(sub, columns, values):
    return body_accelerations("rec.csv", sub, columns, np.asarray(values, float))


def test_motion_noise_is_the_scatter_of_the_estimated_motion(sub):
    """Accelerometers at the four cab-mount bases with white noise of one level: the covariance
    motion_noise reads from the record's redundancy is the scatter of body_accelerations'
    estimate about the true motion (the points' readings made here by the rigid-body rule
    a + α × (p − c), not by the library's kinematics). (Levels that differ between channels are
    not all seen by the redundancy: there the covariance is approximate, as its docstring says.)"""
    rng = np.random.default_rng(1)
    corners = [f"frame_at_{c}" for c in ("FL", "FR", "RL", "RR")]
    columns = [f"{p}.a{ax}" for p in corners for ax in "xyz"]
    at = np.asarray(sub.params["point"]["at"])[[sub.topology.point_names.index(p) for p in corners]]
    lever = at - np.asarray(sub.params["prescribed"]["cg"])
    n = 40_000
    a = rng.normal(size=(n, 6)) * [1.0, 1.0, 2.0, 0.5, 0.5, 0.3]
    clean = np.concatenate([a[:, :3] + np.cross(a[:, 3:], r) for r in lever], axis=1)
    estimate = body_accelerations("rec.csv", sub, columns, clean + rng.normal(size=clean.shape) * 0.05)
    scatter = np.cov((estimate - a).T)
    got = motion_noise("rec.csv", sub, columns, clean + rng.normal(size=clean.shape) * 0.05)
    np.testing.assert_allclose(got, scatter, atol=0.03 * np.abs(scatter).max())  # 40,000 samples: ~1 %
    # the six accelerations given as they are: nothing shows their noise
    assert motion_noise("rec.csv", sub, [f"frame.a{d}" for d in DOF], a) is None


def test_bad_motion_records_are_one_line_errors(sub, tmp_path, capsys):
    rng = np.random.default_rng(0)
    four = [f"frame_at_{c}.a{ax}" for c in ("FL", "FR", "RL", "RR") for ax in "xyz"]
    a = record(sub, four, rng.normal(size=(20, 12)))
    assert a.shape == (20, 6)

    def fails(columns, values, *words, path="rec.csv"):
        with pytest.raises(DataError) as e:
            body_accelerations(path, sub, columns, np.asarray(values, float))
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"{path}: ") and all(w in msg for w in words), msg

    fails(four[:-1], rng.normal(size=(20, 11)), "missing column 'frame_at_RR.az'", "all three axes")
    fails(four[:6], rng.normal(size=(20, 6)), "2 accelerometer point(s)", "non-collinear")
    bad = rng.normal(size=(20, 12))
    bad[7, 4] = np.nan
    fails(four, bad, "column 'frame_at_FR.ay'", "row 9", "not finite")  # a CSV names its line
    fails(["frame.az"], rng.normal(size=(20, 1)), "missing column 'frame.ax'")
    fails(["frame.ax", *four], rng.normal(size=(20, 13)), "column 'frame.ax'", "not both")
    fails(["cab_at_FL.az"], rng.normal(size=(20, 1)), "no motion of the prescribed body 'frame'", "frame_at_FL")
    # three points on one line (FL, RL and a third between them) leave the rotation about it
    doc = cab_on_frame(sub.document)
    doc["point"].append({"name": "frame_mid", "body": "frame", "at": [0.15, 0.8, 1.25]})
    line = vehjax.parse_model(tomli_w.dumps(doc), source="line.toml")
    cols = [f"{p}.a{ax}" for p in ("frame_at_FL", "frame_at_RL", "frame_mid") for ax in "xyz"]
    with pytest.raises(DataError, match=r"rec.csv: columns frame_at_FL.ax, .*frame_mid.az: the points lie on one line"):
        body_accelerations("rec.csv", line, cols, rng.normal(size=(20, 9)))
    # a non-uniform time step, through the reader of vehjax simulate --input
    t = 0.01 * np.arange(20)
    t[9] += 0.004
    write_csv(tmp_path / "r.csv", ["t", *four], np.column_stack([t, rng.normal(size=(20, 12))]))
    with pytest.raises(DataError, match=r"r.csv: column 't', row 11: non-uniform time step"):
        read_motion(tmp_path / "r.csv", sub)
    # and the commands: exit status 2, one line naming the column
    (tmp_path / "sub.toml").write_text(sub.text)
    cab = [f"cab_at_FL.a{ax}" for ax in "xyz"]
    write_csv(
        tmp_path / "m.csv", ["t", *four[:-1], *cab], np.column_stack([0.01 * np.arange(20), rng.normal(size=(20, 14))])
    )
    for cmd in (
        ["fit", str(tmp_path / "sub.toml"), str(tmp_path / "m.csv"), "--free", "cab_FL.stiffness.z"],
        ["simulate", str(tmp_path / "sub.toml"), "--input", str(tmp_path / "m.csv")],
    ):
        assert main(cmd) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "m.csv: header: missing column 'frame_at_RR.az'" in err[0], err
