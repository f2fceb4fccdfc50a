r"""Time-domain simulation: exact discretisation, ``lax.scan``, semi-active dampers, batched.

State :math:`x = [q, \dot q]` (2n). Road channels :math:`u(t)` (vertical displacement of each
tyre's ground end, m) are sampled at :math:`t_k = k\,dt` and linearly interpolated between samples
(first-order hold): over step k the road velocity is :math:`\dot u_k = (u_{k+1} - u_k)/dt`.

Semi-active damper *j* acts along one local axis of its mount with relative velocity
:math:`v_j = b_j^T\dot q - l_j^T\dot u` (``body`` end minus ``to`` end; :math:`l_j` is non-zero only
on a road mount) and force :math:`f_j = c_j v_j` (resisting: :math:`-b_j f_j` on the DOFs). Its
coefficient :math:`c_j` is the command of the controller, clipped to ``[min, max]`` and held over
one step, optionally through a first-order lag :math:`\tau\dot c = c_{cmd} - c`.

Discretisation. With every damper at its nominal coefficient :math:`\bar c_j` (the model file's
passive setting) the model is linear time-invariant,

.. math::  \dot x = A x + B_u u + B_v \dot u + E\,g, \qquad g_j = (c_j - \bar c_j)\,v_j,

and the Van Loan blocks (computed as φ-functions of A dt, :func:`phi_functions`) give :math:`\Phi = e^{A\,dt}`,
:math:`\Gamma_0 = \int_0^{dt} e^{A s}ds`, :math:`\Gamma_1 = \tfrac{1}{dt}\int_0^{dt} e^{A(dt-s)}s\,ds`.
The road enters exactly (it *is* piecewise linear). The damper deviation g is taken as linear
over the step between its values at both ends, the end value implicit:

.. math::  x_{k+1} = \Phi x_k + (\Gamma_0-\Gamma_1)(B_u u_k + E g_k^+)
           + \Gamma_1 (B_u u_{k+1} + E g_{k+1}^-) + \Gamma_0 B_v \dot u_k,

solved through an ns × ns system per step. This is exact for the passive setting (g = 0) and
second-order accurate and unconditionally stable for any coefficients in the ranges; the damper
lag :math:`c_{k+1} = c_{cmd} + (c_k - c_{cmd})e^{-dt/\tau}` is exact.

Outputs at :math:`t_k` are evaluated just after the sample (:math:`t_k^+`: the road slope and damper
coefficient of step k; the last sample uses the last step's). Sensors seen by the controller at
step k are those before its command (:math:`t_k^-`), as a real controller samples them.

Everything is pure JAX: ``jit``, ``vmap`` over (parameters, roads, controller parameters), and
``grad`` through the scan with respect to every model parameter.
"""

# The package's modules, each one idea, from the bottom up (each imports only those above it):
#   _system      the continuous-time system of a model (LinearSystem)
#   _discretize  its exact discretisation at dt (Discrete; the φ-functions, balancing)
#   _linalg      small products and solves that fuse under vmap
#   _config      settings and carried state (SimConfig, SimState); the damper lag
#   _dynamics    what the EOM give at a state: accelerations, stop forces, the sensors
#   _contact     the bump stops' sub-stepped step and its Newton contact solve (with its JVP rule)
#   _step        one step: the stacked step maps and the dampers' implicit solve
#   _rollout     the rollout under a controller; the open loop, with its JVP rule
#   _outputs     output channels, and simulate() of a model file
# Everything public is imported here; the modules themselves are private.

from ..controller import Observation
from ._config import (
    DEFAULT_DAMPER_LAG,
    DEFAULT_VELOCITY_TAU,
    SimConfig,
    SimState,
    damper_coefficients,
    initial_state,
    leaky_integral_step,
)
from ._contact import (
    STOP_NEWTON_ITERATIONS,
    StopMatrices,
    _stop_solve,  # noqa: F401 (read as vehjax.simulate._stop_solve by tests/test_bumpstop_sim.py)
    stop_matrices,
)
from ._discretize import (
    STOP_SUBSTEPS,
    Discrete,
    balance,
    discrete_system,
    discretize,
    discretize_step,
    phi_functions,
    system,
)
from ._dynamics import accelerations, damper_end_accelerations, damper_end_rows, observe, stop_forces
from ._outputs import (
    OutputMap,
    output_map,
    output_names,
    outputs,
    simulate,
    stop_contacts,
    trajectory_accelerations,
)
from ._rollout import Trajectory, rollout, rollout_from
from ._step import StepMatrices, step, step_matrices
from ._system import LinearSystem, linear_system, prescribed_inputs

__all__ = [
    # the system and its discretisation
    "LinearSystem",
    "linear_system",
    "prescribed_inputs",
    "Discrete",
    "discretize",
    "discretize_step",
    "discrete_system",
    "system",
    "balance",
    "phi_functions",
    # settings, state, stepping
    "DEFAULT_DAMPER_LAG",
    "DEFAULT_VELOCITY_TAU",
    "SimConfig",
    "SimState",
    "Observation",
    "initial_state",
    "accelerations",
    "damper_coefficients",
    "damper_end_accelerations",
    "damper_end_rows",
    "leaky_integral_step",
    "observe",
    "stop_forces",
    "StepMatrices",
    "step_matrices",
    "step",
    # bump stops
    "STOP_NEWTON_ITERATIONS",
    "STOP_SUBSTEPS",
    "StopMatrices",
    "stop_matrices",
    # rollout and outputs
    "Trajectory",
    "rollout",
    "rollout_from",
    "OutputMap",
    "output_map",
    "output_names",
    "outputs",
    "trajectory_accelerations",
    "simulate",
    "stop_contacts",
]
