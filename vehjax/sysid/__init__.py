r"""System identification: fit mount (and body) parameters to measured responses, exact gradients.

>>> import vehjax
>>> from vehjax import sysid
>>> model = vehjax.load_model("examples/sysid_truck48/truck48_guess.toml")      # the guesses
>>> result = sysid.fit(model, "examples/sysid_truck48/measured.csv",
...                    free=["cab_*.stiffness.z", "cab_*.damping.z"])
>>> result.parameters["cab_FL.stiffness.z"]   # Estimate(initial, value, stderr, ci95)
>>> vehjax.write_model("fitted.toml", result.model)

Free parameters are named ``<mount>.stiffness.<x|y|z>``, ``<mount>.damping.<x|y|z>``,
``<body>.mass``, ``<body>.inertia.<xx|yy|zz>`` and ``<body>.cg.<x|y|z>``; ``free`` takes shell
patterns of these. Each is fitted as its logarithm (a centre of gravity's coordinate as itself, in
metres; through a logistic or softplus map where bounded) to the measured
channels, each divided by its r.m.s., by Levenberg–Marquardt with an exact Jacobian; at the optimum
come sandwich standard errors, 95 % intervals and a warning for each parameter the data do not
identify. The modules, one concept each:

- :mod:`vehjax.sysid.parameters`: the parameters' names, selection by pattern, bounds, the
  log-parametrisation and setting values in a model (:func:`set_parameters`);
- :mod:`vehjax.sysid.problem`: the data (:func:`load_data`), the model's response
  (:func:`predict`) and the normalised residuals (:class:`Problem`);
- :mod:`vehjax.sysid.lm`: Levenberg–Marquardt, one jitted step for a single fit or a batch;
- :mod:`vehjax.sysid.uncertainty`: covariance, standard errors and identifiability;
- :mod:`vehjax.sysid.results`: what a fit reports (:class:`FitResult`, :class:`Estimate`);
- :mod:`vehjax.sysid.fitting`: :func:`fit`, :func:`fit_batch` and their :class:`FitOptions`.

Model files are read and written by :mod:`vehjax.modelfile` (``vehjax.write_model``).
"""

from .fitting import FitOptions, fit, fit_batch
from .parameters import FITTABLE_FORMS, parameter_names, select, set_parameters
from .problem import Problem, load_data, predict
from .results import Estimate, FitResult
from .uncertainty import Z95

__all__ = [
    "FITTABLE_FORMS",
    "Estimate",
    "FitOptions",
    "FitResult",
    "Problem",
    "Z95",
    "fit",
    "fit_batch",
    "load_data",
    "parameter_names",
    "predict",
    "select",
    "set_parameters",
]
