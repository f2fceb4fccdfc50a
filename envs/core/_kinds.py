"""The registries of observation and action kinds, what ``CabRideConfig.observation`` and
``CabRideConfig.action`` name. The built-in kinds register themselves
(:mod:`envs.core._observations`, :mod:`envs.core._actions`); :func:`register_observation` and
:func:`register_action` add one from outside, with no edit to this package."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple


class ObservationKind(NamedTuple):
    """An observation kind: its signal blocks' length ``size(spec) -> int``, their encoder
    ``encode(spec, params, state) -> list of arrays`` (scaled to order one, before clipping) and
    whether it reads the Kalman estimate ``EnvState.estimate``."""

    size: Callable
    encode: Callable
    estimated: bool = False


class ActionKind(NamedTuple):
    """An action kind: ``apply(spec, params, state, action) -> action`` (before clipping to [-1,
    1]), whether it reads the Kalman estimate, and whether it reads the preview LQ controller (its
    feed-forward gains ``Kw`` and the front slopes passed, ``EnvState.preview_past``; it needs
    ``preview``)."""

    apply: Callable
    estimated: bool = False
    preview: bool = False


OBSERVATIONS: dict[str, ObservationKind] = {}
ACTIONS: dict[str, ActionKind] = {}


def _check_new(name, table: dict, what: str) -> None:
    if not isinstance(name, str) or not name:
        raise ValueError(f"an {what} kind's name must be a non-empty string, got {name!r}")
    if name in table:
        raise ValueError(f"{what} kind {name!r} is registered already (kinds: {', '.join(map(repr, table))})")


def register_observation(name: str, size: Callable, encode: Callable, *, estimated: bool = False) -> ObservationKind:
    """Add observation kind ``name``: ``size(spec) -> int`` is the length of its signal blocks and
    ``encode(spec, params, state) -> list of arrays`` gives them (float, scaled to order one;
    concatenated they have ``size(spec)`` elements), ``estimated`` whether it reads the Kalman
    estimate (the step then runs the estimator). The observation is these blocks, then the
    previous action, the speed, ``history`` and the preview, as for the built-in kinds, clipped to
    ±``OBS_BOUND``. ``CabRideConfig(observation=name)`` (or ``gym.make("CabRide-v0",
    observation=name)``) selects it. A name already registered is a ``ValueError``."""
    _check_new(name, OBSERVATIONS, "observation")
    OBSERVATIONS[name] = kind = ObservationKind(size, encode, estimated)
    return kind


def register_action(name: str, apply: Callable, *, estimated: bool = False, preview: bool = False) -> ActionKind:
    """Add action kind ``name``: ``apply(spec, params, state, action) -> action`` maps the agent's
    action to the one applied (then clipped to [-1, 1] and mapped to damping); ``estimated``: it
    reads the Kalman estimate (it needs ``observation="estimated"``); ``preview``: it reads the
    preview LQ controller (it needs ``preview``). ``CabRideConfig(action=name)`` selects it. A name
    already registered is a ``ValueError``."""
    _check_new(name, ACTIONS, "action")
    ACTIONS[name] = kind = ActionKind(apply, estimated, preview)
    return kind
