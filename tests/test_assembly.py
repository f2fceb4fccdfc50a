"""General assembly against independent oracles: point kinematics, energy, invariances, analytic cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import body, model_from, mount, random_model, random_rotation
from scipy.spatial.transform import Rotation

import vehjax
from vehjax.assembly import as_jax, assemble, batched_matrices, matrices, matrices_jit, road_input_matrices

STANDARD_GRAVITY = 9.80665


def body_index(doc):
    return {b["name"]: i for i, b in enumerate(doc["body"])}


def end_displacements(doc, q, exact):
    """Displacement (vehicle axes) of each mount's two ends for DOFs q, from rigid-body kinematics:
    exact rotation (scipy rotation vectors) or the linear u = t + θ × r."""
    idx = body_index(doc)
    qb = q.reshape(-1, 6)

    def disp(name, p):
        if name == "ground":
            return np.zeros(3)
        i = idx[name]
        r = np.asarray(p) - np.asarray(doc["body"][i]["cg"])
        t, th = qb[i, :3], qb[i, 3:]
        if exact:
            return t + Rotation.from_rotvec(th).apply(r) - r
        return t + np.cross(th, r)

    return [(disp(m["body"], m["at"]), disp(m["to"], m["at"])) for m in doc["mount"]]


def mount_energy(doc, q, field="stiffness", exact=False, preload=None):
    """Σ_i ½ Σ_axis w (elongation along the mount's local axis)², w = stiffness or damping."""
    total = 0.0
    for j, (m, (ua, ub)) in enumerate(zip(doc["mount"], end_displacements(doc, q, exact))):
        R = np.asarray(m.get("axes", np.eye(3)))
        e = R @ (ua - ub)
        if preload is not None:
            e = e + preload[j]
        total += 0.5 * np.sum(np.asarray(m[field]) * e**2)
    return total


@pytest.mark.parametrize("seed", range(4))
def test_energy_equals_sum_over_mounts(seed):
    rng = np.random.default_rng(seed)
    doc = random_model(rng, n_bodies=3, n_mounts=9)
    M, C, K = assemble(model_from(doc))
    n = K.shape[0]
    for _ in range(3):
        q = rng.normal(size=n)
        # linear point kinematics, written independently of the library: exact equality
        assert np.isclose(0.5 * q @ K @ q, mount_energy(doc, q), rtol=1e-11)
        assert np.isclose(0.5 * q @ C @ q, mount_energy(doc, q, "damping"), rtol=1e-11)
        # exact finite rotations: agreement to second order in the amplitude
        eps = 1e-6
        assert np.isclose(0.5 * eps**2 * q @ K @ q, mount_energy(doc, eps * q, exact=True), rtol=1e-5)


def test_kinetic_energy_from_point_masses():
    """½ q̇ᵀMq̇ equals the kinetic energy of a cloud of point masses with the body's mass, CG and
    inertia tensor (tensor sign products), moving rigidly."""
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(40, 3)) * [1.0, 0.6, 0.4]
    w = rng.uniform(1, 3, 40)
    cg = (w[:, None] * pts).sum(0) / w.sum()
    r = pts - cg
    J = np.einsum(
        "k,kij->ij", w, np.einsum("ki,ki->k", r, r)[:, None, None] * np.eye(3) - np.einsum("ki,kj->kij", r, r)
    )
    doc = {"body": [body("b", w.sum(), cg, J)], "mount": [mount("m", "b", "ground", cg, (1, 1, 1))]}
    M = assemble(model_from(doc))[0]
    for _ in range(3):
        v = rng.normal(size=6)
        point_v = v[:3] + np.cross(v[3:], r)
        assert np.isclose(0.5 * v @ M @ v, 0.5 * np.sum(w * np.sum(point_v**2, axis=1)), rtol=1e-12)


@pytest.mark.parametrize("name", ["cab6", "cabframe12", "truck48"])
def test_presets_symmetric_positive_semidefinite(presets, name):
    M, C, K = assemble(presets[name])
    for A in (M, C, K):
        np.testing.assert_allclose(A, A.T, rtol=0, atol=1e-12 * np.abs(A).max())
        assert np.linalg.eigvalsh(A).min() >= -1e-10 * np.abs(A).max()
    assert np.linalg.eigvalsh(M).min() > 0


def test_random_models_symmetric_psd():
    for seed in range(5):
        M, C, K = assemble(model_from(random_model(np.random.default_rng(100 + seed))))
        for A in (C, K):
            np.testing.assert_allclose(A, A.T, atol=1e-12 * np.abs(A).max())
            assert np.linalg.eigvalsh(A).min() >= -1e-10 * np.abs(A).max()


def free_free_doc(rng):
    bodies = [
        body("a", 500, (0, 0, 0), np.diag([100, 200, 250])),
        body("b", 300, (1.5, 0.2, 0.4), np.diag([50, 80, 90])),
    ]
    mounts = [
        mount(f"m{i}", "b", "a", rng.uniform(-1, 2, 3), rng.uniform(1e4, 1e5, 3), axes=random_rotation(rng).tolist())
        for i in range(3)
    ]
    return {"body": bodies, "mount": mounts}


def test_free_free_two_bodies_have_exactly_six_zero_modes():
    result = vehjax.modes(model_from(free_free_doc(np.random.default_rng(0))))
    assert result.rigid.sum() == 6
    assert np.all(result.rigid[:6]) and np.all(result.natural_frequency_hz[6:] > 0.1)
    assert np.all(np.isfinite(result.natural_frequency_hz)) and np.all(np.isfinite(result.damping_ratio))
    # the rigid modes are rigid-body motions: no mount elongates
    K = assemble(model_from(free_free_doc(np.random.default_rng(0))))[2]
    assert np.abs(K @ result.mode_shapes[:, :6]).max() < 1e-6 * np.abs(K).max()


def shifted(doc, shift):
    doc = {k: [dict(e) for e in v] for k, v in doc.items()}
    for entry in doc["body"]:
        entry["cg"] = (np.asarray(entry["cg"]) + shift).tolist()
    for entry in doc["mount"] + doc.get("point", []):
        entry["at"] = (np.asarray(entry["at"]) + shift).tolist()
    return doc


def rotated(doc, Q):
    doc = {k: [dict(e) for e in v] for k, v in doc.items()}
    for entry in doc["body"]:
        entry["cg"] = (Q @ entry["cg"]).tolist()
        J = np.asarray(entry["inertia"])
        J = np.diag(J) if J.ndim == 1 else J
        entry["inertia"] = (Q @ J @ Q.T).tolist()
    for entry in doc["mount"]:
        entry["at"] = (Q @ entry["at"]).tolist()
        entry["axes"] = (np.asarray(entry.get("axes", np.eye(3))) @ Q.T).tolist()
    for entry in doc.get("point", []):
        entry["at"] = (Q @ entry["at"]).tolist()
    return doc


def test_translation_invariance():
    doc = random_model(np.random.default_rng(11))
    ref = assemble(model_from(doc))
    for A, B in zip(ref, assemble(model_from(shifted(doc, np.array([3.0, -1.5, 0.7]))))):
        np.testing.assert_allclose(B, A, rtol=1e-10, atol=1e-9 * np.abs(A).max())


def test_rotation_transforms_consistently():
    """Rotating the whole model by Q maps every matrix to T A Tᵀ, T = blockdiag(Q, Q, …)."""
    rng = np.random.default_rng(12)
    doc = random_model(rng)
    Q = random_rotation(rng)
    ref = assemble(model_from(doc))
    T = np.kron(np.eye(len(doc["body"]) * 2), Q)
    for A, B in zip(ref, assemble(model_from(rotated(doc, Q)))):
        np.testing.assert_allclose(B, T @ A @ T.T, rtol=1e-9, atol=1e-9 * np.abs(A).max())


def symmetric_cab(h=0.0, a=0.9, b=0.6, c=0.75, d=0.65, k=(5e4, 3e4, 3.3e4)):
    at = [(a, c, h), (a, -d, h), (-b, c, h), (-b, -d, h)]
    return {
        "body": [body("cab", 1300, (0, 0, 0), np.diag([900, 1100, 950]))],
        "mount": [mount(f"m{i}", "cab", "ground", at[i], k, (1e3, 1e3, 2e3)) for i in range(4)],
    }


def test_decoupling_into_two_three_dof_sets_holds_in_the_cg_plane_and_breaks_with_z_arms():
    lateral, vertical = [0, 1, 5], [2, 3, 4]  # {x, y, yaw}, {z, roll, pitch}
    for A in assemble(model_from(symmetric_cab(h=0.0))):
        assert np.all(A[np.ix_(lateral, vertical)] == 0)
    M, C, K = assemble(model_from(symmetric_cab(h=-0.8)))
    kx, ky = 5e4, 3e4
    assert np.isclose(K[0, 4], 4 * kx * -0.8)  # x–pitch through the z arm
    assert np.isclose(K[1, 3], -4 * ky * -0.8)  # y–roll through the z arm
    assert np.isclose(C[0, 4], 4 * 1e3 * -0.8)


def test_analytic_frequencies_of_a_symmetric_cab():
    a = b = 0.8
    c = d = 0.7
    kx, ky, kz = 5e4, 3e4, 3.3e4
    m, (Ixx, Iyy, Izz) = 1300.0, (900.0, 1100.0, 950.0)
    result = vehjax.modes(model_from(symmetric_cab(0.0, a, b, c, d, (kx, ky, kz))))
    expected = np.sqrt(
        [
            4 * kx / m,
            4 * ky / m,
            4 * kz / m,
            4 * kz * c**2 / Ixx,
            4 * kz * a**2 / Iyy,
            (4 * ky * a**2 + 4 * kx * c**2) / Izz,
        ]
    ) / (2 * np.pi)
    np.testing.assert_allclose(result.natural_frequency_hz, np.sort(expected), rtol=1e-12)
    # a vertical-only damper set: bounce damping ratio c/(2 sqrt(k m)) for the decoupled bounce mode
    j = int(np.argmin(np.abs(result.natural_frequency_hz - np.sqrt(4 * kz / m) / (2 * np.pi))))
    assert np.isclose(result.damping_ratio[j], 4 * 2e3 / (2 * np.sqrt(4 * kz * m)), rtol=1e-9)


def test_gravity_reduces_roll_and_pitch_stiffness_by_mgh():
    m, h, k = 1300.0, 0.8, 1e5
    for sign in (+1, -1):  # springs below the CG (pendulum reduces) and above it (hanging: stiffens)
        doc = symmetric_cab(h=-sign * h, k=(k, k, k))
        K0 = assemble(model_from(doc))[2]
        doc["gravity"] = True
        Kg = assemble(model_from(doc))[2] - K0
        expected = np.zeros((6, 6))
        expected[3, 3] = expected[4, 4] = -sign * m * STANDARD_GRAVITY * h
        np.testing.assert_allclose(Kg, expected, atol=1e-8 * m * STANDARD_GRAVITY * h)


def test_gravity_stiffness_is_the_hessian_of_the_preloaded_energy():
    """With gravity on, K equals the finite-difference Hessian of the total potential of preloaded
    springs (static elongations e0 from K q0 = f_g) under exact finite rotations."""
    rng = np.random.default_rng(5)
    doc = random_model(rng, n_bodies=2, n_mounts=7, ground_mounts=4)
    doc["gravity"] = True
    model = model_from(doc)
    K_total = assemble(model)[2]
    doc_nog = dict(doc, gravity=False)
    K_el = assemble(model_from(doc_nog))[2]
    f_g = np.zeros(K_el.shape[0])
    f_g[2::6] = [-b["mass"] * STANDARD_GRAVITY for b in doc["body"]]
    q0 = np.linalg.solve(K_el, f_g)
    e0 = [
        np.asarray(m.get("axes", np.eye(3))) @ (ua - ub)
        for m, (ua, ub) in zip(doc["mount"], end_displacements(doc, q0, False))
    ]

    def V(q):  # gravity's own potential Σ m g z_cg is linear in q: no Hessian
        return mount_energy(doc, q, exact=True, preload=e0)

    n, step = K_el.shape[0], 1e-4
    H = np.zeros((n, n))
    E = np.eye(n) * step
    for i in range(n):
        for j in range(i, n):
            H[i, j] = H[j, i] = (V(E[i] + E[j]) - V(E[i] - E[j]) - V(-E[i] + E[j]) + V(-E[i] - E[j])) / (4 * step**2)
    scale = np.abs(K_total - K_el).max()
    assert scale > 1e-3 * np.abs(K_el).max()  # the preload term is not negligible in this model
    np.testing.assert_allclose(H, K_total, atol=1e-4 * scale + 1e-7 * np.abs(K_el).max())


def test_road_inputs_move_ground_ends(presets):
    """Lifting every road channel by u and the whole truck by u loads no mount: K q = K_r u."""
    model = presets["truck48"]
    M, C, K = assemble(model)
    with jax.enable_x64(True):
        Kr, Cr = (np.asarray(a) for a in road_input_matrices(model.topology, as_jax(model.params)))
    q = np.zeros(K.shape[0])
    q[2::6] = 0.01
    np.testing.assert_allclose(K @ q, Kr @ np.full(4, 0.01), atol=1e-9 * np.abs(K).max())
    np.testing.assert_allclose(C @ q, Cr @ np.full(4, 0.01), atol=1e-9 * np.abs(C).max())
    # one channel only pushes its own tyre's wheel: FL's force lands on wheel_FL.z
    dofs = model.dofs
    assert np.isclose(Kr[dofs.index("wheel_FL.z"), 0], 0.9e6)
    assert np.allclose(
        np.delete(Kr[:, 0], [dofs.index("wheel_FL.z"), dofs.index("wheel_FL.roll"), dofs.index("wheel_FL.pitch")]), 0
    )


def perturbed_params(params, rng, n, spread=0.2):
    """n parameter variants: every stiffness, damping and mass scaled by random factors."""

    def vary(x):
        return x[None] * rng.uniform(1 - spread, 1 + spread, (n,) + x.shape)

    return {
        "body": {
            "mass": vary(params["body"]["mass"]),
            "cg": np.broadcast_to(params["body"]["cg"], (n,) + params["body"]["cg"].shape).copy(),
            "inertia": np.broadcast_to(params["body"]["inertia"], (n,) + params["body"]["inertia"].shape).copy(),
        },
        "mount": {
            "at": np.broadcast_to(params["mount"]["at"], (n,) + params["mount"]["at"].shape).copy(),
            "axes": np.broadcast_to(params["mount"]["axes"], (n,) + params["mount"]["axes"].shape).copy(),
            "stiffness": vary(params["mount"]["stiffness"]),
            "damping": vary(params["mount"]["damping"]),
        },
        "point": {"at": np.broadcast_to(params["point"]["at"], (n,) + params["point"]["at"].shape).copy()},
        "semi_active": {k: np.broadcast_to(v, (n,) + v.shape).copy() for k, v in params["semi_active"].items()},
    }


def test_vmap_equals_loop(presets, x64):
    model = presets["truck48"]
    batch = perturbed_params(model.params, np.random.default_rng(0), 6)
    Mb, Cb, Kb = batched_matrices(model.topology, as_jax(batch))
    for i in range(6):
        one = jax.tree_util.tree_map(lambda x, i=i: jnp.asarray(x[i]), batch)
        for A, B in zip(matrices_jit(model.topology, one), (Mb[i], Cb[i], Kb[i])):
            np.testing.assert_allclose(np.asarray(B), np.asarray(A), rtol=1e-13, atol=1e-6)


def test_ten_thousand_variants_in_one_call(presets, x64):
    model = presets["cab6"]
    batch = perturbed_params(model.params, np.random.default_rng(1), 10_000)
    Mb, Cb, Kb = batched_matrices(model.topology, as_jax(batch))
    assert Kb.shape == (10_000, 6, 6) and Kb.dtype == jnp.float64
    k = batch["mount"]["stiffness"]
    np.testing.assert_allclose(np.asarray(Kb[:, 2, 2]), k[:, :, 2].sum(axis=1), rtol=1e-13)


def test_grad_equals_finite_differences(presets, x64):
    """d/dparams of a scalar of (M, C, K) — every leaf, positions and axes included — vs central FD."""
    model = presets["cabframe12"]
    rng = np.random.default_rng(2)
    W = [jnp.asarray(rng.normal(size=(12, 12))) for _ in range(3)]

    def loss(params):
        M, C, K = matrices(model.topology, params)
        return jnp.sum(W[0] * M) * 1e-3 + jnp.sum(W[1] * C) * 1e-3 + jnp.sum(W[2] * K) * 1e-5

    loss = jax.jit(loss)
    params = as_jax(model.params)
    grads = jax.grad(loss)(params)
    flat, tree = jax.tree_util.tree_flatten(params)
    gflat = jax.tree_util.tree_leaves(grads)
    for leaf_i, (leaf, g) in enumerate(zip(flat, gflat)):
        for idx in list(np.ndindex(leaf.shape))[:: max(1, leaf.size // 12)]:
            step = 1e-6 * max(1.0, abs(float(leaf[idx])))

            def at(delta):
                new = list(flat)
                new[leaf_i] = leaf.at[idx].add(delta)  # noqa: B023 (called only in this iteration)
                return loss(jax.tree_util.tree_unflatten(tree, new))

            fd = (at(step) - at(-step)) / (2 * step)
            assert np.isclose(float(g[idx]), float(fd), rtol=1e-6, atol=1e-6 * (1 + abs(float(fd))))


def test_library_import_leaves_jax_config_alone():
    assert not jax.config.jax_enable_x64
    assert jnp.zeros(1).dtype == jnp.float32
