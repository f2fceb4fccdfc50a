r"""The vehicle model: its types, the model pytree and the conventions every module shares.

A model is rigid bodies joined to each other or to ground by 3-axis viscoelastic mounts. Model
files (TOML, schema v1) are read and written by :mod:`vehjax.modelfile`; this module imports nothing
else of the package, so every other module can import it.

Coordinates: vehicle axes, x forward, y left, z up, SI units (m, kg, N, s). Every position in a
model file (CGs, mount points, points of interest) is written in these axes, from one common origin.

DOF convention (fixed): bodies in file order, each ``[x, y, z, roll, pitch, yaw]`` — translations of
the body's CG along vehicle axes (m) and small rotations about vehicle axes through the CG (rad,
right-hand rule). DOF names are ``"<body>.x" … "<body>.yaw"``.

A :class:`Model` splits into a hashable :class:`Topology` (names and connectivity: static under
``jit``) and a parameter pytree ``params`` (float arrays: what ``jax.grad`` and ``jax.vmap`` act on)::

    params = {
        "body":  {"mass": (nb,), "cg": (nb, 3), "inertia": (nb, 3, 3)},
        "mount": {"at": (nm, 3), "axes": (nm, 3, 3), "stiffness": (nm, 3), "damping": (nm, 3)},
        "point": {"at": (npt, 3)},
        "semi_active": {"min": (ns,), "max": (ns,)},
        "bump_stop": {"compression": (nst,), "rebound": (nst,), "damping": (nst,), "scale": (nst,),
                      "curve_p": (nst, m), "curve_f": (nst, m)},
        "prescribed": {"cg": (3,)},     # only in a model with a prescribed body
    }

``inertia`` is the 3×3 block that appears in the mass matrix: moments on the diagonal and products
of inertia with the tensor sign, ``J_xy = −∫xy dm``, about the CG in vehicle axes. ``axes`` rows are
the mount's local x, y, z axes in vehicle coordinates; ``stiffness``/``damping`` act along them.

Prescribed motion. A body written with ``prescribed = "measured"`` moves as measured instead of by
its equations (the frame under a cab, a shaker table, a seat base): its six accelerations
:math:`a_p = [\ddot t, \ddot\theta]` at its CG ``params["prescribed"]["cg"]`` are the model's inputs,
named ``"<body>.a<x|y|z|roll|pitch|yaw>"``, in place of road channels. Its DOFs leave the model
and every other body (each joined only to it or to each other) moves in relative coordinates
:math:`r_b = q_b - T_b\,q_p`, its motion on top of moving rigidly with the prescribed body
(:math:`T_b = [G(c_b - c_p); 0\;I_3]`). A rigid motion deforms no mount, so

.. math::  M\ddot r + C\dot r + K r = -M\,T\,a_p,

with M, C, K those of the model with the prescribed body as ground: the input is an
acceleration, with no displacement or velocity of the prescribed body in the equations (nothing
to integrate, so nothing drifts). In the topology its mount ends and points carry body index
-1. Point accelerations are absolute (:math:`P\ddot r + G(p - c_p)\,a_p`, what an accelerometer
reads); DOFs, point velocities and displacements are relative; mount strokes and forces are the
mounts' own.
"""

from __future__ import annotations

import dataclasses

import numpy as np

GROUND = "ground"
DOF_SUFFIXES = ("x", "y", "z", "roll", "pitch", "yaw")
AXES = ("x", "y", "z")
SCHEMA_VERSION = 1


def prescribed_channels(body: str) -> tuple[str, ...]:
    """The input channels of a prescribed body: ``<body>.ax`` … ``<body>.ayaw``."""
    return tuple(f"{body}.a{s}" for s in DOF_SUFFIXES)


class ModelError(ValueError):
    """A model file is invalid. The message is one line: ``<file>: <entry>: <field>: <problem>``."""

    @classmethod
    def at(cls, source: str, where: str, msg: str) -> ModelError:
        """The error ``<source>: <where>: <msg>``, on one line even when a name or key from the file
        holds a newline or other control character (written as its escape)."""
        text = f"{source}: {where}: {msg}"
        return cls("".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text))


@dataclasses.dataclass(frozen=True)
class SemiActive:
    """A controllable damper: the damping of mount ``mount`` along its local axis ``axis`` (0, 1, 2)."""

    mount: int
    axis: int


@dataclasses.dataclass(frozen=True)
class BumpStop:
    """An elastic end stop on mount ``mount`` along its local axis ``axis`` (0, 1, 2); its
    clearances, force–deflection curve and contact damping are in ``params["bump_stop"]``
    (:mod:`vehjax.bumpstop`)."""

    mount: int
    axis: int


@dataclasses.dataclass(frozen=True)
class Topology:
    """The static structure of a model: names and connectivity. Hashable, so usable as a static
    argument of ``jax.jit``. Indices refer to file order; ``mount_to[i] == -1`` means ground and
    ``mount_road[i] == -1`` means the mount has no road input. In a model with a ``prescribed``
    body (its name; not among ``body_names``) a mount end or point index of -1 is that body, and
    there is no ground or road."""

    body_names: tuple[str, ...]
    mount_names: tuple[str, ...]
    mount_body: tuple[int, ...]
    mount_to: tuple[int, ...]
    mount_road: tuple[int, ...]
    road_channels: tuple[str, ...]
    point_names: tuple[str, ...]
    point_body: tuple[int, ...]
    semi_active: tuple[SemiActive, ...]
    gravity: bool = False
    bump_stops: tuple[BumpStop, ...] = ()
    prescribed: str | None = None

    @property
    def n_bodies(self) -> int:
        return len(self.body_names)

    @property
    def n_dof(self) -> int:
        return 6 * len(self.body_names)

    @property
    def dofs(self) -> tuple[str, ...]:
        return tuple(f"{b}.{s}" for b in self.body_names for s in DOF_SUFFIXES)

    @property
    def input_channels(self) -> tuple[str, ...]:
        """The model's inputs, in the order of the simulation's input columns: ``road.<channel>``
        for each road channel, or the prescribed body's six accelerations (m/s², rad/s²)."""
        if self.prescribed is not None:
            return prescribed_channels(self.prescribed)
        return tuple(f"road.{c}" for c in self.road_channels)


@dataclasses.dataclass(frozen=True)
class Model:
    """A loaded model: static :attr:`topology`, parameter pytree :attr:`params` (NumPy float64),
    the file it came from, the parsed TOML document and the file's text (kept so a fitted model
    can be written back, its comments and layout with it)."""

    topology: Topology
    params: dict
    source: str
    document: dict = dataclasses.field(repr=False, compare=False)
    text: str | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def dofs(self) -> tuple[str, ...]:
        return self.topology.dofs

    def road_channel_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` (m), each (n_road,): where each road channel touches the ground (the mean
        ``at`` of the mounts on that channel), for road generation with wheelbase delays."""
        at = self.params["mount"]["at"]
        road = np.asarray(self.topology.mount_road)
        pos = np.array([at[road == i].mean(axis=0) for i in range(len(self.topology.road_channels))]).reshape(-1, 3)
        return pos[:, 0], pos[:, 1]

    def replace_params(self, params: dict) -> Model:
        """The same model with another parameter pytree (e.g. fitted values)."""
        return dataclasses.replace(self, params=params)
