"""Liu (SAE 2008-01-2751) reproduced where it is right, and shown wrong where it is wrong.

Every oracle here is written by hand from the paper's own equations (corrected as named in
docs/paper-notes.md), not from the library's code path. DOF order: [x, y, z, roll φ, pitch θ, yaw ψ].
"""

import numpy as np
import pytest
from conftest import body, model_from, mount

import vehjax
from vehjax.assembly import assemble

X, Y, Z, ROLL, PITCH, YAW = range(6)


def cab6_doc(a, b, c, d, k, cc, m=1200.0, J=(800.0, 1000.0, 900.0), h=0.0):
    """Paper Fig. 1: mounts 1 front-left (a, c), 2 front-right (a, -d), 3 rear-left (-b, c),
    4 rear-right (-b, -d), at height h relative to the CG (the paper: h = 0)."""
    at = [(a, c, h), (a, -d, h), (-b, c, h), (-b, -d, h)]
    return {
        "body": [body("cab", m, (0, 0, 0), np.diag(J))],
        "mount": [mount(f"m{i + 1}", "cab", "ground", at[i], k[i], cc[i]) for i in range(4)],
    }


def eq2_coefficients(a, b, c, d, k):
    """The coefficient matrix of eqs. 2-a…2-f (stiffness; the damping rows have the same form with
    c_i in place of k_i), derived by hand from Newton's law (eq. 1) with each mount's own arm:
    mount 1 (a, c), 2 (a, −d), 3 (−b, c), 4 (−b, −d). k[i] = (k_ix, k_iy, k_iz).
    With c = d these are the paper's printed eqs. 2 after the corrections in docs/paper-notes.md."""
    kx, ky, kz = np.asarray(k).T
    K = np.zeros((6, 6))
    # 2-a  m ẍ + Σk_x x + (−c k1x + d k2x − c k3x + d k4x) ψ = 0
    K[X, X] = kx.sum()
    K[X, YAW] = -c * kx[0] + d * kx[1] - c * kx[2] + d * kx[3]
    # 2-b  m ÿ + Σk_y y + (a k1y + a k2y − b k3y − b k4y) ψ = 0     (paper: −y Σk_y and c(...)ψ: wrong)
    K[Y, Y] = ky.sum()
    K[Y, YAW] = a * (ky[0] + ky[1]) - b * (ky[2] + ky[3])
    # 2-c  m z̈ + Σk_z z + (−a k1z − a k2z + b k3z + b k4z) θ + (c k1z − d k2z + c k3z − d k4z) φ = 0
    K[Z, Z] = kz.sum()
    K[Z, PITCH] = -a * (kz[0] + kz[1]) + b * (kz[2] + kz[3])
    K[Z, ROLL] = c * (kz[0] + kz[2]) - d * (kz[1] + kz[3])
    # 2-d  I_xx φ̈ + (c k1z − d k2z + c k3z − d k4z) z + (−ac k1z + ad k2z + bc k3z − bd k4z) θ
    #                + (c² k1z + d² k2z + c² k3z + d² k4z) φ = 0
    K[ROLL, Z] = K[Z, ROLL]
    K[ROLL, PITCH] = -a * c * kz[0] + a * d * kz[1] + b * c * kz[2] - b * d * kz[3]
    K[ROLL, ROLL] = c**2 * (kz[0] + kz[2]) + d**2 * (kz[1] + kz[3])
    # 2-e  I_yy θ̈ + (−a k1z − a k2z + b k3z + b k4z) z + (a² k1z + a² k2z + b² k3z + b² k4z) θ + (…) φ = 0
    K[PITCH, Z] = K[Z, PITCH]
    K[PITCH, PITCH] = a**2 * (kz[0] + kz[1]) + b**2 * (kz[2] + kz[3])
    K[PITCH, ROLL] = K[ROLL, PITCH]
    # 2-f  I_zz ψ̈ + (a k1y + a k2y − b k3y − b k4y) y + (−c k1x + d k2x − c k3x + d k4x) x
    #                + (a²(k1y + k2y) + b²(k3y + k4y) + c²(k1x + k3x) + d²(k2x + k4x)) ψ = 0
    K[YAW, Y] = K[Y, YAW]
    K[YAW, X] = K[X, YAW]
    K[YAW, YAW] = a**2 * (ky[0] + ky[1]) + b**2 * (ky[2] + ky[3]) + c**2 * (kx[0] + kx[2]) + d**2 * (kx[1] + kx[3])
    return K


@pytest.mark.parametrize("seed", range(5))
def test_eq2_reproduced_for_random_geometry_stiffness_and_damping(seed):
    rng = np.random.default_rng(seed)
    a, b, c, d = rng.uniform(0.3, 1.5, 4)
    k = rng.uniform(1e3, 1e5, (4, 3))
    cc = rng.uniform(10, 5e3, (4, 3))
    m, J = 1300.0, (850.0, 1050.0, 990.0)
    M, C, K = assemble(model_from(cab6_doc(a, b, c, d, k, cc, m, J)))
    np.testing.assert_allclose(K, eq2_coefficients(a, b, c, d, k), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(C, eq2_coefficients(a, b, c, d, cc), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(M, np.diag([m, m, m, *J]), rtol=0, atol=0)


def test_eq2_printed_typos_are_wrong_unless_c_equals_d():
    """The printed 2-a uses c for the right-side mounts' arm; it agrees only when c = d."""
    a, b, c, d = 0.9, 0.6, 0.8, 0.5
    k = np.full((4, 3), 1e4)
    k[1] *= 2  # unequal mounts so the coefficient does not vanish by symmetry
    K = assemble(model_from(cab6_doc(a, b, c, d, k, k)))[2]
    printed = c * (-k[0, 0] - k[2, 0] + k[1, 0] + k[3, 0])  # eq. 2-a as printed
    assert not np.isclose(K[X, YAW], printed)
    K_sym = assemble(model_from(cab6_doc(a, b, c, c, k, k)))[2]
    assert np.isclose(K_sym[X, YAW], printed)
    # eq. 2-b as printed: "- y Σk_y - ψ c (k1y + k2y - k3y - k4y)": the sign of Σk_y is impossible
    # (a negative translational stiffness) and the arm of the yaw coupling is a/b, not c.
    assert K[Y, Y] > 0
    assert not np.isclose(K[Y, YAW], -c * (k[0, 1] + k[1, 1] - k[2, 1] - k[3, 1]))


def general_6dof_block(x, y, z, k, paper_L=False, paper_order=False):
    """Eq. 8 K_i = [[K', K'L], [LᵀK', LᵀK'L]] with the corrected moment-arm matrix
    L = −[r]× (z arm kept); ``paper_L`` uses eq. 6 as printed, ``paper_order`` the printed K'LᵀL."""
    Kp = np.diag(k)
    if paper_L:
        L = np.array([[0, 0, -y], [0, 0, x], [-x, y, 0]])
    else:
        L = np.array([[0, z, -y], [-z, 0, x], [y, -x, 0]])
    lower_right = Kp @ L.T @ L if paper_order else L.T @ Kp @ L
    return np.block([[Kp, Kp @ L], [L.T @ Kp, lower_right]])


def single_mount_K(x, y, z, k):
    doc = {"body": [body("b", 10, (0, 0, 0), np.diag([1, 1, 1]))], "mount": [mount("m", "b", "ground", (x, y, z), k)]}
    return assemble(model_from(doc))[2]


@pytest.mark.parametrize("seed", range(3))
def test_eq3_eq8_with_corrected_moment_arm_matrix(seed):
    rng = np.random.default_rng(seed)
    x, y, z = rng.uniform(-1.5, 1.5, 3)
    k = rng.uniform(1e3, 1e5, 3)
    # in the CG plane (the paper's case) and with a z arm (the general case)
    for zz in (0.0, z):
        np.testing.assert_allclose(single_mount_K(x, y, zz, k), general_6dof_block(x, y, zz, k), rtol=1e-12, atol=1e-9)
    # eq. 3 as printed, for z = 0: entries (z, roll) = -k_z x and (z, pitch) = +k_z y are swapped
    K = single_mount_K(x, y, 0.0, k)
    assert np.isclose(K[Z, ROLL], k[2] * y) and np.isclose(K[Z, PITCH], -k[2] * x)
    # eq. 6's L (z dropped, third row [-x, y, 0]) and eq. 8's product order K'LᵀL are wrong
    assert not np.allclose(K, general_6dof_block(x, y, 0.0, k, paper_L=True))
    assert not np.allclose(K, general_6dof_block(x, y, 0.0, k, paper_order=True))
    # the z arm matters: the paper's L (any row order) drops the x–pitch and y–roll coupling
    Kz = single_mount_K(x, y, z, k)
    assert np.isclose(Kz[X, PITCH], k[0] * z) and np.isclose(Kz[Y, ROLL], -k[1] * z)


def two_body_doc(rc, rf, kc, kf, cgc=(0.3, 0.0, 2.0), cgf=(-2.0, 0.0, 1.2)):
    """Frame (body 1) on four ground mounts, cab (body 2) on the frame through mounts at rc[i]."""
    return {
        "body": [
            body("frame", 8000, cgf, np.diag([5000, 30000, 32000])),
            body("cab", 1200, cgc, np.diag([800, 1000, 900])),
        ],
        "mount": [mount(f"cab{i}", "cab", "frame", rc[i], kc) for i in range(len(rc))]
        + [mount(f"frame{i}", "frame", "ground", rf[i], kf) for i in range(len(rf))],
    }


def test_eq19_coupled_blocks_have_the_sign_of_newtons_third_law():
    """Eq. 19 corrected: K^12_i = −[[K', K'L^c], [L^fᵀK', L^fᵀK'L^c]] (rows frame, columns cab), where
    L^f, L^c are the corrected moment-arm matrices of the mount's end on each body."""
    rng = np.random.default_rng(7)
    cgc, cgf = np.array([0.3, 0.1, 2.0]), np.array([-2.0, -0.05, 1.2])
    p = rng.uniform(-1, 1, 3) + np.array([0.5, 0, 1.3])
    kc = rng.uniform(1e4, 1e5, 3)
    rf_ground = [(0, 0.5, 0.7), (0, -0.5, 0.7), (-4, 0.5, 0.7), (-4, -0.5, 0.7)]
    K = assemble(model_from(two_body_doc([p], rf_ground, kc, (1e6, 1e6, 1e6), tuple(cgc), tuple(cgf))))[2]

    def L(r):
        return np.array([[0, r[2], -r[1]], [-r[2], 0, r[0]], [r[1], -r[0], 0]])

    Lf, Lc, Kp = L(p - cgf), L(p - cgc), np.diag(kc)
    K12 = -np.block([[Kp, Kp @ Lc], [Lf.T @ Kp, Lf.T @ Kp @ Lc]])
    np.testing.assert_allclose(K[:6, 6:], K12, rtol=1e-12, atol=1e-8)
    np.testing.assert_allclose(K[6:, :6], K12.T, rtol=1e-12, atol=1e-8)  # K^21 = (K^12)ᵀ, as the paper says
    # Newton's third law: moving both bodies together by the same translation loads no coupled mount,
    # so the coupled force on the cab vanishes. The paper's + sign would give 2 K' t instead.
    t = rng.normal(size=3)
    q = np.concatenate([t, np.zeros(3), t, np.zeros(3)])
    assert np.allclose((K @ q)[6:], 0, atol=1e-6 * np.abs(K).max())


def test_appendix_a3_cab_x_row():
    """Appendix A-3, cab in x: m_c ẍ_c + 4k_cx x_c − 4k_cx x_f + …: the coupling is negative
    (as Newton's third law says, and unlike the + sign of eqs. 15–22)."""
    kcx = 3.0e4
    rc = [(0.9, 0.55, 1.25), (0.9, -0.55, 1.25), (-0.6, 0.55, 1.25), (-0.6, -0.55, 1.25)]
    rf = [(0, 0.5, 0.7), (0, -0.5, 0.7), (-4, 0.5, 0.7), (-4, -0.5, 0.7)]
    K = assemble(model_from(two_body_doc(rc, rf, (kcx, 2e4, 3e4), (1e6, 1e6, 1e6))))[2]
    assert np.isclose(K[6 + X, 6 + X], 4 * kcx)
    assert np.isclose(K[6 + X, X], -4 * kcx)


def test_eq23_mass_matrix_with_products_of_inertia():
    """Eqs. 10, 23–25: block-diagonal M with the inertia tensor (tensor sign products) as written."""
    J = np.array([[900.0, -20.0, 35.0], [-20.0, 1100.0, 5.0], [35.0, 5.0, 950.0]])
    doc = {
        "body": [body("frame", 8000, (0, 0, 1), np.diag([5000, 30000, 32000])), body("cab", 1200, (0, 0, 2), J)],
        "mount": [
            mount("m", "cab", "frame", (0, 0, 1.5), (1, 1, 1)),
            mount("g", "frame", "ground", (0, 0, 0), (1, 1, 1)),
        ],
    }
    M = assemble(model_from(doc))[0]
    np.testing.assert_array_equal(M[9:, 9:], J)
    np.testing.assert_array_equal(M[6:9, 6:9], 1200 * np.eye(3))
    np.testing.assert_array_equal(M[:6, 6:], 0)


def test_cab6_preset_is_the_papers_figure_1():
    model = vehjax.load_model("cab6")
    at = model.params["mount"]["at"]
    a, b = at[0, 0], -at[2, 0]
    c, d = at[0, 1], -at[1, 1]
    k = model.params["mount"]["stiffness"]
    K = assemble(model)[2]
    np.testing.assert_allclose(K, eq2_coefficients(a, b, c, d, k), rtol=1e-12, atol=1e-9)
