r"""Assembly of the equations of motion  M q̈ + C q̇ + K q = K_r u + C_r u̇  for any bodies and mounts.

Kinematics. A point at lever arm :math:`r = p - c` from the CG :math:`c` of a body with DOFs
:math:`q_b = [t, \theta]` (CG translation, small rotation about vehicle axes) moves by

.. math::  u = t + \theta \times r = G(r)\,q_b, \qquad G(r) = [\,I_3 \;\; -[r]_\times\,],

with the full 3-D lever arm (the z arm included: :math:`u_x = x + r_z\theta - r_y\psi`, …).

Mounts. Mount *i* joins point :math:`p_i` of ``body`` to the coincident point of ``to`` (another
body or ground). Its elongation in its local axes (rows of :math:`R_i`) is

.. math::  e_i = R_i\,(u_{body} - u_{to}) = B_i\,q - R_i\hat z\,u_{r(i)},

where :math:`u_{r(i)}` is the vertical road displacement of the ground end (only for mounts with
``road``). The mount stores :math:`V_i = \tfrac12 e_i^T\,\mathrm{diag}(k_i)\,e_i` and dissipates with
:math:`\mathrm{diag}(c_i)` on :math:`\dot e_i`, so

.. math::  K = \sum_i B_i^T \mathrm{diag}(k_i) B_i, \quad C = \sum_i B_i^T \mathrm{diag}(c_i) B_i, \quad
           K_r = \sum_i B_i^T \mathrm{diag}(k_i) R_i \hat z\, s_i^T, \quad C_r = \dots

(:math:`s_i` selects the road channel). Off-diagonal body–body blocks come out as
:math:`-G_a^T R^T k R G_b` (Newton's third law), and K, C are symmetric positive semi-definite by
construction. With one body, lever arms in the CG plane and identity axes this reduces to the
paper's eqs. 3, 8–9 once their errors are corrected (see ``docs/paper-notes.md``).

Gravity (``gravity = true``). The static mount forces :math:`f_i` that carry the weight (from
:math:`K q_0 = f_g`, undeformed geometry) do work on the second-order motion of the attachment
point, :math:`\tfrac12\theta\times(\theta\times r)`, which adds to each body's rotational block

.. math::  K_g = \sum_{\text{ends}} (f\cdot r)\,I_3 - \tfrac12 (f r^T + r f^T),

with :math:`f` the static force the mount applies to that body and :math:`r` the end's lever arm.
For a body of weight mg on springs a height h below its CG this is the familiar −mgh on roll and
pitch. The preload is treated as a dead (direction-fixed) force; mount axes do not rotate.

All functions here are pure JAX over ``(topology, params)``: ``jit`` with the topology static,
``vmap`` over a batch of parameter pytrees, ``grad`` with respect to every parameter. They compute in
the dtype of ``params``: call them under ``jax.enable_x64(True)`` for float64 (``assemble`` does).

The kinematics and the M, C, K, K_r, C_r assembly are written once over an array namespace
(:func:`array_namespace`): given NumPy *object* arrays (e.g. of sympy symbols) the same code runs
in NumPy and returns the matrices as expressions (``vehjax.eom``). Constants enter as exact
integers there, so no float 1.0 leaks into an expression. Gravity stiffness needs a
pseudo-inverse and is numeric (JAX) only.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .model import Model, ModelError, Topology

STANDARD_GRAVITY = 9.80665  # m/s^2


def array_namespace(*arrays):
    """``numpy`` if any argument is a NumPy object array (symbolic entries), else ``jax.numpy``.
    Decided at trace time, so jitted code is unaffected."""
    symbolic = any(isinstance(a, np.ndarray) and a.dtype == object for a in arrays)
    return np if symbolic else jnp


def skew(r):
    """Cross-product matrix: ``skew(r) @ v == cross(r, v)``. Shape (..., 3) -> (..., 3, 3)."""
    xp = array_namespace(r)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    o = xp.zeros_like(x)
    return xp.stack([xp.stack([o, -z, y], -1), xp.stack([z, o, -x], -1), xp.stack([-y, x, o], -1)], -2)


def lever_jacobian(r):
    """``G(r) = [I, -skew(r)]``, shape (..., 3, 6): small displacement of a point at lever arm r."""
    xp = array_namespace(r)
    eye = xp.broadcast_to(xp.eye(3, dtype=r.dtype), r.shape[:-1] + (3, 3))
    return xp.concatenate([eye, -skew(r)], axis=-1)


def _one_hot(index: tuple[int, ...], n: int) -> np.ndarray:
    """Integer rows of the identity for each index; an all-zero row for -1 (ground)."""
    out = np.zeros((len(index), n), dtype=int)
    for row, i in enumerate(index):
        if i >= 0:
            out[row, i] = 1
    return out


def _scatter(topology: Topology, owner: tuple[int, ...], G):
    """Place per-body (k, 3, 6) Jacobians into the model's DOFs: (k, 3, n_dof)."""
    xp = array_namespace(G)
    oh = _one_hot(owner, topology.n_bodies).astype(G.dtype)
    return xp.einsum("kb,kij->kibj", oh, G).reshape(G.shape[0], 3, topology.n_dof)


def _block_diagonal(blocks):
    """(nb, 6, 6) per-body blocks -> the (6 nb, 6 nb) block-diagonal matrix."""
    xp = array_namespace(blocks)
    nb = blocks.shape[0]
    eye = xp.eye(nb, dtype=blocks.dtype)
    return xp.einsum("bij,bc->bicj", blocks, eye).reshape(6 * nb, 6 * nb)


def _mount_lever_arms(topology: Topology, params: dict):
    """``(r_body, r_to)``, each (n_mounts, 3): mount point minus the CG of its ``body`` / ``to`` body
    (for ground the ``to`` arm is arbitrary; every use zeroes it with a one-hot)."""
    cg, at = params["body"]["cg"], params["mount"]["at"]
    to = np.asarray(topology.mount_to)
    return at - cg[np.asarray(topology.mount_body, dtype=int)], at - cg[np.where(to >= 0, to, 0)]


def mount_end_jacobians(topology: Topology, params: dict):
    """``(J_body, J_to)``, each (n_mounts, 3, n_dof): displacement of each mount's ``body`` end and
    ``to`` end along the mount's local axes (``J_to`` rows are zero for ground)."""
    axes = params["mount"]["axes"]
    r_body, r_to = _mount_lever_arms(topology, params)
    J_body = _scatter(topology, topology.mount_body, lever_jacobian(r_body))
    J_to = _scatter(topology, topology.mount_to, lever_jacobian(r_to))
    xp = array_namespace(axes, J_body)
    return xp.einsum("mak,mkn->man", axes, J_body), xp.einsum("mak,mkn->man", axes, J_to)


def mount_jacobians(topology: Topology, params: dict):
    """``B`` of shape (n_mounts, 3, n_dof): local elongation of each mount, ``e_i = B[i] @ q``
    (``body`` end minus ``to`` end, along the mount's local axes)."""
    J_body, J_to = mount_end_jacobians(topology, params)
    return J_body - J_to


def road_lift(topology: Topology, params: dict):
    """``L`` of shape (n_mounts, 3, n_road): elongation per metre of road displacement,
    ``e_i = B[i] @ q + L[i] @ u`` (the ground end rises by u along vehicle z: ``-R_i ẑ``)."""
    axes = params["mount"]["axes"]
    xp = array_namespace(axes)
    select = xp.asarray(_one_hot(topology.mount_road, len(topology.road_channels)), dtype=axes.dtype)
    return -axes[:, :, 2][:, :, None] * select[:, None, :]


def point_jacobians(topology: Topology, params: dict):
    """``P`` of shape (n_points, 3, n_dof): displacement of each point in vehicle axes, ``P[j] @ q``."""
    r = params["point"]["at"] - params["body"]["cg"][np.asarray(topology.point_body, dtype=int)]
    return _scatter(topology, topology.point_body, lever_jacobian(r))


def mass_matrix(topology: Topology, params: dict):
    """Block-diagonal M: ``diag(m, m, m)`` and the inertia block J for each body."""
    body = params["body"]
    m, J = body["mass"], body["inertia"]
    xp = array_namespace(m)
    zero = xp.zeros((topology.n_bodies, 3, 3), dtype=m.dtype)
    translation = m[:, None, None] * xp.eye(3, dtype=m.dtype)
    rotation = xp.asarray(J, dtype=m.dtype)
    top, bottom = xp.concatenate([translation, zero], -1), xp.concatenate([zero, rotation], -1)
    return _block_diagonal(xp.concatenate([top, bottom], -2))


def _quadratic(B, w):
    """``sum_i B_i^T diag(w_i) B_i`` for B (m, 3, n) and w (m, 3)."""
    return array_namespace(B, w).einsum("man,ma,mak->nk", B, w, B)


def gravity_load(topology: Topology, params: dict):
    """Generalised gravity force (N), shape (n_dof,): ``-m g`` on each body's z DOF."""
    mass = params["body"]["mass"]
    return jnp.zeros(topology.n_dof, dtype=mass.dtype).at[2::6].set(-mass * STANDARD_GRAVITY)


def gravity_stiffness(topology: Topology, params: dict, B, K):
    """Preload (pendulum) stiffness of gravity, see the module docstring. ``K`` is the elastic
    stiffness (without gravity). Shape (n_dof, n_dof)."""
    mount = params["mount"]
    dtype = K.dtype
    nb = topology.n_bodies
    q0 = jnp.linalg.pinv(K, hermitian=True) @ gravity_load(topology, params)  # min-norm on zero modes
    e0 = B @ q0  # (m, 3) static elongations
    f_body = -jnp.einsum("mak,ma->mk", mount["axes"], mount["stiffness"] * e0)  # on the body end

    def block(f, r):
        fr = jnp.einsum("mk,mk->m", f, r)
        outer = jnp.einsum("mi,mj->mij", f, r)
        return fr[:, None, None] * jnp.eye(3, dtype=dtype) - 0.5 * (outer + jnp.swapaxes(outer, 1, 2))

    r_body, r_to = _mount_lever_arms(topology, params)
    per_body = jnp.einsum(
        "mb,mij->bij", _one_hot(topology.mount_body, nb).astype(dtype), block(f_body, r_body)
    ) + jnp.einsum("mb,mij->bij", _one_hot(topology.mount_to, nb).astype(dtype), block(-f_body, r_to))
    blocks = jnp.zeros((nb, 6, 6), dtype=dtype).at[:, 3:, 3:].set(per_body)
    return _block_diagonal(blocks)


def matrices(topology: Topology, params: dict):
    """``(M, C, K)``, each (n_dof, n_dof), for one parameter pytree. Pure; jit with topology static."""
    B = mount_jacobians(topology, params)
    mount = params["mount"]
    K = _quadratic(B, mount["stiffness"])
    C = _quadratic(B, mount["damping"])
    if topology.gravity:
        K = K + gravity_stiffness(topology, params, B, K)
    return mass_matrix(topology, params), C, K


def road_input_matrices(topology: Topology, params: dict):
    """``(K_r, C_r)``, each (n_dof, n_road): generalised force ``K_r @ u + C_r @ u_dot`` from the
    vertical displacements u (m) and velocities of the road channels (``topology.road_channels``)."""
    B = mount_jacobians(topology, params)
    lift = road_lift(topology, params)
    mount = params["mount"]
    return road_coupling(B, lift, mount["stiffness"]), road_coupling(B, lift, mount["damping"])


def road_coupling(B, lift, w):
    """``-sum_i B_i^T diag(w_i) L_i``, (n_dof, n_road): generalised force per unit road input."""
    return -array_namespace(B, w, lift).einsum("man,ma,mar->nr", B, w, lift)


matrices_jit = jax.jit(matrices, static_argnums=0)


@partial(jax.jit, static_argnums=0)
def batched_matrices(topology: Topology, params: dict):
    """``(M, C, K)`` for a batch of parameter pytrees of one topology (leading axis on every leaf)."""
    return jax.vmap(matrices, in_axes=(None, 0))(topology, params)


def as_jax(params: dict, dtype=None):
    """Convert a parameter pytree of NumPy arrays to JAX arrays (float64 under ``enable_x64``)."""
    return jax.tree_util.tree_map(partial(jnp.asarray, dtype=dtype), params)


def static_deflection(model: Model):
    """``(f_g, residual)`` in float64 NumPy: the gravity load and ``f_g - K q_0`` for the
    least-squares static deflection ``q_0``; a non-zero residual means the mounts cannot carry the
    weight (gravity does work along a zero-stiffness motion)."""
    with jax.enable_x64(True):
        params = as_jax(model.params)
        B = mount_jacobians(model.topology, params)
        K = _quadratic(B, params["mount"]["stiffness"])
        f_g = gravity_load(model.topology, params)
        q0 = jnp.linalg.lstsq(K, f_g)[0]
        return np.asarray(f_g), np.asarray(f_g - K @ q0)


def check_weight_carried(model: Model) -> None:
    """With gravity on (``gravity = true``), the mounts must hold every body's weight: the gravity
    load must lie in the range of the elastic stiffness (no zero-stiffness motion that gravity does
    work on). Raises :class:`~vehjax.model.ModelError` naming the DOF nothing holds; does nothing
    for a model without gravity. :func:`vehjax.modelfile.parse_model` calls it on every file."""
    if not model.topology.gravity:
        return
    load, residual = static_deflection(model)
    r = np.abs(residual)
    if r.max() > 1e-6 * np.abs(load).max():
        dof = model.dofs[int(np.argmax(r))]
        raise ModelError.at(
            model.source,
            "top level",
            f"field 'gravity': the mounts cannot carry the model's weight (no stiffness holds {dof} against gravity)",
        )


def assemble(model: Model):
    """``(M, C, K)`` of a loaded model as float64 NumPy arrays, in the DOF order of ``model.dofs``."""
    with jax.enable_x64(True):
        out = matrices_jit(model.topology, as_jax(model.params))
        return tuple(np.asarray(a) for a in out)
