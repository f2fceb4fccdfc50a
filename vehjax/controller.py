"""The controller protocol, what a controller observes, and the passive law.

A :class:`Controller` is a pair of pure functions over a parameter pytree ``params``:
``init(params, n_dampers) -> state`` and ``apply(params, obs, state) -> (command, state)``, where
``obs`` is an :class:`Observation` (per damper, along its axis) and ``command`` the damping
coefficients (N s/m). Commands are held for one control step and clipped to each damper's
[min, max] by the simulator (:mod:`vehjax.simulate`). Parameters are arrays, so a batch of gains is
one ``vmap``.

This module sits below both the simulator and the library of control laws
(:mod:`vehjax.control`, which re-exports :class:`Controller`, :func:`passive` and
:func:`passive_params`): the simulator's default controller is the passive law defined here, so
the simulator does not depend on the control laws.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from .model import Model


@dataclasses.dataclass(frozen=True)
class Controller:
    """A semi-active control law: ``init(params, n) -> state``, ``apply(params, obs, state) ->
    (command, state)``. Hashable (a static argument of ``jit``). ``observes``: False for a law
    whose commands never depend on the sensor signals of ``obs`` (its bounds ``c_min``/``c_max``
    aside): a rollout then runs it open loop (:func:`vehjax.simulate.rollout_from`: the same
    trajectory, faster), handing it an ``obs`` whose sensor signals are NaN. Mark only laws that
    do not read them: a comparison with NaN is False, so a switching law marked so would quietly
    command its fallback, not fail."""

    name: str
    apply: Callable[[Any, Any, Any], tuple]
    init: Callable[[Any, int], Any] = lambda params, n: ()
    observes: bool = True


class Observation(NamedTuple):
    """What a semi-active controller sees at step k, per damper along its axis, sampled at t_k⁻.
    Velocities m/s, displacements m, accelerations m/s², coefficients N s/m. ``v_body``/``v_to`` are
    the absolute velocities of the damper's ``body`` end (e.g. the cab: skyhook's sprung velocity)
    and ``to`` end (e.g. the frame: groundhook's unsprung velocity), estimated or true per
    :class:`vehjax.simulate.SimConfig`; ``v_rel = v_body - v_to`` (extension positive) is measured
    directly."""

    d_rel: jnp.ndarray
    v_rel: jnp.ndarray
    v_body: jnp.ndarray
    v_to: jnp.ndarray
    a_body: jnp.ndarray
    a_to: jnp.ndarray
    c_min: jnp.ndarray
    c_max: jnp.ndarray


def _passive(params, obs, state):
    return jnp.broadcast_to(params["c"], obs.v_rel.shape), state


_PASSIVE = Controller("passive", _passive, observes=False)


def passive() -> Controller:
    """Fixed damping ``params = {"c": (n,) or scalar}`` (N s/m)."""
    return _PASSIVE


def passive_params(model: Model) -> dict:
    """The model file's passive setting of each semi-active damper."""
    p = model.params["mount"]["damping"]
    return {"c": np.array([p[s.mount, s.axis] for s in model.topology.semi_active])}
