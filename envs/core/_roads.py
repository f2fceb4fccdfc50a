r"""The road protocol: what an episode drives over, and the one rule that draws random episodes.

``CabRideConfig.road`` is a road spec, a sum of terms (a string, so it is hashable and goes into a
``run.json`` as it is):

- ``"iso8608"`` (the default): a random ISO 8608 profile per episode, its class drawn from
  ``road_classes``, on both wheel tracks with the standard's isotropic coherence
  (:func:`vehjax.road.iso8608_channels`);
- ``"measured('road.csv')"``: a measured road, a CSV in the columns ``vehjax simulate --input``
  reads (``t`` and one ``road.<channel>`` column per road channel of the model, m, from 0;
  :func:`vehjax.data.read_road_input`), resampled linearly to ``dt``. Each episode drives a window
  of it, starting at a sample drawn from the episode's road key, less the window's first sample
  (the truck starts at rest on level road); the speed enters only the observation's speed element
  and the preview's geometry (for a preview that matches the record, set ``speed_range`` to its
  speed);
- events, on top of either: ``bump(height=0.08, length=0.5, at=20)`` (a (1 − cos) bump of height
  m and length m, :func:`vehjax.road.bump`), ``pothole(depth=0.05, length=0.6, at=40)`` (a
  negative bump) and ``step(height=0.03, at=30, rise=0.2)`` (:func:`vehjax.road.step`, its ramp
  ``rise`` m long, 0 for an ideal step), ``at`` the distance (m) ahead of the front tyres at the
  episode's start, ``track="both"`` (default), ``"left"`` or ``"right"``. Every tyre meets an
  event a wheelbase delay after the one ahead of it on its track (:func:`vehjax.road.channels_from_tracks`).

For example ``"iso8608 + pothole(depth=0.05, length=0.6, at=30)"``, or ``"bump(height=0.1,
length=0.4, at=15)"`` (a term without a base drives on ``iso8608``). A malformed spec is a
one-line ``ValueError`` naming the term.

An episode is drawn as ``(road key, Gd(n0) of its class, speed)``: the key seeds the random
profile (ISO 8608) or the window (measured), Gd(n0) sets the random profile's roughness (unused by
a measured road). :func:`draw_episodes` is the one rule that draws them at random, for the
Gymnasium environments' resets (:class:`envs.cabride.EpisodeSampler`) and SHAC's (``train.shac``)
alike.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vehjax import road as road_mod

KMH = 1 / 3.6  # m/s per km/h
DEFAULT_ROAD = "iso8608"
RESERVED_ROAD_SEEDS = 100_000  # road and truck seeds below this are never drawn at random (the named sets')
MAX_SEED = 2**31 - 1
TRACKS = ("both", "left", "right")


@dataclasses.dataclass(frozen=True)
class Event:
    """A deterministic event on the road: ``kind`` ``"bump"`` (height m; a pothole is a negative
    one) or ``"step"``, ``length`` m (a bump's length, a step's rise), met by the front tyres
    ``at`` m after the episode's start, on ``track`` (``"both"``, ``"left"``, ``"right"``)."""

    kind: str
    height: float
    length: float
    at: float
    track: str = "both"

    def height_at(self, s, s0):
        """Height (m) at road positions ``s`` (m) for the front tyres starting at ``s0``."""
        if self.kind == "bump":
            return road_mod.bump(s, self.height, self.length, 1.0, t0=s0 + self.at)  # ("t" as metres)
        return road_mod.step(s, self.height, t0=s0 + self.at, rise=self.length)


@dataclasses.dataclass(frozen=True)
class Road:
    """A parsed road spec: its ``base`` (``"iso8608"`` or ``"measured"``, with the file ``path``)
    and the ``events`` on top."""

    base: str = "iso8608"
    path: str = ""
    events: tuple[Event, ...] = ()


def _number(term: str, name: str, value, positive=False, nonneg=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"road term {term}: {name} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise ValueError(f"road term {term}: {name} must be > 0, got {value!r}")
    if nonneg and not value >= 0:
        raise ValueError(f"road term {term}: {name} must be >= 0, got {value!r}")
    return float(value)


EVENT_FIELDS = {  # each event term's keywords (required, then optional with defaults)
    "bump": (("height", "length", "at"), {"track": "both"}),
    "pothole": (("depth", "length", "at"), {"track": "both"}),
    "step": (("height", "at"), {"rise": 0.0, "track": "both"}),
}


def _event(term: str, name: str, kwargs: dict) -> Event:
    required, optional = EVENT_FIELDS[name]
    valid = (*required, *optional)
    unknown = sorted(set(kwargs) - set(valid))
    missing = [k for k in required if k not in kwargs]
    if unknown or missing:
        what = f"unknown {', '.join(unknown)}" if unknown else f"missing {', '.join(missing)}"
        raise ValueError(f"road term {term}: {what} (its keywords: {', '.join(valid)})")
    kw = {**optional, **kwargs}
    if kw["track"] not in TRACKS:
        raise ValueError(f"road term {term}: track must be one of {', '.join(map(repr, TRACKS))}, got {kw['track']!r}")
    at = _number(term, "at", kw["at"], nonneg=True)
    if name == "step":
        height = _number(term, "height", kw["height"])
        return Event("step", height, _number(term, "rise", kw["rise"], nonneg=True), at, kw["track"])
    length = _number(term, "length", kw["length"], positive=True)
    if name == "pothole":
        return Event("bump", -_number(term, "depth", kw["depth"], positive=True), length, at, kw["track"])
    return Event("bump", _number(term, "height", kw["height"]), length, at, kw["track"])


def _terms(node):
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        return [*_terms(node.left), *_terms(node.right)]
    return [node]


@functools.lru_cache(maxsize=64)
def parse_road(spec: str) -> Road:
    """The :class:`Road` of a road spec (the module docstring's grammar); a one-line ``ValueError``
    naming what is wrong."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"road must be a road spec such as {DEFAULT_ROAD!r} (envs.core's road protocol), got {spec!r}")
    try:
        tree = ast.parse(spec.strip(), mode="eval").body
    except SyntaxError:
        raise ValueError(
            f"road {spec!r}: not a road spec (terms such as iso8608, measured('f.csv'), bump(...))"
        ) from None
    base, path, events = None, "", []
    for node in _terms(tree):
        term = ast.get_source_segment(spec.strip(), node) or spec
        if isinstance(node, ast.Name):
            name, args, kwargs = node.id, [], {}
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            try:
                name = node.func.id
                args = [ast.literal_eval(a) for a in node.args]
                kwargs = {k.arg: ast.literal_eval(k.value) for k in node.keywords}
            except ValueError:
                raise ValueError(f"road term {term}: its arguments must be numbers or strings") from None
        else:
            raise ValueError(f"road term {term}: not a term (iso8608, measured('f.csv'), bump, pothole, step)")
        if name in ("iso8608", "measured"):
            if base is not None:
                raise ValueError(f"road {spec!r}: two base roads ({base} and {name}): one of iso8608 or measured(...)")
            base = name
            if name == "iso8608" and (args or kwargs):
                raise ValueError(f"road term {term}: iso8608 takes no arguments (road_classes sets its classes)")
            if name == "measured":
                if kwargs or len(args) != 1 or not isinstance(args[0], str):
                    raise ValueError(f"road term {term}: measured takes one file path, measured('road.csv')")
                path = args[0]
        elif name in EVENT_FIELDS:
            if args:
                raise ValueError(f"road term {term}: give its values by keyword ({', '.join(EVENT_FIELDS[name][0])})")
            events.append(_event(term, name, kwargs))
        else:
            raise ValueError(
                f"road term {term}: unknown {name!r} (terms: iso8608, measured, {', '.join(EVENT_FIELDS)})"
            )
    return Road(base or "iso8608", path, tuple(events))


def load_measured(road: Road, road_channels: tuple[str, ...], config, extra_steps: int) -> np.ndarray:
    """A measured road's samples at ``config.dt`` (a :class:`CabRideConfig`) (N + ``extra_steps``,
    n_road) float32: the file
    resampled linearly, then its last sample held ``extra_steps`` more (a preview's look-ahead
    beyond the record). A one-line ``ValueError`` naming the file where it is shorter than an
    episode."""
    from vehjax.data import read_road_input

    t, u = read_road_input(road.path, road_channels)
    t = t - t[0]
    grid = np.arange(int(np.floor(t[-1] / config.dt + 1e-9)) + 1) * config.dt
    samples = np.stack([np.interp(grid, t, u[:, j]) for j in range(u.shape[1])], axis=1)
    if len(grid) < config.n_steps + 1:
        raise ValueError(
            f"{road.path}: {t[-1]:g} s of road, shorter than an episode ({config.duration:g} s): "
            f"record a longer road or set a shorter duration"
        )
    held = np.repeat(samples[-1:], extra_steps, axis=0)
    return np.concatenate([samples, held]).astype(np.float32)


def road_channels(spec, params, key, gd0, speed):
    """Pure: the episode's road channels (``spec.road_steps + 1``, n_road) m for its draw: road
    ``key``, Gd(n0) ``gd0`` (m³) and ``speed`` (m/s), by the config's road spec."""
    config = spec.config
    road = parse_road(config.road)
    x, y = np.asarray(spec.x_tyre), np.asarray(spec.y_tyre)
    if road.base == "iso8608":
        u = road_mod.iso8608_channels(
            key, gd0, speed, config.dt, spec.road_steps, x, y, max_speed=config.speed_range[1] * KMH
        )
    else:
        data = params.road_data  # (N + look-ahead, n_road), load_measured
        n_starts = data.shape[0] - spec.road_steps  # every start whose episode is all recorded
        start = jax.random.randint(key, (), 0, n_starts)
        u = jax.lax.dynamic_slice_in_dim(data, start, spec.road_steps + 1)
        u = u - u[0]
    if road.events:
        t = config.dt * jnp.arange(spec.road_steps + 1)
        span = float(np.ptp(x))  # the front tyres start at s = span (vehjax.road.iso8608_channels' convention)
        for event in road.events:

            def on(track, event=event):
                return (lambda s: event.height_at(s, span)) if event.track in ("both", track) else jnp.zeros_like

            u = u + road_mod.channels_from_tracks(on("left"), on("right"), speed, x, y, t, s0=span).astype(u.dtype)
    return u


class EpisodeDraws(NamedTuple):
    """Random episodes' draws (each (n,)): the road class's index in ``road_classes``, the speed
    (km/h, float32), the road seed and, on a fleet, the truck seed (else 0)."""

    road_class: jnp.ndarray
    speed_kmh: jnp.ndarray
    road_seed: jnp.ndarray
    truck_seed: jnp.ndarray


def draw_episodes(config, key, n: int) -> EpisodeDraws:
    """Pure: ``n`` random episodes of ``config`` (a :class:`CabRideConfig`) from PRNG ``key``: a
    class uniform over ``road_classes``, a speed uniform over ``speed_range``, road and truck seeds
    uniform over [RESERVED_ROAD_SEEDS, MAX_SEED) (the named sets' seeds below are never drawn).
    The one rule of every random reset."""
    k_cls, k_speed, k_road, k_truck = jax.random.split(key, 4)
    road_class = jax.random.randint(k_cls, (n,), 0, len(config.road_classes))
    speed = jax.random.uniform(k_speed, (n,), jnp.float32, *config.speed_range)
    seeds = jax.random.randint(k_road, (n,), RESERVED_ROAD_SEEDS, MAX_SEED)
    trucks = (
        jax.random.randint(k_truck, (n,), RESERVED_ROAD_SEEDS, MAX_SEED) if config.fleet else jnp.zeros(n, jnp.int32)
    )
    return EpisodeDraws(road_class, speed, seeds, trucks)
