"""The output channels of a trajectory (:func:`output_names`, :func:`outputs`; the linear ones as
:class:`OutputMap`, shared with the frequency domain) and :func:`simulate`, a model file's run
from rest as named outputs, in float64."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..assembly import as_jax
from ..controller import passive, passive_params
from ..model import AXES, Model, Topology
from ._config import SimConfig, initial_state
from ._discretize import system
from ._dynamics import accelerations, stop_forces
from ._rollout import Trajectory, rollout_from
from ._system import LinearSystem


def trajectory_accelerations(sys: LinearSystem, traj: Trajectory):
    """q̈ at every sample (N+1, n), at t_k⁺."""
    return jax.vmap(lambda x, u, ud, c: accelerations(sys, x, u, ud, c))(traj.x, traj.u, traj.udot, traj.c)


def output_names(topology: Topology) -> tuple[str, ...]:
    """Every output channel, in the order :func:`outputs` returns them: for each point
    ``<point>.a<x|y|z>``, ``.v…``, ``.d…`` (vehicle axes), every DOF ``<body>.<dof>``, for each
    mount ``<mount>.stroke<x|y|z>`` (local axes), for each semi-active damper ``<mount>.force<axis>``,
    for each bump stop ``<mount>.stop_force``."""
    names = [f"{p}.{kind}{ax}" for p in topology.point_names for kind in ("a", "v", "d") for ax in AXES]
    names += list(topology.dofs)
    names += [f"{m}.stroke{ax}" for m in topology.mount_names for ax in AXES]
    names += [f"{topology.mount_names[s.mount]}.force{AXES[s.axis]}" for s in topology.semi_active]
    names += [f"{topology.mount_names[s.mount]}.stop_force" for s in topology.bump_stops]
    return tuple(names)


class OutputMap(NamedTuple):
    """The linear output channels (all but damper forces, in :func:`output_names` order):
    ``y = Cd q + Cv q̇ + Ca q̈ + Du u``. Shared by the time and frequency domains."""

    Cd: jnp.ndarray  # (n_lin, n)
    Cv: jnp.ndarray  # (n_lin, n)
    Ca: jnp.ndarray  # (n_lin, n)
    Du: jnp.ndarray  # (n_lin, n_road)


def output_map(sys: LinearSystem) -> OutputMap:
    """Pure: point accelerations/velocities/displacements, DOFs, mount strokes as linear maps."""
    n, n_road = sys.M.shape[0], sys.Kr.shape[1]
    n_pt, n_m = sys.P.shape[0], sys.B.shape[0]
    dtype = sys.M.dtype
    P = sys.P.reshape(n_pt, 1, 3, n)
    zero_p = jnp.zeros_like(P)

    def rows(point_a, point_v, point_d, dof, stroke):
        pts = jnp.concatenate([point_a, point_v, point_d], axis=1).reshape(n_pt * 9, n)
        return jnp.concatenate([pts, dof, stroke.reshape(n_m * 3, n)])

    zero_m, zero_n = jnp.zeros((n_m, 3, n), dtype), jnp.zeros((n, n), dtype)
    eye = jnp.eye(n, dtype=dtype)
    return OutputMap(
        Cd=rows(zero_p, zero_p, P, eye, sys.B),
        Cv=rows(zero_p, P, zero_p, zero_n, zero_m),
        Ca=rows(P, zero_p, zero_p, zero_n, zero_m),
        Du=jnp.concatenate(
            [
                jnp.concatenate([sys.Pu, jnp.zeros((n_pt, 6, n_road), dtype)], axis=1).reshape(n_pt * 9, n_road),
                jnp.zeros((n, n_road), dtype),
                sys.lift.reshape(n_m * 3, n_road),
            ]
        ),
    )


def outputs(sys: LinearSystem, traj: Trajectory):
    """All output channels (N+1, n_outputs) in :func:`output_names` order: point accelerations,
    velocities, displacements (vehicle axes; m/s², m/s, m), DOFs (m, rad), mount strokes (elongation
    along local axes from the static length, m), semi-active damper forces and bump-stop forces (N,
    resisting extension positive), at t_k⁺."""
    n = sys.M.shape[0]
    q, qd = traj.x[:, :n], traj.x[:, n:]
    qdd = trajectory_accelerations(sys, traj)
    m = output_map(sys)
    linear = q @ m.Cd.T + qd @ m.Cv.T + qdd @ m.Ca.T + traj.u @ m.Du.T
    force = traj.c * (qd @ sys.b.T - traj.udot @ sys.l.T)
    if sys.bs.shape[0]:
        stops = jax.vmap(lambda x, u, ud: stop_forces(sys, x, u, ud))(traj.x, traj.u, traj.udot)
        return jnp.concatenate([linear, force, stops], axis=1)
    return jnp.concatenate([linear, force], axis=1)


def simulate(
    model: Model,
    road,
    controller=None,
    ctrl_params=None,
    config: SimConfig = SimConfig(),  # noqa: B008 (frozen: immutable)
    *,
    progress=None,
    chunk: int = 5000,
):
    """Convenience, in float64: simulate ``model`` from rest over ``road`` (N+1, n_road) samples at
    ``config.dt`` and return ``(names, values)``, values (N+1, n_outputs) NumPy in
    :func:`output_names` order. Default controller: passive at the model file's setting. Long runs
    go in chunks of ``chunk`` steps (one compilation), calling ``progress(steps_done, n_steps)``."""
    if controller is None:
        controller, ctrl_params = passive(), passive_params(model)
    road = np.asarray(road, dtype=float)
    n_steps = road.shape[0] - 1
    with jax.enable_x64(True):
        cp = as_jax(ctrl_params)
        sys, disc = system(model, config.dt)
        state, cstate = initial_state(sys), controller.init(cp, sys.b.shape[0])
        pieces = []
        for start in range(0, n_steps, chunk):
            seg = road[start : start + chunk + 1]
            n_seg = seg.shape[0] - 1
            if n_seg < chunk and start > 0:  # pad the last chunk (constant road) to reuse the compiled scan
                seg = np.concatenate([seg, np.repeat(seg[-1:], chunk - n_seg, axis=0)])
            traj, new_state, new_cstate = _chunk_jit(sys, disc, config, jnp.asarray(seg), controller, cp, state, cstate)
            values = np.asarray(_outputs_jit(sys, traj))
            if n_seg < chunk and start > 0:
                values = values[: n_seg + 1]
                # the padded steps ran on past the data: no state to carry on (this was the last chunk)
            pieces.append(values if start + chunk >= n_steps else values[:-1])
            state, cstate = new_state, new_cstate
            if progress is not None:
                progress(min(start + chunk, n_steps), n_steps)
        return output_names(model.topology), np.concatenate(pieces)


def stop_contacts(model: Model, names, y: np.ndarray, dt: float, t0: float = 0.0) -> list[dict]:
    """Per bump stop of ``model``, from a run's outputs ``y`` (columns ``names``, its
    ``<mount>.stroke<axis>`` and, where the run had the stop, ``<mount>.stop_force``; samples
    ``dt`` apart from ``t0``): its clearances, the time in contact (s: in all, in compression and
    in rebound; and its fraction of the run), the first sample in contact (s, None if none), the
    largest penetration (m) and the largest stop force (N, magnitude; None without the stop)."""
    topo, p = model.topology, model.params["bump_stop"]
    names = list(names)
    out = []
    for j, st in enumerate(topo.bump_stops):
        mount = topo.mount_names[st.mount]
        s = y[:, names.index(f"{mount}.stroke{AXES[st.axis]}")]
        comp, reb = float(p["compression"][j]), float(p["rebound"][j])
        pen_c, pen_r = np.maximum(-comp - s, 0.0), np.maximum(s - reb, 0.0)
        touched = (pen_c > 0) | (pen_r > 0)
        force = f"{mount}.stop_force"
        out.append(
            {
                "mount": mount,
                "axis": AXES[st.axis],
                "clearance": [comp, reb],
                "contact_s": float(np.count_nonzero(touched) * dt),
                "compression_s": float(np.count_nonzero(pen_c > 0) * dt),
                "rebound_s": float(np.count_nonzero(pen_r > 0) * dt),
                "contact_fraction": float(np.mean(touched)),
                "first_contact_t": float(t0 + dt * np.argmax(touched)) if touched.any() else None,
                "max_penetration": float(np.maximum(pen_c, pen_r).max()),
                "peak_force": float(np.abs(y[:, names.index(force)]).max()) if force in names else None,
            }
        )
    return out


_chunk_jit = jax.jit(rollout_from, static_argnums=(2, 4))

_outputs_jit = jax.jit(outputs)
