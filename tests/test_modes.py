"""Modal analysis: normalisation, rigid modes, damped poles vs analytic cases, preset frequencies."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import body, model_from, mount

import vehjax
from vehjax.assembly import as_jax, assemble
from vehjax.modes import canonical_basis, natural_frequencies


@pytest.fixture(scope="module")
def truck(presets):
    return vehjax.modes(presets["truck48"])


def test_mass_normalised_and_energy_shares(presets, truck):
    M, C, K = assemble(presets["truck48"])
    Phi = truck.mode_shapes
    np.testing.assert_allclose(Phi.T @ M @ Phi, np.eye(48), atol=1e-9)
    w2 = (2 * np.pi * truck.natural_frequency_hz) ** 2
    np.testing.assert_allclose(Phi.T @ K @ Phi, np.diag(w2), atol=1e-6 * w2.max())
    np.testing.assert_allclose(truck.energy.sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(truck.body_energy.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(np.diff(truck.natural_frequency_hz) >= 0)


def test_truck48_zero_modes_are_exactly_wheel_spin_and_rolling_forward(presets, truck):
    """Five zero modes, spanning the four wheel spins and the whole truck translating along x."""
    assert truck.rigid.sum() == 5 and np.all(truck.rigid[:5])
    assert np.all(truck.natural_frequency_hz[5:] > 0.5)
    dofs = presets["truck48"].dofs
    basis = np.zeros((48, 5))
    for j, w in enumerate(["FL", "FR", "RL", "RR"]):
        basis[dofs.index(f"wheel_{w}.pitch"), j] = 1.0
    basis[0::6, 4] = 1.0  # every body's x
    Q, _ = np.linalg.qr(basis)
    rigid = truck.mode_shapes[:, :5] / np.linalg.norm(truck.mode_shapes[:, :5], axis=0)
    np.testing.assert_allclose(np.linalg.norm(Q.T @ rigid, axis=0), 1.0, atol=1e-6)
    assert np.all(np.isfinite(truck.damping_ratio)) and np.all(truck.damping_ratio[:5] == 0)


def test_a_degenerate_space_gets_one_basis_whatever_the_solver_returned(presets, truck):
    """The five zero modes come out the same from any basis of their space (the eigensolver's is
    arbitrary): a random rotation of it gives the same shapes, still eigenvectors, mass-normalised;
    each wheel spin its own mode, the translation first (its pivot the first DOF, cab.x)."""
    M, _, K = assemble(presets["truck48"])
    w2 = (2 * np.pi * truck.natural_frequency_hz) ** 2
    Q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(5, 5)))
    rotated = truck.mode_shapes.copy()
    rotated[:, :5] = rotated[:, :5] @ Q
    again = canonical_basis(M, rotated, w2)
    np.testing.assert_allclose(again, truck.mode_shapes, atol=1e-9)
    np.testing.assert_allclose(again.T @ M @ again, np.eye(48), atol=1e-9)
    np.testing.assert_allclose(K @ again[:, :5], 0.0, atol=1e-6)
    assert [truck.describe(n, 1).split(" % ")[1] for n in range(2, 6)] == [  # modes 2-5, numbered from 1
        f"wheel_{w}.pitch" for w in ("FL", "FR", "RL", "RR")
    ]
    assert truck.describe(2) == "100 % wheel_FL.pitch"  # shares under 0.5 % left out
    for bad in (0, 49):
        with pytest.raises(ValueError, match="numbered 1 to 48"):
            truck.describe(bad)


def dominant_frequency(result, dof):
    """Natural frequency of the mode where `dof` holds the largest kinetic-energy share."""
    i = result.dofs.index(dof)
    return result.natural_frequency_hz[int(np.argmax(result.energy[:, i]))]


@pytest.mark.parametrize(
    "dof, lo, hi",
    [
        ("cab.z", 1, 3),
        ("cab.pitch", 1, 3),
        ("cab.roll", 1, 3),
        ("frame.z", 1.5, 3),
        ("frame.pitch", 1.5, 3),
        ("frame.roll", 1.5, 3),
        ("front_axle.z", 8, 15),
        ("rear_axle.z", 8, 15),
    ],
)
def test_truck48_frequencies_in_the_usual_ranges(truck, dof, lo, hi):
    assert lo <= dominant_frequency(truck, dof) <= hi


def test_wheel_hop_and_axle_roll_in_range(truck):
    """Every ride-band mode (< 50 Hz; above it the wheels vibrate on their bearings) whose energy is
    mostly axle bounce or axle roll is a wheel-hop mode at 8-15 Hz, and there are four of them."""
    hop = []
    for j in np.flatnonzero(truck.natural_frequency_hz < 50):
        share = sum(
            truck.energy[j, truck.dofs.index(f"{a}.{d}")] for a in ("front_axle", "rear_axle") for d in ("z", "roll")
        )
        if share > 0.3:
            hop.append(truck.natural_frequency_hz[j])
    assert len(hop) == 4 and all(8 <= f <= 15 for f in hop), hop


def one_body(k, c, m=100.0):
    """A point-supported body: translations are independent oscillators, rotations are free."""
    return {
        "body": [body("b", m, (0, 0, 0), np.diag([1, 1, 1]))],
        "mount": [mount("m", "b", "ground", (0, 0, 0), k, c)],
    }


def test_damped_poles_of_single_dof_oscillators():
    m = 100.0
    k = np.array([1e4, 4e4, 9e4])
    c = np.array([50.0, 3000.0, 8000.0])  # under-, under-, over-damped (zeta = 0.025, 0.375, 1.33)
    r = vehjax.modes(model_from(one_body(k, c, m)))
    assert r.rigid.sum() == 3
    wn = np.sqrt(k / m)
    zeta = c / (2 * np.sqrt(k * m))
    order = np.argsort(wn)
    np.testing.assert_allclose(r.natural_frequency_hz[3:], wn[order] / (2 * np.pi), rtol=1e-12)
    np.testing.assert_allclose(r.damping_ratio[3:], zeta[order], rtol=1e-9)
    fd = np.where(zeta < 1, wn * np.sqrt(np.abs(1 - zeta**2)), 0.0) / (2 * np.pi)
    np.testing.assert_allclose(r.damped_frequency_hz[3:], fd[order], rtol=1e-9, atol=1e-12)


def test_damper_only_and_free_motions_never_nan():
    r = vehjax.modes(model_from(one_body((0.0, 0.0, 1e4), (500.0, 0.0, 10.0))))
    for arr in (r.natural_frequency_hz, r.damped_frequency_hz, r.damping_ratio, r.energy, r.mode_shapes):
        assert np.all(np.isfinite(arr))
    assert r.rigid.sum() == 5 and np.isclose(r.natural_frequency_hz[5], np.sqrt(1e4 / 100) / (2 * np.pi))


def test_natural_frequencies_pure_function_grad_and_vmap(presets, x64):
    model = presets["cab6"]
    params = as_jax(model.params)

    def bounce(kz):
        p = jax.tree_util.tree_map(lambda x: x, params)
        p["mount"] = dict(p["mount"], stiffness=p["mount"]["stiffness"].at[:, 2].set(kz))
        return natural_frequencies(model.topology, p)

    f = jax.jit(bounce)
    kz = 33e3
    ref = vehjax.modes(model).natural_frequency_hz
    np.testing.assert_allclose(np.asarray(f(kz)), ref, rtol=1e-10)
    g = jax.jacfwd(f)(kz)
    h = 1.0
    np.testing.assert_allclose(
        np.asarray(g), (np.asarray(f(kz + h)) - np.asarray(f(kz - h))) / (2 * h), rtol=1e-5, atol=1e-12
    )
    batch = jax.vmap(f)(jnp.array([20e3, 33e3, 50e3]))
    np.testing.assert_allclose(np.asarray(batch[1]), ref, rtol=1e-10)
