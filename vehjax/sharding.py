r"""Scale-out: split a batch (of environments, parameter sets, fits) across devices and hosts.

Everything batched in vehjax is a ``vmap`` over a leading axis with no communication between
batch members, so it scales out by cutting that axis into equal pieces, one per device
(``jax.sharding``): XLA then runs each piece on its own device, and the result is the same as
unsharded (the same computation per member; equal to the last bit in our tests).

>>> from vehjax import sharding
>>> traj = sharding.simulate_batch(model.topology, params_batch, roads)   # over jax.devices()
>>> f = sharding.sharded_vmap(my_fn, in_axes=(0, None))                 # any per-member function
>>> y = f(batch, shared)

Devices. The default mesh is 1-D, axis ``"batch"``, over ``jax.devices()``: every local device,
and, after ``jax.distributed.initialize()``, every device of every host (one process per host,
each running the same program). On CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=K``
(set before JAX initialises) splits the host into K devices, e.g. to test.

Padding. A batch of n members on D devices is padded to a multiple of D by repeating its last
member (a valid input, so the padding computes finite numbers and cannot fail where the real
members do not); results are cut back to n.

Hosts. With several processes every process passes the same, global batch (e.g. made from the
same seed): each transfers only the pieces that live on its own devices
(``jax.make_array_from_callback``). Results are global arrays; :func:`gather` brings a result
to NumPy on every process.

Precision: the computation runs in the dtype of the inputs; float64 needs
``jax.enable_x64(True)`` around the call, as everywhere in vehjax.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

BATCH_AXIS = "batch"


def default_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default ``jax.devices()``: every device
    of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices, dtype=object), (BATCH_AXIS,))


def _mesh(mesh: Mesh | None) -> Mesh:
    return default_mesh() if mesh is None else mesh


def _batch_size(mesh: Mesh) -> int:
    """Number of pieces the batch axis is cut into (the mesh's ``batch`` axis, or the whole mesh
    for a 1-D mesh with another axis name)."""
    if BATCH_AXIS in mesh.shape:
        return mesh.shape[BATCH_AXIS]
    if len(mesh.shape) == 1:
        return mesh.size
    raise ValueError(f"mesh axes {tuple(mesh.shape)} have no {BATCH_AXIS!r} axis to split the batch over")


def batch_spec(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh, the rest of each array whole."""
    axis = BATCH_AXIS if BATCH_AXIS in mesh.shape else mesh.axis_names[0]
    return NamedSharding(mesh, P(axis))


def replicated_spec(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, P())


def batch_length(tree) -> int:
    """The common leading length of every leaf of ``tree`` (ValueError if they differ)."""
    sizes = {np.shape(leaf)[0] if np.ndim(leaf) else None for leaf in jax.tree_util.tree_leaves(tree)}
    if None in sizes:
        raise ValueError("every leaf of a batch needs a leading (batch) axis; found a scalar")
    if len(sizes) != 1:
        raise ValueError(f"the leaves of a batch have different leading lengths: {sorted(sizes)}")
    return sizes.pop()


def pad_batch(tree, multiple: int):
    """``(padded, n)``: every leaf's leading axis (length n) padded to a multiple of ``multiple``
    by repeating its last entry. NumPy leaves stay NumPy, JAX leaves stay JAX."""
    n = batch_length(tree)
    extra = -n % multiple
    if extra == 0:
        return tree, n

    def pad(a):
        xp = np if isinstance(a, np.ndarray) else jnp
        return xp.concatenate([a, xp.repeat(a[-1:], extra, axis=0)])

    return jax.tree_util.tree_map(pad, tree), n


def _place(a, sharding: NamedSharding):
    """A global array with ``sharding`` from a value every process holds whole."""
    if isinstance(a, jax.Array) and a.is_fully_addressable and jax.process_count() == 1:
        return jax.device_put(a, sharding)
    host = np.asarray(a)
    if host.dtype != jax.dtypes.canonicalize_dtype(host.dtype):
        host = host.astype(jax.dtypes.canonicalize_dtype(host.dtype))
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def shard_batch(tree, mesh: Mesh | None = None):
    """``(sharded, n)``: ``tree``'s leaves, leading axis n padded to a multiple of the mesh's
    batch size (see the module docstring) and split across its devices. With one device the
    leaves are returned as they are (no padding, no copy). ``jit``-ted computations on the
    result run sharded: XLA follows the inputs' shardings."""
    mesh = _mesh(mesh)
    size = _batch_size(mesh)
    n = batch_length(tree)
    if size == 1 and jax.process_count() == 1:
        return tree, n
    padded, _ = pad_batch(tree, size)
    spec = batch_spec(mesh)
    return jax.tree_util.tree_map(lambda a: _place(a, spec), padded), n


def replicate(tree, mesh: Mesh | None = None):
    """``tree``'s leaves placed whole on every device of the mesh."""
    mesh = _mesh(mesh)
    if mesh.size == 1 and jax.process_count() == 1:
        return tree
    spec = replicated_spec(mesh)
    return jax.tree_util.tree_map(lambda a: _place(a, spec), tree)


def gather(tree, n: int | None = None):
    """``tree``'s leaves as NumPy arrays on this process, the leading axis cut to ``n`` (the
    unpadded length) if given. Arrays spread over several processes are all-gathered (every
    process must call this)."""

    def one(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            from jax.experimental import multihost_utils

            a = multihost_utils.process_allgather(a, tiled=True)
        a = np.asarray(a)
        return a if n is None else a[:n]

    return jax.tree_util.tree_map(one, tree)


def unpad(tree, n: int):
    """Cut every leaf's leading axis back to ``n`` (a jitted slice; stays on the devices)."""
    return jax.tree_util.tree_map(lambda a: a[:n], tree)


def _normalise_axes(in_axes, n_args):
    if isinstance(in_axes, (int, type(None))):
        return (in_axes,) * n_args
    in_axes = tuple(in_axes)
    if len(in_axes) != n_args:
        raise ValueError(f"in_axes has {len(in_axes)} entries for {n_args} arguments")
    for ax in in_axes:
        if ax not in (0, None):
            raise ValueError(f"sharded_vmap maps over leading axes only: in_axes entries must be 0 or None, got {ax!r}")
    return in_axes


def sharded_vmap(
    fn: Callable, in_axes: int | None | Sequence[int | None] = 0, mesh: Mesh | None = None, *, cut: bool = True
) -> Callable:
    """``jax.vmap(fn, in_axes)``, jitted and split over the devices of ``mesh`` (default: every
    device). ``in_axes`` entries are 0 (batched: leading axis of every leaf of that argument) or
    None (shared, replicated on every device). Batched arguments are padded to a multiple of the
    device count; with ``cut`` (default) the outputs (batched on their leading axis) are cut back
    to the batch length, else returned padded as ``(outputs, n)``. Compiled once per argument
    shapes, like ``jit``."""
    vfn = jax.vmap(fn, in_axes=in_axes)
    cache: dict = {}

    def call(*args):
        axes = _normalise_axes(in_axes, len(args))
        m = _mesh(mesh)
        batched = [a for a, ax in zip(args, axes) if ax == 0]
        if not batched:
            raise ValueError("sharded_vmap needs at least one batched argument (in_axes 0)")
        n = batch_length(batched)
        size = _batch_size(m)
        if size == 1 and jax.process_count() == 1:
            jitted = cache.setdefault(("local",), jax.jit(vfn))
            out = jitted(*args)
            return out if cut else (out, n)
        placed = []
        for a, ax in zip(args, axes):
            placed.append(shard_batch(a, m)[0] if ax == 0 else replicate(a, m))
        key = (m, axes)
        if key not in cache:
            # shard_map, not jit's automatic partitioning: each device maps fn over its own piece
            # and nothing is communicated (automatic partitioning gathers the whole batch around
            # operations it cannot split, e.g. LAPACK calls, and deadlocked the 2-CPU-device fit)
            split, whole = batch_spec(m).spec, P()
            local = jax.shard_map(
                vfn,
                mesh=m,
                in_specs=tuple(split if ax == 0 else whole for ax in axes),
                out_specs=split,
                check_vma=False,
            )
            cache[key] = jax.jit(local)
        out = cache[key](*placed)
        if not cut:
            return out, n
        return out if batch_length([a for a, ax in zip(placed, axes) if ax == 0]) == n else unpad(out, n)

    return functools.wraps(fn)(call)


# ---------------------------------------------------------------------------------------------
# Batched simulation


def _is_batched_params(topology, params) -> bool:
    mass = np.shape(params["body"]["mass"])
    if mass == (topology.n_bodies,):
        return False
    if len(mass) == 2 and mass[1] == topology.n_bodies:
        return True
    raise ValueError(
        f"params['body']['mass'] has shape {mass}: expected ({topology.n_bodies},) for one parameter set "
        f"or (N, {topology.n_bodies}) for a batch"
    )


@functools.lru_cache(maxsize=64)
def _simulate_fn(topology, controller, config, params_axis, ctrl_axis, mesh):
    from .simulate import discretize, linear_system, rollout

    def one(params, road, cp):
        sys = linear_system(topology, params)
        return rollout(sys, discretize(sys, config.dt), config, road, controller, cp)

    return sharded_vmap(one, in_axes=(params_axis, 0, ctrl_axis), mesh=mesh)


def simulate_batch(
    topology,
    params,
    roads,
    controller=None,
    ctrl_params=None,
    config=None,
    *,
    mesh: Mesh | None = None,
    ctrl_batched: bool = False,
):
    """Simulate a batch of runs from rest, split over the devices of ``mesh`` (default: every
    device, see the module docstring); returns the batched :class:`vehjax.simulate.Trajectory`
    (leading axis N).

    ``params``: one parameter pytree of ``topology`` (every run the same vehicle: one
    discretisation) or a batch (leading axis N on every leaf: one vehicle per run; each is
    discretised, its own Φ, Γ0, Γ1 per run). ``roads``: (N, n_steps + 1, n_road).
    ``controller``/``ctrl_params``: default passive at each parameter set's own setting;
    ``ctrl_batched``: ``ctrl_params`` has a leading axis N (else shared). ``config``: a
    :class:`vehjax.simulate.SimConfig` (default ``SimConfig()``). Computes in the dtype of the
    inputs (float64 under ``jax.enable_x64(True)``)."""
    from . import control
    from .simulate import SimConfig

    config = SimConfig() if config is None else config
    batched = _is_batched_params(topology, params)
    params = jax.tree_util.tree_map(jnp.asarray, params)
    roads = jnp.asarray(roads)
    if roads.ndim != 3 or roads.shape[2] != len(topology.road_channels):
        raise ValueError(f"roads must have shape (N, n_steps + 1, {len(topology.road_channels)}), got {roads.shape}")
    if batched and batch_length(params) != roads.shape[0]:
        raise ValueError(f"{batch_length(params)} parameter sets for {roads.shape[0]} roads")
    if controller is None:
        controller = control.passive()
        idx = np.array([[s.mount, s.axis] for s in topology.semi_active], dtype=int).reshape(-1, 2)
        damping = params["mount"]["damping"]
        ctrl_params = {"c": damping[..., idx[:, 0], idx[:, 1]]}
        ctrl_batched = batched
    elif ctrl_params is None:
        ctrl_params = {}
    ctrl_params = jax.tree_util.tree_map(jnp.asarray, ctrl_params)
    if ctrl_batched and jax.tree_util.tree_leaves(ctrl_params) and batch_length(ctrl_params) != roads.shape[0]:
        raise ValueError(f"ctrl_params have a leading length {batch_length(ctrl_params)} for {roads.shape[0]} roads")
    ctrl_axis = 0 if ctrl_batched and jax.tree_util.tree_leaves(ctrl_params) else None
    fn = _simulate_fn(topology, controller, config, 0 if batched else None, ctrl_axis, mesh)
    return fn(params, roads, ctrl_params)
