"""The semi-active comfort laws added for the benchmark's classical rows (skyhook over a passive
floor, ADD, Mixed skyhook-ADD) against their rules as the papers state them, written here
point by point in plain Python, and against the laws they reduce to."""

import jax.numpy as jnp
import numpy as np
import pytest

from vehjax import control
from vehjax.controller import Observation

C_MIN, C_MAX = 200.0, 8000.0


def observations(n=400, seed=0):
    """Random sensor readings of ``n`` dampers: velocities ±0.5 m/s, accelerations ±5 m/s²."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-0.5, 0.5, (3, n))
    a = rng.uniform(-5.0, 5.0, (2, n))
    obs = Observation(
        d_rel=jnp.zeros(n),
        v_rel=jnp.asarray(v[0] - v[1]),
        v_body=jnp.asarray(v[0]),
        v_to=jnp.asarray(v[1]),
        a_body=jnp.asarray(a[0]),
        a_to=jnp.asarray(a[1]),
        c_min=jnp.full(n, C_MIN),
        c_max=jnp.full(n, C_MAX),
    )
    return obs


def command(name, params, obs):
    c, _ = control.BY_NAME[name].apply({k: jnp.asarray(v) for k, v in params.items()}, obs, ())
    return np.clip(np.asarray(c), C_MIN, C_MAX)  # as the simulator applies it


def rule(name, params, vs, vu, a):
    """One damper's coefficient by the law's rule (``vs`` sprung velocity, ``vu`` unsprung, ``a``
    sprung acceleration), clipped to the damper's range."""
    vr = vs - vu
    if name == "skyhook_floor":  # Karnopp's skyhook, never softer than the floor
        c = max(params["c_floor"], params["c_sky"] * vs / vr) if vs * vr > 0 else params["c_floor"]
    elif name == "add":  # Savaresi et al. 2005: the force -k a, where a damper can make it
        c = max(params["c_floor"], params["k_add"] * a / vr) if a * vr > 0 else params["c_floor"]
    elif name == "sh_add":  # Savaresi & Spelta 2007, eq. of the mixed law
        if a * a - params["alpha"] ** 2 * vs * vs <= 0:
            on = vs * vr > 0
        else:
            on = a * vr > 0
        c = params["c_high"] if on else params["c_low"]
    return min(max(c, C_MIN), C_MAX)


CASES = {
    "skyhook_floor": {"c_sky": 3000.0, "c_floor": 1500.0},
    "add": {"k_add": 400.0, "c_floor": 900.0},
    "sh_add": {"alpha": 2 * np.pi * 2.0, "c_low": 500.0, "c_high": 7000.0},
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_law_follows_its_papers_rule_damper_by_damper(name):
    obs = observations()
    got = command(name, CASES[name], obs)
    want = [
        rule(name, CASES[name], float(vs), float(vu), float(a))
        for vs, vu, a in zip(np.asarray(obs.v_body), np.asarray(obs.v_to), np.asarray(obs.a_body))
    ]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    # the readings reach every branch of the rule: both values and a continuum between them, or
    # (the two-state law) both regimes, each on and off
    if name == "sh_add":
        add_regime = np.asarray(obs.a_body**2 > CASES[name]["alpha"] ** 2 * obs.v_body**2)
        for regime in (add_regime, ~add_regime):
            assert len(set(got[regime])) == 2
    else:
        assert len(set(np.round(got, 3))) > 10 and {CASES[name]["c_floor"], C_MAX} <= set(np.round(got, 3))


def test_limits_of_the_laws_are_the_laws_they_become():
    obs = observations(seed=1)
    onoff = command("skyhook_onoff", {}, obs)
    # Mixed SH-ADD with an infinite crossover is on/off skyhook, with a zero one two-state ADD
    np.testing.assert_allclose(command("sh_add", {"alpha": 1e9, "c_low": C_MIN, "c_high": C_MAX}, obs), onoff)
    two_state_add = np.where(np.asarray(obs.a_body * obs.v_rel) > 0, C_MAX, C_MIN)
    np.testing.assert_allclose(command("sh_add", {"alpha": 0.0, "c_low": C_MIN, "c_high": C_MAX}, obs), two_state_add)
    # ADD's continuous law saturates to the two-state one as its gain grows
    np.testing.assert_allclose(command("add", {"k_add": 1e9, "c_floor": C_MIN}, obs), two_state_add)
    # skyhook over a floor at the damper's minimum is skyhook
    sky = command("skyhook", {"c_sky": 3000.0}, obs)
    np.testing.assert_allclose(command("skyhook_floor", {"c_sky": 3000.0, "c_floor": C_MIN}, obs), sky, rtol=1e-6)
