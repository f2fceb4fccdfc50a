"""The steady-state Kalman filter that ``observation="estimated"`` and the LQG action kinds read
(``EnvState.estimate``): initialised at the reset, predicted through each step with the damping
commanded, corrected with the sensors."""

from __future__ import annotations

from vehjax import control

from ._sensors import sensors


def _estimate_correct(spec, params, state, prediction):
    """The Kalman filter's estimate of X_k given the sensors at t_k⁻ (from ``prediction`` = (X, c))."""
    return (control.lqg_correct(params.lqg, sensors(spec, params, state), *prediction), prediction[1])


def estimate_init(spec, params, state):
    return _estimate_correct(spec, params, state, control.lqg().init(params.lqg, spec.n_dampers))


def estimate_update(spec, params, old, new, command):
    """Predict through the step with the commanded damping (from the sensors the estimate was
    corrected with, at the old state), then correct with the new sensors."""
    X, c = control.lqg_predict(params.lqg, sensors(spec, params, old), *old.estimate, command)
    return _estimate_correct(spec, params, new, (X, c))
