"""A fleet's trucks: drawing one and building its arrays (the :data:`TRUCK_FIELDS` of
:class:`EnvParams`), pure and jittable, for the shells' resets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vehjax import fleet as fleet_mod

from ._spec import EnvParams, EnvSpec, model_arrays

TRUCK_FIELDS = ("sys", "disc", "mats", "seat_rows", "stroke_limits")  # the EnvParams a fleet's truck sets


FLEET_AXES = EnvParams(**{f: (0 if f in TRUCK_FIELDS else None) for f in EnvParams._fields})  # vmap: a truck each


def truck_arrays(spec: EnvSpec, nominal: fleet_mod.Nominal, values) -> dict:
    """Pure: the :data:`TRUCK_FIELDS` of :class:`EnvParams` for the fleet truck of drawn ``values``
    (:func:`vehjax.fleet.draw`, ``spec.fleet.names`` order) from the model's
    :func:`vehjax.fleet.nominal` arrays: its system, discretisation, step matrices, seat rows and
    stroke limits, computed in the precision of ``nominal`` (the shells use float32: the
    discretisation agrees with :func:`make`'s float64 within 1e-4 relative, tests/test_fleet.py), cast
    to float32. ``params._replace(**arrays)`` is that truck's environment; the other
    fields (the reward's ``a_ref``, the filters, the LQG design) stay the nominal truck's: a
    controller knows the truck type, not the truck."""
    model_params = fleet_mod.truck_params(spec.fleet, spec.topology, nominal, values)
    return model_arrays(spec.topology, spec.seat_index, spec.config, model_params)


def truck_key(seed):
    """The PRNG key of truck seed ``seed`` (a stream apart from the road seeds' keys)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), 0x7275636B)


def draw_truck(spec: EnvSpec, nominal: fleet_mod.Nominal, key) -> tuple[jnp.ndarray, dict]:
    """Pure: ``(values, arrays)`` of the fleet truck of PRNG ``key`` (:func:`truck_arrays`)."""
    values = fleet_mod.draw(spec.fleet, key)
    return values, truck_arrays(spec, nominal, values)


def by_truck(fn, envs_per_truck: int):
    """``fn(spec, params, *xs)`` of one environment, vmapped over a batch whose trucks are shared:
    ``params`` with a leading truck axis (K, :data:`FLEET_AXES`), each of ``xs`` (pytrees) with a
    leading environment axis of K × ``envs_per_truck``, environment i on truck i //
    ``envs_per_truck``. Within a truck the environments share its arrays, so a step is one matrix
    product per truck rather than one per environment. Pure; the outputs keep the environment axis.
    ``envs_per_truck`` = 1: a truck per environment (the plain vmap over :data:`FLEET_AXES`)."""

    def grouped(spec, params, *xs):
        if envs_per_truck == 1:
            return jax.vmap(fn, in_axes=(None, FLEET_AXES) + (0,) * len(xs))(spec, params, *xs)
        per_env = jax.vmap(fn, in_axes=(None, None) + (0,) * len(xs))
        per_truck = jax.vmap(per_env, in_axes=(None, FLEET_AXES) + (0,) * len(xs))
        split = jax.tree.map(lambda x: x.reshape(x.shape[0] // envs_per_truck, envs_per_truck, *x.shape[1:]), xs)
        return jax.tree.map(lambda y: y.reshape(y.shape[0] * y.shape[1], *y.shape[2:]), per_truck(spec, params, *split))

    return grouped


MAX_DEFAULT_TRUCKS = 256  # the default trucks_per_batch: at most this many distinct trucks a batch


def trucks_per_batch_of(num_envs: int, trucks_per_batch: int | None) -> int:
    """The number K of distinct trucks in a fleet batch of ``num_envs`` environments, each truck
    driving ``num_envs / K`` of them (:func:`by_truck`): ``trucks_per_batch`` where given (a
    divisor of ``num_envs``; a one-line ValueError otherwise), else the largest divisor of
    ``num_envs`` not above :data:`MAX_DEFAULT_TRUCKS` (a truck per environment up to 256 of them;
    256 trucks of 16 environments each at 4096, where a step costs about what one shared truck's
    does: docs/performance.md)."""
    if trucks_per_batch is None:
        return max(k for k in range(1, min(num_envs, MAX_DEFAULT_TRUCKS) + 1) if num_envs % k == 0)
    if isinstance(trucks_per_batch, bool) or not isinstance(trucks_per_batch, (int, np.integer)):
        raise ValueError(f"trucks_per_batch must be an integer, got {trucks_per_batch!r}")
    if not (1 <= trucks_per_batch <= num_envs and num_envs % trucks_per_batch == 0):
        raise ValueError(
            f"trucks_per_batch must divide num_envs = {num_envs} (each truck drives as many environments), "
            f"got {trucks_per_batch}"
        )
    return int(trucks_per_batch)
