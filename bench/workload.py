"""What the library's rows run: truck48 without its bump stops (the linear truck their history was
measured on), class-C roads at 60 km/h, its system discretised at :data:`DT` in a given precision,
and random parameter variants of it."""

from __future__ import annotations

import functools

import jax
import numpy as np

DT = 0.01
SPEED = 60 / 3.6  # m/s: class-C road at 60 km/h


@functools.cache
def linear_truck():
    """truck48 without its bump stops: the linear truck of the linear rows."""
    import vehjax

    return vehjax.without_bump_stops(vehjax.load_model("truck48"))


def class_c_roads(n: int, steps: int, seed: int = 0) -> np.ndarray:
    """(n, steps + 1, 4) class-C road channels at 60 km/h, one road per environment (float64)."""
    from vehjax import road

    model = linear_truck()
    x, y = model.road_channel_positions()
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    out = []
    with jax.enable_x64(True):
        for start in range(0, n, 1024):  # in chunks: the generator's FFT grid is large
            out.append(np.asarray(road.iso8608_channels_batch(keys[start : start + 1024], "C", SPEED, DT, steps, x, y)))
    return np.concatenate(out)


def truck_system(dtype):
    """The truck's continuous and discrete system (computed in float64), cast to ``dtype``."""
    from vehjax.assembly import as_jax
    from vehjax.simulate import discrete_system

    model = linear_truck()
    with jax.enable_x64(True):
        sys64, disc64 = discrete_system(model.topology, as_jax(model.params), DT)
        sys_np = jax.tree_util.tree_map(np.asarray, sys64)
        disc_np = jax.tree_util.tree_map(np.asarray, disc64)
    cast = lambda t: jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), t)  # noqa: E731
    return cast(sys_np), cast(disc_np)


def param_variants(n: int, seed: int = 0) -> dict:
    """``n`` truck48 parameter sets: stiffness, damping and masses scaled by U(0.8, 1.2)."""
    rng = np.random.default_rng(seed)
    base = linear_truck().params
    out = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (n,) + a.shape).copy(), base)
    for key in ("stiffness", "damping"):
        out["mount"][key] = out["mount"][key] * rng.uniform(0.8, 1.2, out["mount"][key].shape)
    out["body"]["mass"] = out["body"]["mass"] * rng.uniform(0.8, 1.2, out["body"]["mass"].shape)
    return out
