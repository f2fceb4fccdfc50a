r"""Baseline semi-active damper controllers, pure JAX.

A :class:`Controller` is a pair of pure functions over a parameter pytree ``params``:
``init(params, n_dampers) -> state`` and ``apply(params, obs, state) -> (command, state)``, where
``obs`` is a :class:`vehjax.controller.Observation` (per damper, along its axis) and ``command`` the
damping coefficients (N s/m). Commands are held for one control step and clipped to each damper's
[min, max] by the simulator. Parameters are arrays, so a batch of gains is one ``vmap``. The
protocol, the observation and the passive law live in :mod:`vehjax.controller` (below the
simulator, which defaults to the passive law); this module re-exports :class:`Controller`,
:func:`passive` and :func:`passive_params` and holds every other law.

Sign convention (Karnopp): the damper's ``body`` end is the sprung side (the cab, velocity
:math:`\dot z_s` = ``obs.v_body``), its ``to`` end the unsprung side (the frame, :math:`\dot z_u` =
``obs.v_to``), and :math:`v = \dot z_s - \dot z_u` (``obs.v_rel``). The damper pushes the sprung
side with :math:`-c\,v`.

- passive: :math:`c = c_p`.
- skyhook, continuous (clipped): the force of a damper to the sky, :math:`-c_{sky}\dot z_s`, where
  the damper can make it: :math:`c = c_{sky}\dot z_s / v` if :math:`\dot z_s v > 0`, else
  :math:`c_{min}`; clipped to [min, max].
- skyhook, on–off: :math:`c_{max}` if :math:`\dot z_s v > 0`, else :math:`c_{min}`.
- groundhook: the force :math:`-c_{gnd}\dot z_u` on the unsprung side (which the damper pushes with
  :math:`+c\,v`): :math:`c = -c_{gnd}\dot z_u / v` if :math:`-\dot z_u v > 0`, else :math:`c_{min}`.
- hybrid: :math:`c = \alpha\,c_{sky}(\ldots) + (1-\alpha)\,c_{gnd}(\ldots)`, each term as above
  (zero where its condition fails), then clipped.
- skyhook with a passive floor: the continuous skyhook's coefficient, never below :math:`c_p`
  (``c_floor``): :math:`c = \max(c_p, c_{sky}\dot z_s / v)` if :math:`\dot z_s v > 0`, else
  :math:`c_p`; clipped.
- ADD, acceleration-driven damper (Savaresi et al., 2005), continuous: the force
  :math:`-k\,\ddot z_s` (k kg, ``k_add``) where the damper can make it: :math:`c = \max(c_p,
  k\ddot z_s / v)` if :math:`\ddot z_s v > 0`, else :math:`c_p` (``c_floor``); clipped. As k grows
  it becomes the two-state ADD (:math:`c_{max}` if :math:`\ddot z_s v > 0`).
- Mixed skyhook–ADD (Savaresi & Spelta, ASME JDSMC 129, 2007), two-state: with crossover
  :math:`\alpha` (rad/s), :math:`c_{high}` where :math:`\ddot z_s^2 \le \alpha^2 \dot z_s^2` and
  :math:`\dot z_s v > 0` (skyhook, below the crossover) or :math:`\ddot z_s^2 > \alpha^2 \dot
  z_s^2` and :math:`\ddot z_s v > 0` (ADD, above it), else :math:`c_{low}`; the paper's law has
  :math:`c_{low} = c_{min}`, :math:`c_{high} = c_{max}` (here tunable within them).
- alternating: :math:`c_{min}` and :math:`c_{max}` on alternate steps (a stress test of the
  discretisation, not a controller anyone would use).
- lqg (clipped optimal): the damper force an LQ regulator asks of an active actuator, made where
  the damper can make it (as skyhook does for its sky force), on the state a steady-state Kalman
  filter estimates from the dampers' own sensors: :func:`lqg_design` has the model and the cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .controller import Controller, passive, passive_params
from .model import Model
from .simulate import DEFAULT_DAMPER_LAG, Discrete, LinearSystem, system

_TINY = 1e-12  # m^2/s^2: guards c = F / v at v = 0 (the result is clipped to c_max there)


def _ratio(force_per_gain, v):
    """``force / v`` where the sign condition ``force * v > 0`` holds, else 0."""
    ok = force_per_gain * v > 0
    return jnp.where(ok, force_per_gain * v / (v * v + _TINY), 0.0)


def _skyhook(params, obs, state):
    c = params["c_sky"] * _ratio(obs.v_body, obs.v_rel)
    return jnp.where(obs.v_body * obs.v_rel > 0, c, obs.c_min), state


def _skyhook_onoff(params, obs, state):
    return jnp.where(obs.v_body * obs.v_rel > 0, obs.c_max, obs.c_min), state


def _groundhook(params, obs, state):
    c = params["c_gnd"] * _ratio(-obs.v_to, obs.v_rel)
    return jnp.where(-obs.v_to * obs.v_rel > 0, c, obs.c_min), state


def _hybrid(params, obs, state):
    alpha = params["alpha"]
    c = alpha * params["c_sky"] * _ratio(obs.v_body, obs.v_rel) + (1 - alpha) * params["c_gnd"] * _ratio(
        -obs.v_to, obs.v_rel
    )
    return jnp.maximum(c, obs.c_min), state


def _skyhook_floor(params, obs, state):
    c = params["c_sky"] * _ratio(obs.v_body, obs.v_rel)
    return jnp.maximum(c, params["c_floor"]), state


def _add(params, obs, state):
    c = params["k_add"] * _ratio(obs.a_body, obs.v_rel)
    return jnp.maximum(c, params["c_floor"]), state


def _sh_add(params, obs, state):
    sky = obs.a_body**2 <= params["alpha"] ** 2 * obs.v_body**2  # below the crossover: skyhook's condition
    on = jnp.where(sky, obs.v_body * obs.v_rel > 0, obs.a_body * obs.v_rel > 0)
    return jnp.where(on, params["c_high"], params["c_low"]), state


def _clip_force(f, v, c_min, c_max):
    """The coefficient that makes force ``f`` (N, resisting: ``f = c v``) at relative velocity v where
    a damper can (``f v > 0``), else ``c_min``; clipped to [min, max]."""
    return jnp.clip(jnp.where(f * v > 0, f * v / (v * v + _TINY), c_min), c_min, c_max)


def lqg_correct(params, obs, X, c):
    """The Kalman filter's measurement update: the estimate of X_k given the sensors of ``obs``
    (``X`` the prediction, ``c`` the coefficients it expects the dampers to have)."""
    y = jnp.concatenate([obs.a_body, obs.a_to, obs.d_rel, obs.v_rel])
    return X + params["L"] @ (y - params["Cy"] @ X - params["Dy"] @ ((c - params["c_nom"]) * obs.v_rel))


def lqg_command(params, obs, X, slopes=None):
    """The clipped-optimal command (N s/m) for the estimate X (:func:`lqg_correct`); with the
    road ``slopes`` (horizon, n_road) m/s of the coming steps known, and the design's preview
    gains ``params["Kw"]`` (:func:`preview_gains`), the force deviation adds their feedforward."""
    g = -params["K"] @ X
    if slopes is not None:
        g = g - jnp.einsum("jsr,jr->s", params["Kw"], slopes)
    return _clip_force(params["c_nom"] * obs.v_rel + g, obs.v_rel, obs.c_min, obs.c_max)


def lqg_predict(params, obs, X, c, command):
    """The Kalman filter's time update: ``(X, c)`` one step on, the dampers following ``command``
    through the design's lag (the force over the step taken at the lagged coefficient's mean)."""
    c_mean = command + (c - command) * params["lag_mean"]
    X = params["A"] @ X + params["B"] @ ((c_mean - params["c_nom"]) * obs.v_rel)
    return X, command + (c - command) * params["lag_decay"]


def _lqg(params, obs, state):
    X = lqg_correct(params, obs, *state)
    command = lqg_command(params, obs, X)
    return command, lqg_predict(params, obs, X, state[1], command)


def _lqg_init(params, n):
    return jnp.zeros(params["A"].shape[0], params["A"].dtype), jnp.asarray(params["c_nom"])


def _alternating(params, obs, state):
    return jnp.where(state % 2 == 0, obs.c_min, obs.c_max), state + 1


def skyhook() -> Controller:
    """Continuous clipped skyhook, ``params = {"c_sky": gain}`` (N s/m)."""
    return _SKYHOOK


def skyhook_onoff() -> Controller:
    """On–off skyhook, no parameters (``params = {}``)."""
    return _SKYHOOK_ONOFF


def groundhook() -> Controller:
    """Continuous clipped groundhook, ``params = {"c_gnd": gain}`` (N s/m)."""
    return _GROUNDHOOK


def hybrid() -> Controller:
    """Hybrid skyhook–groundhook, ``params = {"c_sky", "c_gnd", "alpha"}`` (alpha in [0, 1])."""
    return _HYBRID


def skyhook_floor() -> Controller:
    """Continuous skyhook over a passive floor, ``params = {"c_sky": gain, "c_floor": c_p}`` (N s/m)."""
    return _SKYHOOK_FLOOR


def add() -> Controller:
    """Continuous acceleration-driven damper, ``params = {"k_add": kg, "c_floor": c_p}`` (N s/m)."""
    return _ADD


def sh_add() -> Controller:
    """Mixed skyhook–ADD, ``params = {"alpha": rad/s, "c_low", "c_high"}`` (N s/m)."""
    return _SH_ADD


def lqg() -> Controller:
    """Clipped-optimal LQG, ``params = lqg_design(...)``; its state is the Kalman filter's estimate
    and the damper coefficients it expects (through the design's lag)."""
    return _LQG


def alternating() -> Controller:
    """c_min, c_max, c_min, … on successive steps (discretisation stress test)."""
    return _ALTERNATING


_PASSIVE = passive()  # vehjax.controller's: the same object, so BY_NAME["passive"] is control.passive()
_SKYHOOK = Controller("skyhook", _skyhook)
_SKYHOOK_ONOFF = Controller("skyhook_onoff", _skyhook_onoff)
_GROUNDHOOK = Controller("groundhook", _groundhook)
_HYBRID = Controller("hybrid", _hybrid)
_SKYHOOK_FLOOR = Controller("skyhook_floor", _skyhook_floor)
_ADD = Controller("add", _add)
_SH_ADD = Controller("sh_add", _sh_add)
_LQG = Controller("lqg", _lqg, init=_lqg_init)
_ALTERNATING = Controller("alternating", _alternating, init=lambda params, n: jnp.zeros((), jnp.int32), observes=False)

BY_NAME = {
    c.name: c
    for c in (
        _PASSIVE,
        _SKYHOOK,
        _SKYHOOK_ONOFF,
        _GROUNDHOOK,
        _HYBRID,
        _SKYHOOK_FLOOR,
        _ADD,
        _SH_ADD,
        _LQG,
        _ALTERNATING,
    )
}


def default_params(name: str, model: Model) -> dict:
    """Untuned but sensible gains: skyhook/groundhook gains at each damper's maximum (for ``lqg``,
    which needs the step and the point it minimises, :func:`lqg_default_params`)."""
    if name == "lqg":
        raise ValueError(
            "the lqg controller's parameters are a design for a step and a seat: "
            "use control.lqg_default_params(model, dt)"
        )
    c_min, c_max = model.params["semi_active"]["min"], model.params["semi_active"]["max"]
    return {
        "passive": passive_params(model),
        "skyhook": {"c_sky": c_max},
        "skyhook_onoff": {},
        "groundhook": {"c_gnd": c_max},
        "hybrid": {"c_sky": c_max, "c_gnd": c_max, "alpha": np.full_like(c_max, 0.5)},
        "skyhook_floor": {"c_sky": c_max, "c_floor": passive_params(model)["c"]},
        "add": {"k_add": c_max / (2 * np.pi * 1.5), "c_floor": passive_params(model)["c"]},
        "sh_add": {"alpha": np.full_like(c_max, 2 * np.pi * 3.0), "c_low": c_min, "c_high": c_max},
        "alternating": {},
    }[name]


def _cascade(filt):
    """One state space ``(A, B, C, D)`` of a discrete filter's sections in series; its state is the
    sections' states in order (``filter_step``'s ``state.reshape(-1)``)."""
    A, B, C, D = (np.asarray(a, np.float64) for a in (filt.A[0], filt.B[0][:, None], filt.C[0][None, :], filt.D[0]))
    D = np.array([[D]])
    for i in range(1, filt.A.shape[0]):
        Ai, Bi, Ci, Di = (
            np.asarray(a, np.float64) for a in (filt.A[i], filt.B[i][:, None], filt.C[i][None, :], filt.D[i])
        )
        A = np.block([[A, np.zeros((A.shape[0], 2))], [Bi @ C, Ai]])
        B, C, D = np.vstack([B, Bi * D]), np.hstack([Di * C, Ci]), Di * D
    return A, B, C, D


def lqg_model(sys: LinearSystem, disc: Discrete, dt: float, output_row, weighting, road_tau: float = 5.0) -> dict:
    r"""The discrete model the clipped-optimal design works on (float64 NumPy), with state

    .. math:: X_k = [x_k,\; u_k,\; \dot u_{k-1},\; z_k]

    (the simulator's state, the road under each tyre, the last road slope, the weighting filter's
    state after the output at :math:`t_k^-`), control :math:`g_k` (each semi-active damper's force
    beyond its nominal coefficient, N, held over the step) and disturbance :math:`w_k = \dot u_k`
    (the road slope of step k, white for an ISO 8608 road):

    .. math:: X_{k+1} = A X_k + B g_k + W w_k, \qquad
              y_k = C_y X_k + D_y g^-_k, \qquad e_{k+1} = H X_k + G g_k + J w_k

    with y the sensors at :math:`t_k^-` (the damper ends' accelerations, body then to, the strokes
    and stroke rates, :class:`vehjax.controller.Observation`; :math:`g^-_k` the force deviation just
    before the step) and e the costed outputs at :math:`t_{k+1}^-`: the weighted output
    (``weighting`` applied to ``output_row @ q̈``, m/s²) then the strokes (m). ``A`` is the
    simulator's exact step (:mod:`vehjax.simulate`) for a force deviation held over the step; the
    road height, a random walk no damper can regulate, leaks with time constant ``road_tau`` (s) so
    the Riccati equations have solutions. Returns ``A, B, W, Cy, Dy, H, G, J``."""
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    M_inv, K, C, Kr, Cr, b, l = (f64(a) for a in (sys.Minv, sys.K, sys.C, sys.Kr, sys.Cr, sys.b, sys.l))
    Phi, Gu0, Gu1, Gv, E0, E1 = (f64(a) for a in (disc.Phi, disc.Gu0, disc.Gu1, disc.Gv, disc.E0, disc.E1))
    n, ns, nr = M_inv.shape[0], b.shape[0], Kr.shape[1]
    Af, Bf, Cf, Df = _cascade(weighting)
    nf = Af.shape[0]
    N = 2 * n + 2 * nr + nf
    ix, iu, ip, iz = (
        slice(0, 2 * n),
        slice(2 * n, 2 * n + nr),
        slice(2 * n + nr, 2 * n + 2 * nr),
        slice(2 * n + 2 * nr, N),
    )
    leak = np.exp(-dt / road_tau)
    A, B, W = np.zeros((N, N)), np.zeros((N, ns)), np.zeros((N, nr))
    A[ix, ix], A[ix, iu], B[ix], W[ix] = Phi, Gu0 + Gu1, E0 + E1, Gv + dt * Gu1  # u_{k+1} = u_k + dt w_k
    A[iu, iu], W[iu] = leak * np.eye(nr), dt * np.eye(nr)
    W[ip] = np.eye(nr)
    acc_x, acc_u, acc_w, acc_g = np.hstack([-M_inv @ K, -M_inv @ C]), M_inv @ Kr, M_inv @ Cr, -M_inv @ b.T  # q̈ rows
    # the output at t_{k+1}^-: a = r q̈(x_{k+1}, u_{k+1}, w_k, g_k)
    r = f64(output_row)
    a_X = r @ acc_x @ A[ix]
    a_X[iu] += leak * (r @ acc_u)
    a_g = r @ acc_x @ B[ix] + r @ acc_g
    a_w = r @ acc_x @ W[ix] + dt * (r @ acc_u) + r @ acc_w
    A[iz, iz] = Af
    A[iz] += Bf @ a_X[None]
    B[iz], W[iz] = Bf @ a_g[None], Bf @ a_w[None]
    H = np.zeros((1 + ns, N))
    H[0] = Df[0, 0] * a_X  # e_0 = Cf z_k + Df a
    H[0, iz] += Cf[0]
    strokes = np.hstack([b, np.zeros_like(b)])
    H[1:] = strokes @ A[ix]
    H[1:, iu] -= leak * l
    G = np.vstack([Df[0, 0] * a_g[None], strokes @ B[ix]])
    J = np.vstack([Df[0, 0] * a_w[None], strokes @ W[ix] - dt * l])
    b_to = f64(sys.b_to)
    D_end = np.concatenate([b + b_to, b_to])  # damper_end_rows, in NumPy (float64 whatever JAX's precision)
    Cy, Dy = np.zeros((4 * ns, N)), np.zeros((4 * ns, ns))
    Cy[: 2 * ns, ix], Cy[: 2 * ns, iu], Cy[: 2 * ns, ip], Dy[: 2 * ns] = (
        D_end @ acc_x,
        D_end @ acc_u,
        D_end @ acc_w,
        D_end @ acc_g,
    )
    Cy[2 * ns : 3 * ns, :n], Cy[2 * ns : 3 * ns, iu] = b, -l
    Cy[3 * ns :, n : 2 * n], Cy[3 * ns :, ip] = b, -l
    return dict(A=A, B=B, W=W, Cy=Cy, Dy=Dy, H=H, G=G, J=J)


@dataclass(frozen=True, kw_only=True)
class LqgSettings:
    r"""The design settings of :func:`lqg_design` (keyword-only; ``output_scale`` and
    ``stroke_scale`` have no default).

    Regulator cost: the force deviations :math:`g_k` minimise

    .. math:: E\sum_k \gamma^k\Big[\big(e_{0}/s_a\big)^2 + \rho\sum_j \big(s_j/s_s\big)^2
              + r\sum_j \big(g_j/s_g\big)^2\Big]_{k}

    (e_0 the weighted output, s_j the strokes at :math:`t_{k+1}^-`; :math:`s_a` = ``output_scale``
    m/s², :math:`s_s` = ``stroke_scale`` m, :math:`s_g` = ``force_scale`` N, ρ = ``stroke_weight``,
    r = ``force_weight``, γ = ``discount``). The regulator's Riccati equation is solved on the model
    scaled by √γ, the filter's on the model scaled by √``estimator_scale`` (the truck's rigid-body
    modes, unreachable and unobservable at |z| = 1, need a factor below 1; the filter predicts with
    the unscaled model).

    Estimator noise: road slopes of r.m.s. ``road_slope_rms`` (m/s, per sample and tyre,
    independent) and sensor noise r.m.s. ``sensor_noise`` = (accelerations m/s², strokes m, stroke
    rates m/s). With road_slope_rms = 0.1 m/s and these sensors the filter estimates the cab's
    motion and the weighting filter's state well (within 10 % r.m.s. on class C, tests/test_lqg.py),
    the wheels, axles and the road itself roughly. Between samples the filter predicts through the
    damper's first-order lag ``damper_lag`` (s; the simulator's ``SimConfig.damper_lag``); the road
    height of :func:`lqg_model` leaks with time constant ``road_tau`` (s)."""

    output_scale: float  # m/s²: s_a, the weighted output's scale
    stroke_scale: float  # m: s_s, the strokes' scale
    stroke_weight: float = 0.3  # ρ (dimensionless): the strokes' weight
    force_weight: float = 0.3  # r (dimensionless): the force deviations' weight
    force_scale: float = 1000.0  # N: s_g, the force deviations' scale
    damper_lag: float = DEFAULT_DAMPER_LAG  # s: the dampers' first-order lag (0: none)
    road_slope_rms: float = 0.1  # m/s: r.m.s. road slope per sample and tyre (the filter's process noise)
    sensor_noise: tuple[float, float, float] = (0.01, 1e-4, 1e-3)  # r.m.s.: accelerations m/s², strokes m, rates m/s
    discount: float = 0.999  # γ (dimensionless, per step): the regulator's discount
    estimator_scale: float = 0.999  # dimensionless: the filter's Riccati equation is solved on √(this)·A
    road_tau: float = 5.0  # s: the leak time constant of the model's road height


def regulator(m: dict, settings: LqgSettings) -> dict:
    r"""The LQ regulator of :func:`lqg_design` on the model ``m`` of :func:`lqg_model`: the cost's
    scaled output maps :math:`e^s = H_s X + G_s g + J_s w` (:class:`LqgSettings`' scales and
    weights), :math:`Q = H_s^T H_s`, :math:`S = H_s^T G_s`, :math:`R = G_s^T G_s + r/s_g^2 I`, the
    discount γ, the Riccati solution P of the discounted problem (solved on :math:`\sqrt\gamma`
    (A, B)) and :math:`K = (R + \gamma B^T P B)^{-1}(S^T + \gamma B^T P A)`. Float64 NumPy."""
    from scipy.linalg import solve_discrete_are

    A, B, H, G, J = m["A"], m["B"], m["H"], m["G"], m["J"]
    ns = B.shape[1]
    stroke = math.sqrt(settings.stroke_weight) / settings.stroke_scale
    scale = np.concatenate([[1.0 / settings.output_scale], np.full(ns, stroke)])[:, None]
    Hs, Gs, Js = scale * H, scale * G, scale * J
    Q, S, R = Hs.T @ Hs, Hs.T @ Gs, Gs.T @ Gs + settings.force_weight / settings.force_scale**2 * np.eye(ns)
    # discounted problem = undiscounted on sqrt(gamma) (A, B): the rigid-body modes at |z| = 1
    gamma = settings.discount
    Ad, Bd = math.sqrt(gamma) * A, math.sqrt(gamma) * B
    P = solve_discrete_are(Ad, Bd, Q, R, s=S)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad + S.T)
    return dict(A=A, B=B, W=m["W"], Hs=Hs, Gs=Gs, Js=Js, R=R, P=P, K=K, gamma=gamma)


def preview_gains(reg: dict, horizon: int) -> np.ndarray:
    r"""Feedforward gains :math:`K^w_j` (horizon, ns, n_road) of the LQ regulator ``reg``
    (:func:`regulator`) for a known disturbance sequence, preview control in the sense of
    Tomizuka (1975): with the road slopes :math:`w_k, …, w_{k+N-1}` known (and those beyond
    taken as their mean, 0),

    .. math:: g_k = -K X_k - \sum_{j=0}^{N-1} K^w_j w_{k+j},

    :math:`K^w_0 = M^{-1}(G_s^T J_s + \gamma B^T P W)`,
    :math:`K^w_j = \gamma M^{-1} B^T (\gamma A_c^T)^{j-1} F` for j ≥ 1, with
    :math:`M = R + \gamma B^T P B`, :math:`A_c = A - BK` and
    :math:`F = (H_s - G_s K)^T J_s + \gamma A_c^T P W`: the minimiser of the discounted cost
    :math:`\sum_k \gamma^k (\|e^s_{k+1}\|^2 + r\|g_k/s_g\|^2)` given the sequence (its value
    function's linear term :math:`s_k = \gamma A_c^T s_{k+1} + F w_k`). Float64 NumPy."""
    A, B, W, K, P, g = reg["A"], reg["B"], reg["W"], reg["K"], reg["P"], reg["gamma"]
    Hs, Gs, Js, R = reg["Hs"], reg["Gs"], reg["Js"], reg["R"]
    M = R + g * B.T @ P @ B
    Ac = A - B @ K
    F = (Hs - Gs @ K).T @ Js + g * Ac.T @ P @ W
    out = np.zeros((horizon, B.shape[1], W.shape[1]))
    if horizon:
        out[0] = np.linalg.solve(M, Gs.T @ Js + g * B.T @ P @ W)
    left = np.linalg.solve(M, g * B.T)  # γ M⁻¹ Bᵀ
    for j in range(1, horizon):
        out[j] = left @ F
        F = g * Ac.T @ F
    return out


def lqg_design(
    sys: LinearSystem, disc: Discrete, dt: float, output_row, weighting, settings: LqgSettings, preview_steps: int = 0
) -> dict:
    r"""Parameters of the clipped-optimal :func:`lqg` controller (float64 NumPy; cast them for a
    float32 rollout), on the model of :func:`lqg_model`, for the cost and noise of ``settings``
    (:class:`LqgSettings`).

    Regulator: the force deviations :math:`g_k = -K\hat X_k` minimising the discounted cost of
    :class:`LqgSettings` for an active actuator, from the discrete Riccati equation. The damper
    makes the force :math:`\bar c_j v_j + g_j` where it can (the sign of v), with the coefficient
    clipped to its range: "clipped optimal".
    Estimator: the steady-state Kalman filter (filter form: the estimate of :math:`X_k` given
    :math:`y_k`) for the road-slope and sensor noise of :class:`LqgSettings`. Between samples it
    predicts with the force the damper made over the step, through the damper's first-order lag
    (the coefficient's mean over the step).

    The design ignores that the rear tyres meet the front tyres' road later (a preview a
    controller could use: :func:`preview_gains`), and the regulator ignores the damper lag: it
    takes the force it asks for as acting from the start of the step. ``preview_steps`` > 0 adds
    ``Kw``, the :func:`preview_gains` of that many steps (for :func:`lqg_command`'s ``slopes``)."""
    from scipy.linalg import solve_discrete_are

    m = lqg_model(sys, disc, dt, output_row, weighting, settings.road_tau)
    A, W, Cy = m["A"], m["W"], m["Cy"]
    reg = regulator(m, settings)
    K, ns = reg["K"], m["B"].shape[1]
    na, nd, nv = settings.sensor_noise
    Rn = np.diag(np.concatenate([np.full(2 * ns, na), np.full(ns, nd), np.full(ns, nv)]) ** 2)
    Ae = math.sqrt(settings.estimator_scale) * A
    Pe = solve_discrete_are(Ae.T, Cy.T, settings.road_slope_rms**2 * W @ W.T, Rn)
    L = Pe @ Cy.T @ np.linalg.inv(Cy @ Pe @ Cy.T + Rn)
    lag = settings.damper_lag
    decay = math.exp(-dt / lag) if lag > 0 else 0.0
    mean = lag / dt * (1 - decay) if lag > 0 else 0.0
    out = dict(
        A=A,
        B=m["B"],
        K=K,
        L=L,
        Cy=Cy,
        Dy=m["Dy"],
        c_nom=np.asarray(sys.c_nom, np.float64),
        lag_decay=np.float64(decay),
        lag_mean=np.float64(mean),
    )
    if preview_steps > 0:
        out["Kw"] = preview_gains(reg, preview_steps)
    return out


def lqg_default_params(
    model: Model,
    dt: float,
    damper_lag: float = DEFAULT_DAMPER_LAG,
    seat: str = "driver_seat",
    stroke_limit: float = 0.05,
    output_scale: float = 1.0,
    preview_steps: int = 0,
    **weights,
) -> dict:
    """:func:`lqg_design` for a model file at step ``dt`` (s): minimising the Wk-weighted vertical
    acceleration of point ``seat`` (per ``output_scale`` m/s²) and the semi-active strokes (per
    ``stroke_limit``, m), with the cost weights tuned on CabRide's roads (stroke 0.8, force 0.2).
    ``weights``: other :class:`LqgSettings` fields by keyword (``stroke_weight=``, ``force_weight=``,
    ``discount=``, ...), overriding those; ``preview_steps``: :func:`lqg_design`'s. Float64 arrays."""
    from . import comfort

    topo = model.topology
    if seat not in topo.point_names:
        raise ValueError(
            f"{model.source}: the LQG controller minimises the acceleration of a point named '{seat}'; the model has "
            f"{', '.join(topo.point_names) or 'no points'}"
        )
    if not topo.semi_active or not topo.road_channels:
        raise ValueError(f"{model.source}: the LQG controller needs semi-active dampers and road channels")
    settings = LqgSettings(
        output_scale=output_scale,
        stroke_scale=stroke_limit,
        damper_lag=damper_lag,
        **{"stroke_weight": 0.8, "force_weight": 0.2, **weights},
    )
    import jax

    with jax.enable_x64(True):
        sys, disc = system(model, dt)
        row = np.asarray(sys.P[topo.point_names.index(seat), 2])
        return lqg_design(sys, disc, dt, row, comfort.design_discrete("Wk", dt), settings, preview_steps)
