r"""The statistics of a fit at its optimum: covariance, standard errors, identifiability.

Uncertainty, in :math:`\theta = \log p` (columns of :math:`J_\theta`, the Jacobian of the
normalised residuals per log p): the covariance is the sandwich
:math:`(J^TJ)^{-1} J^T \hat\Sigma J (J^TJ)^{-1}` with :math:`\hat\Sigma` the residual variance of
each channel (dof-corrected, m/(m − n_p)), which is :math:`s^2 (J^TJ)^{-1}` when every channel is
equally noisy relative to its r.m.s. and stays right when one is noisier. Standard errors in
parameter units are :math:`p\,\mathrm{se}(\theta)` (delta method); the 95 % interval is
:math:`p\,e^{\pm 1.96\,\mathrm{se}(\theta)}` (positive, as the parametrisation). This assumes white
measurement noise and a model that can reproduce the data: residuals correlated in time give a
warning (:mod:`vehjax.sysid.fitting`).

Noisy inputs (a prescribed body's motion from accelerometers,
:func:`vehjax.prescribed.motion_noise`): the residuals carry the model's response :math:`-G n_u`
to the input noise, correlated in time and across channels, which the per-channel variance misses
(its intervals are far too narrow where the inputs are about as noisy as the outputs). With the
two terms of :func:`vehjax.sysid.problem.input_noise_terms`, the middle of the sandwich becomes
:math:`J^T \hat\Sigma_y J + \sum_t K_t \Sigma_u K_t^T`, where :math:`\hat\Sigma_y` is each
channel's residual variance less its input-noise part and :math:`K = G^T J`: the first-order
covariance of the errors-in-variables estimate.

Identifiability. With the columns of :math:`J_\theta` scaled to unit norm, singular values below
:data:`RCOND` (``1e-7``) of the largest are directions the data do not see: a parameter whose
column is below :data:`DEAD_SENSITIVITY` (``1e-8``) of the largest (no channel responds to it), or
with weight in such a direction (only a combination with others is seen), is *not identifiable*:
its standard error is infinite and its interval unbounded. A parameter whose relative standard
error exceeds ``max_rse`` (50 % by default) is reported as not identifiable from these data too.
The Levenberg–Marquardt step (:mod:`vehjax.sysid.lm`) leaves out the same directions.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

Z95 = 1.959963984540054  # two-sided 95 % normal quantile
DEAD_SENSITIVITY = 1e-8  # a column of J (per log p) this small against the largest: no response
RCOND = 1e-7  # singular values of the unit-column J below this fraction of the largest: not seen


class Uncertainty(NamedTuple):
    """Per parameter (in θ = log p): ``se`` (standard error, inf where ``lost``), ``corr``
    (correlation matrix, NaN rows and columns where lost), ``lost`` (not identifiable), ``dead``
    (no channel responds), ``weak`` (relative standard error above ``max_rse``); ``null``: the
    directions the data do not see (rows, in the unit-column coordinates)."""

    se: np.ndarray
    corr: np.ndarray
    lost: np.ndarray
    dead: np.ndarray
    weak: np.ndarray
    null: np.ndarray


def log_uncertainty(
    J_theta, r, channels_of_residual, n_channels, max_rse, natural_scale=1.0, input_noise=None
) -> Uncertainty:
    """The :class:`Uncertainty` of θ = log p from the Jacobian ``J_theta`` (m, p) and residuals
    ``r`` (m,) at the optimum; ``channels_of_residual`` (m,) is the measured channel (0 …
    ``n_channels`` − 1) of each residual. ``weak`` compares se with ``max_rse`` times
    ``natural_scale`` (per parameter: 1 for θ = log p, a linear parameter's own scale).
    ``input_noise``: the :class:`vehjax.sysid.problem.InputNoise` where the inputs are noisy (the
    module docstring), None where they are exact."""
    m, p = J_theta.shape
    norms = np.linalg.norm(J_theta, axis=0)
    top = norms.max() if norms.size else 0.0
    dead = norms <= DEAD_SENSITIVITY * max(top, 1e-300)
    Jn = J_theta / np.where(dead, 1.0, norms)
    Jn[:, dead] = 0.0
    U, S, Vt = np.linalg.svd(Jn, full_matrices=False)
    keep = S > RCOND * (S.max() if S.size else 0.0)
    null = Vt[~keep]  # directions the data do not see
    lost = dead | (np.sqrt(np.sum(null**2, axis=0)) > 0.1)
    # sandwich covariance in the scaled coordinates, on the identified subspace
    Sinv = np.where(keep, 1.0 / np.where(keep, S, 1.0), 0.0)
    A = Vt.T * Sinv  # (p, k): (Jn^T Jn)^+ Jn^T = A @ U.T
    dof_scale = m / max(m - p, 1)
    var_c = np.array([np.mean(r[channels_of_residual == c] ** 2) for c in range(n_channels)]) * dof_scale
    scale = np.where(dead, 1.0, norms)
    if input_noise is not None:
        var_c = np.maximum(var_c - input_noise.var, 0.0)
    W = U * np.sqrt(var_c[channels_of_residual])[:, None]  # Σ^{1/2} U
    B = A @ (W.T @ W) @ A.T  # V S^-1 U^T Σ U S^-1 V^T
    if input_noise is not None:
        pinv = A @ A.T  # (Jn^T Jn)^+
        B = B + pinv @ (input_noise.omega / np.outer(scale, scale)) @ pinv
    cov = B / np.outer(scale, scale)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se[lost] = np.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr[lost, :] = np.nan
    corr[:, lost] = np.nan
    np.fill_diagonal(corr, np.where(lost, np.nan, 1.0))
    weak = ~lost & (se > max_rse * np.asarray(natural_scale))
    return Uncertainty(se, corr, lost, dead, weak, null)
