r"""Modal analysis: undamped normal modes, damped poles, kinetic-energy distribution.

Of the linear, free-stroke system: a model's bump stops (:mod:`vehjax.bumpstop`) are non-linear
and act only in time-domain simulation.

Undamped modes solve the generalised symmetric eigenproblem :math:`K\phi = \omega^2 M\phi` through
the Cholesky factor :math:`M = LL^T` (:math:`L^{-1}KL^{-T}` is symmetric), so mode shapes are
mass-normalised, :math:`\Phi^T M \Phi = I`, :math:`\Phi^T K \Phi = \mathrm{diag}(\omega^2)`.

A mode is *rigid* (a zero-frequency mode: free motion that stores no energy) when
:math:`\omega^2 \le \epsilon_{rigid}\,\omega^2_{max}`; it is reported with frequency 0, never NaN.

Damped poles are the eigenvalues :math:`\lambda` of the first-order state matrix
:math:`A = \begin{bmatrix}0 & I\\ -M^{-1}K & -M^{-1}C\end{bmatrix}`. Each undamped mode is paired
with the two poles whose displacement shapes match it best (mass-weighted MAC, optimal assignment);
a conjugate pair gives damped frequency :math:`|\mathrm{Im}\,\lambda|/2\pi` and damping ratio
:math:`\zeta = -\mathrm{Re}\,\lambda/|\lambda|`; two real poles (overdamped) give
:math:`\omega_n = \sqrt{\lambda_1\lambda_2}`, :math:`\zeta = -(\lambda_1+\lambda_2)/2\omega_n`,
damped frequency 0. Rigid modes have damped frequency 0 and damping ratio 0.

Kinetic-energy share of DOF *i* in mode :math:`\phi`: :math:`\phi_i (M\phi)_i / \phi^T M \phi` (sums
to 1; summed over a body's six DOFs it is the body's share). This is what an NVH engineer reads
first: "mode 3 is 71 % cab pitch".
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from scipy.optimize import linear_sum_assignment

from .assembly import assemble, matrices
from .model import Model, Topology

RIGID_TOL = 1e-9  # relative to the largest eigenvalue omega^2


def normal_modes(M, K):
    """Pure JAX: ``(omega2, Phi)`` of ``K phi = omega2 M phi``, ascending, ``Phi.T @ M @ Phi = I``."""
    L = jnp.linalg.cholesky(M)
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(M.shape[0], dtype=M.dtype), lower=True)
    A = Linv @ K @ Linv.T
    omega2, V = jnp.linalg.eigh(0.5 * (A + A.T))
    return omega2, Linv.T @ V


def natural_frequencies(topology: Topology, params: dict):
    """Pure JAX: undamped natural frequencies (Hz), ascending, for one parameter pytree; rigid
    modes come out as 0. Differentiable where the frequencies are distinct."""
    M, _, K = matrices(topology, params)
    omega2, _ = normal_modes(M, K)
    omega2 = jnp.where(omega2 > RIGID_TOL * omega2[-1], omega2, 0.0)
    return jnp.sqrt(omega2) / (2 * jnp.pi)


_normal_modes_jit = jax.jit(normal_modes)


@dataclasses.dataclass(frozen=True)
class ModalResult:
    """Modes sorted by natural frequency, ascending. Arrays are float64 NumPy.

    natural_frequency_hz (n,), mode_shapes (n_dof, n) mass-normalised columns, rigid (n,) bool,
    damped_frequency_hz (n,), damping_ratio (n,), energy (n, n_dof) kinetic-energy share of each
    DOF per mode (rows sum to 1), dofs and body_names for labelling."""

    dofs: tuple[str, ...]
    body_names: tuple[str, ...]
    natural_frequency_hz: np.ndarray
    mode_shapes: np.ndarray
    rigid: np.ndarray
    damped_frequency_hz: np.ndarray
    damping_ratio: np.ndarray
    energy: np.ndarray

    @property
    def body_energy(self) -> np.ndarray:
        """(n, n_bodies) kinetic-energy share of each body per mode."""
        return self.energy.reshape(len(self.natural_frequency_hz), -1, 6).sum(axis=-1)

    def describe(self, mode: int, top: int = 2) -> str:
        """``"71 % cab.pitch, 20 % cab.x"``: the (at most ``top``) DOFs holding most kinetic energy in
        mode number ``mode``, those under 0.5 % left out after the first. Modes are numbered from 1,
        the lowest, as ``vehjax modes`` prints them (the arrays' row ``mode - 1``)."""
        if not 1 <= mode <= len(self.natural_frequency_hz):
            raise ValueError(f"mode {mode}: the modes are numbered 1 to {len(self.natural_frequency_hz)}")
        j = mode - 1
        order = np.argsort(-self.energy[j], kind="stable")[:top]
        order = [i for n, i in enumerate(order) if n == 0 or self.energy[j, i] >= 0.005]
        return ", ".join(f"{100 * self.energy[j, i]:.0f} % {self.dofs[i]}" for i in order)

    def to_dict(self) -> dict:
        """The JSON form of ``vehjax modes --json``."""
        return {
            "dofs": list(self.dofs),
            "mode": list(range(1, len(self.natural_frequency_hz) + 1)),  # the numbers describe() and the table use
            "natural_frequency_hz": self.natural_frequency_hz.tolist(),
            "mode_shapes": self.mode_shapes.tolist(),
            "damped_frequency_hz": self.damped_frequency_hz.tolist(),
            "damping_ratio": self.damping_ratio.tolist(),
            "energy": self.energy.tolist(),
        }


def modes(model: Model) -> ModalResult:
    """Modal analysis of a loaded model, in float64."""
    M, C, K = assemble(model)
    with jax.enable_x64(True):
        omega2, Phi = (np.asarray(a) for a in _normal_modes_jit(M, K))
    rigid = omega2 <= RIGID_TOL * max(omega2[-1], 0.0)
    omega2 = np.where(rigid, 0.0, omega2)
    Phi = canonical_basis(M, Phi, omega2)
    MPhi = M @ Phi
    energy = (Phi * MPhi).T  # (n, n_dof); columns of Phi are mass-normalised, so rows sum to 1
    fd, zeta = _damped(M, C, K, Phi, rigid)
    return ModalResult(
        dofs=model.dofs,
        body_names=model.topology.body_names,
        natural_frequency_hz=np.sqrt(omega2) / (2 * np.pi),
        mode_shapes=Phi,
        rigid=rigid,
        damped_frequency_hz=fd,
        damping_ratio=zeta,
        energy=energy,
    )


def canonical_basis(M, Phi, omega2, tol: float = RIGID_TOL):
    """``Phi`` with each cluster of equal eigenvalues (the rigid modes, or repeated frequencies:
    ``|omega2_i - omega2_j| <= tol * max(omega2)``) given one basis of its eigenspace, whatever
    basis the eigensolver returned. The DOFs the space moves most independently (column-pivoted
    QR of its rows, whose norms do not depend on the basis; of equal rows the first DOF) pick it:
    the basis is 1 at its own pivot DOF and 0 at the others', then mass-orthonormalised in the
    order of the pivot DOFs. Without it a degenerate space's shapes (which wheel spins in "rigid
    mode 2") differ between machines."""
    Phi = np.array(Phi, dtype=float)
    scale = tol * max(float(np.max(np.abs(omega2))), np.finfo(float).tiny)
    start = 0
    for end in range(1, len(omega2) + 1):
        if end < len(omega2) and omega2[end] - omega2[start] <= scale:
            continue
        if end - start > 1:
            R = Phi[:, start:end]
            ties = 1 + 1e-6 * np.arange(len(R), 0, -1) / len(R)  # equal rows (one translation): the first DOF
            _, _, pivots = scipy.linalg.qr((R * ties[:, None]).T, pivoting=True, mode="economic")
            pivots = np.sort(pivots[: end - start])
            B = R @ np.linalg.inv(R[pivots])  # 1 at its own pivot DOF, 0 at the others'
            for j in range(B.shape[1]):  # mass-orthonormal, in the pivots' order
                b = B[:, j] - Phi[:, start : start + j] @ (Phi[:, start : start + j].T @ (M @ B[:, j]))
                Phi[:, start + j] = b / np.sqrt(b @ M @ b)
        start = end
    return Phi


def _damped(M, C, K, Phi, rigid):
    """Damped frequency (Hz) and damping ratio for each undamped mode, paired by MAC."""
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ C]])
    lam, V = np.linalg.eig(A)
    shapes = V[:n]  # displacement part of each state eigenvector
    # MAC(mode j, pole k) = |phi_j^T M psi_k|^2 / (phi_j^T M phi_j * psi_k^H M psi_k); phi_j^T M phi_j = 1
    cross = np.abs(Phi.T @ M @ shapes) ** 2
    norm = np.real(np.einsum("ik,ij,jk->k", shapes.conj(), M, shapes))
    mac = cross / np.maximum(norm, np.finfo(float).tiny)
    # two slots per mode, one per pole: maximise the total MAC
    rows, cols = linear_sum_assignment(-np.repeat(mac, 2, axis=0))
    fd, zeta = np.zeros(n), np.zeros(n)
    for j in range(n):
        if rigid[j]:
            continue
        pair = lam[cols[rows // 2 == j]]
        complex_ = pair[np.abs(pair.imag) > 1e-9 * np.abs(pair)]
        if complex_.size:
            lj = complex_[0]
            fd[j] = abs(lj.imag) / (2 * np.pi)
            zeta[j] = -lj.real / abs(lj)
        else:
            l1, l2 = pair.real
            wn = np.sqrt(max(l1 * l2, 0.0))
            zeta[j] = -(l1 + l2) / (2 * wn) if wn > 0 else 0.0
    return fd, zeta
