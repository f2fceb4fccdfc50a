"""Gymnasium environments of vehjax. Importing this package registers:

- ``CabRide-v0``: the truck48 preset, noiseless sensors (every option off; kwargs turn them on);
- ``CabRideFleet-v0``: a truck per episode from truck48's default fleet (payload empty to fully
  laden, tolerances and wear: ``vehjax/presets/fleets/truck48.toml``) with MEMS sensor noise
  (:data:`VARIANTS` gives the kwargs; :mod:`envs.core` the noise and its sources);
- ``CabRidePreview-v0``: the fleet with road preview, the heights 0.5-10 m ahead of each front
  tyre (:data:`PREVIEW_POINTS`) with 3 mm of noise.

>>> import gymnasium as gym, envs
>>> env = gym.make("CabRide-v0")                      # or gym.make("envs:CabRide-v0")
>>> vec = gym.make_vec("CabRideFleet-v0", num_envs=256)    # one jitted, vmapped step for all 256
"""

from vehjax.extras import needs_extra

with needs_extra("train", "the CabRide environments need gymnasium"):
    from gymnasium.envs.registration import register, registry

from . import core
from .cabride import CabRideEnv, CabRideVectorEnv
from .core import CabRideConfig

SENSOR_NOISE = {
    "accel_noise": core.MEMS_NOISE_DENSITY,
    "accel_bias": core.MEMS_BIAS,
    "stroke_noise": core.STROKE_NOISE,
}
PREVIEW_POINTS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)  # m ahead of the front tyres
VARIANTS = {  # id -> its kwargs (a user's kwargs override them)
    "CabRide-v0": {},
    "CabRideFleet-v0": {"fleet": "default", **SENSOR_NOISE},
    "CabRidePreview-v0": {"fleet": "default", **SENSOR_NOISE, "preview": PREVIEW_POINTS, "preview_noise": 3e-3},
}

for _id, _kwargs in VARIANTS.items():
    if _id not in registry:
        register(
            id=_id,
            entry_point="envs.cabride:CabRideEnv",
            vector_entry_point="envs.cabride:CabRideVectorEnv",
            kwargs=dict(_kwargs),
        )

__all__ = ["VARIANTS", "CabRideConfig", "CabRideEnv", "CabRideVectorEnv"]
