"""Make the road-test example: ``python examples/roadtest_truck48/make_example.py`` (from the repo);
``... make_example.py compare FITTED.toml`` prints a fitted model's errors against the truth;
``... make_example.py coverage [N]`` fits N noise draws of the record (one batch; minutes) and
prints how often each 95 % interval holds the true value.

The measured truck is truck48 with its stops and a 250 kg payload in the cab (0.1 m forward,
0.35 m left, 1.9 m up: luggage and a co-driver; ``vehjax.fleet``'s payload rule, which also moves
the cab stops' clearances by the payload's static stroke), on an ISO 8608 class-C road at 60 km/h
(seed 3), simulated at 0.5 ms and sampled every 2.5 ms. The record holds what a ride engineer
measures on a test road: three-axis accelerometers on the frame at the four cab-mount bases, on
the cab at the four mount tops, and the seat's vertical, each with white noise of 3 % of its
r.m.s.; no road. The model file the fit starts from is truck48's cab on its prescribed frame with
the mounts' vertical stiffness and damping, the cab's mass and the stops' clearances 30-50 % off,
and the cab's centre of gravity where it is unloaded. ``cab_on_frame_true.toml`` holds the true
values, for comparison."""

from pathlib import Path

import jax
import numpy as np

import vehjax
from vehjax import fleet, sysid
from vehjax import road as road_mod
from vehjax.data import write_csv
from vehjax.prescribed import substructure
from vehjax.simulate import SimConfig, simulate

HERE = Path(__file__).parent
PAYLOAD = {"body": "cab", "mass": [250.0, 250.0], "x": [0.1, 0.1], "y": [0.35, 0.35], "z": [1.9, 1.9]}
DT, EVERY, DURATION = 5e-4, 5, 8.0
CORNERS = ("FL", "FR", "RL", "RR")
CHANNELS = (
    [f"frame_at_{c}.a{ax}" for c in CORNERS for ax in "xyz"]
    + [f"cab_at_{c}.a{ax}" for c in CORNERS for ax in "xyz"]
    + ["driver_seat.az"]
)
# the start: each value times its factor (30-50 % off either way)
OFF = {"stiffness": (1.4, 0.65, 1.3, 0.6), "damping": (0.6, 1.45, 0.7, 1.35), "clearance": (0.6, 0.7, 0.65, 0.55)}
MASS_OFF = 0.7


def loaded_truck() -> vehjax.Model:
    truck = vehjax.load_model("truck48")
    payload = fleet.resolve({"payload": {**PAYLOAD, "size": [0.8, 0.6, 0.5]}}, truck, "payload")
    return fleet.truck_model(payload, truck, np.asarray(payload.lo), name="truck48_loaded")


def response(truck: vehjax.Model, seed: int = 3, duration: float = DURATION) -> np.ndarray:
    """The record's channels without noise: ``truck`` on the road of ``seed``, sampled."""
    n = int(round(duration / DT))
    x, y = truck.road_channel_positions()
    with jax.enable_x64(True):
        u = np.asarray(road_mod.iso8608_channels(jax.random.PRNGKey(seed), "C", 60 / 3.6, DT, n, x, y))
    names, out = simulate(truck, u, config=SimConfig(dt=DT))
    return out[::EVERY, [list(names).index(c) for c in CHANNELS]]


def record(clean: np.ndarray, noise_seed: int = 3, noise: float = 0.03):
    """``(columns, values)``: the measured record (the module docstring's) of a :func:`response`."""
    rng = np.random.default_rng(noise_seed)
    out = clean + rng.normal(size=clean.shape) * noise * np.sqrt(np.mean(clean**2, axis=0))
    t = DT * EVERY * np.arange(out.shape[0])
    return ["t", *CHANNELS], np.column_stack([t, out])


def start_model(truck: vehjax.Model) -> vehjax.Model:
    """The cab on its prescribed frame, as the fit starts: the unloaded cab, the mounts and stops off."""
    cab = substructure(vehjax.load_model("truck48"), ["cab"], "frame")
    values = {"cab.mass": MASS_OFF * float(truck.params["body"]["mass"][0])}
    for j, c in enumerate(CORNERS):
        mount = f"cab_{c}"
        k = cab.topology.mount_names.index(mount)
        values[f"{mount}.stiffness.z"] = OFF["stiffness"][j] * float(cab.params["mount"]["stiffness"][k, 2])
        values[f"{mount}.damping.z"] = OFF["damping"][j] * float(cab.params["mount"]["damping"][k, 2])
        values[f"{mount}.bump_stop.clearance.compression"] = OFF["clearance"][j] * float(
            truck.params["bump_stop"]["compression"][j]
        )
    return sysid.set_parameters(cab, values)


def compare(path) -> None:
    """Each fitted value of the model file ``path`` (its ``fitted`` marks' parameters: the cab's
    mounts, mass, centre of gravity, inertia and stop clearances) against the true one."""
    fitted, true = vehjax.load_model(path), vehjax.load_model(HERE / "cab_on_frame_true.toml")
    start = vehjax.load_model(HERE / "cab_on_frame.toml")
    print(f"{'parameter':<42} {'start':>10} {'fitted':>10} {'true':>10}  error")
    for name in sysid.parameter_names(fitted.topology):
        (p,) = sysid.parameters.lookup(fitted.topology, [name])
        v0, v, t = (sysid.parameters.value(m.params, p) for m in (start, fitted, true))
        if v == v0:
            continue
        print(f"{name:<42} {v0:10.5g} {v:10.5g} {t:10.5g}  {sysid.parameters.change_text(p, v, t)}")


FREE = [
    "cab_*.stiffness.z",
    "cab_*.damping.z",
    "cab.mass",
    "cab.cg",
    "cab.inertia",
    "cab.inertia_product",
    "cab_*.bump_stop.clearance.compression",
]


def coverage(n_draws: int) -> None:
    """The record's response with ``n_draws`` noise draws (seeds 100, 101, ...), fitted from the
    start in one batch: each parameter's largest error and how often its interval holds the truth."""
    truck = loaded_truck()
    true, start = substructure(truck, ["cab"], "frame"), start_model(truck)
    clean = response(truck)
    results = sysid.fit_batch(start, [record(clean, noise_seed=100 + k) for k in range(n_draws)], FREE)
    plist = sysid.parameters.lookup(start.topology, results[0].names)
    truth = np.array([sysid.parameters.value(true.params, p) for p in plist])
    values, ci = np.array([r.value for r in results]), np.array([r.ci95 for r in results])
    inside = (ci[..., 0] <= truth) & (truth <= ci[..., 1])
    print(f"{n_draws} draws, {sum(r.converged for r in results)} converged")
    print(f"{'parameter':<42} {'largest error':>14}  interval holds the truth")
    for k, p in enumerate(plist):
        err = values[:, k] - truth[k] if p.linear else values[:, k] / truth[k] - 1
        text = sysid.parameters.change_text(p, values[np.argmax(np.abs(err)), k], truth[k])
        print(f"{p.name:<42} {text:>14}  {int(inside[:, k].sum())} of {n_draws}")
    mounts = [k for k, p in enumerate(plist) if p.leaf in ("stiffness", "damping")]
    print(f"the mounts' intervals: {int(inside[:, mounts].sum())} of {inside[:, mounts].size}")


def main() -> None:
    import sys

    if sys.argv[1:2] == ["compare"]:
        return compare(sys.argv[2])
    if sys.argv[1:2] == ["coverage"]:
        return coverage(int(sys.argv[2]) if len(sys.argv) > 2 else 10)
    truck = loaded_truck()
    vehjax.write_model(HERE / "truck48_loaded.toml", truck, comment=__doc__.split("\n\n")[1])
    vehjax.write_model(HERE / "cab_on_frame_true.toml", substructure(truck, ["cab"], "frame"))
    vehjax.write_model(HERE / "cab_on_frame.toml", start_model(truck))
    columns, values = record(response(truck))
    write_csv(HERE / "roadtest.csv", columns, values)


if __name__ == "__main__":
    main()
