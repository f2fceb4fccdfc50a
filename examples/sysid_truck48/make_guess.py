"""Write truck48_guess.toml: the truck48 preset without its bump stops, with its four cab mounts' vertical stiffness and
damping 50 % off (up or down), the "guesses" that `vehjax fit` starts from."""

from pathlib import Path

import vehjax
from vehjax import sysid

FACTORS = {  # (stiffness.z, damping.z) multipliers per cab mount
    "cab_FL": (1.5, 0.5),
    "cab_FR": (0.5, 1.5),
    "cab_RL": (0.5, 1.5),
    "cab_RR": (1.5, 0.5),
}

truth = vehjax.without_bump_stops(vehjax.load_model("truck48"))  # truck48_linear.toml
values = {}
for mount, (fk, fc) in FACTORS.items():
    i = truth.topology.mount_names.index(mount)
    values[f"{mount}.stiffness.z"] = fk * float(truth.params["mount"]["stiffness"][i, 2])
    values[f"{mount}.damping.z"] = fc * float(truth.params["mount"]["damping"][i, 2])
guess = sysid.set_parameters(truth, values)
guess.document["description"] = "truck48 with guessed cab mounts: vertical stiffness and damping 50 % off"
vehjax.write_model(
    Path(__file__).with_name("truck48_guess.toml"),
    guess,
    comment="truck48 (vehjax preset) with the cab mounts' vertical stiffness and damping 50 % off:\n"
    "the starting point of the system-identification example (make_example.sh).",
)
