"""Which truck and variant a tuned or fitted file was made for (:func:`provenance`), and the
check that it fits the environment loading it (:func:`check_provenance`, :func:`load_lqg_gain`)."""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path

import numpy as np

import vehjax

from ._config import NOISE_FIELDS, CabRideConfig

VARIANT_FIELDS = ("fleet", *NOISE_FIELDS[:3], "preview", "preview_noise")  # a variant's options (envs.VARIANTS)


PREVIEW_FIELDS = ("preview", "preview_noise")


_REMAKE = {"fitted": "python -m train.fit_gain", "tuned": "python -m train.tune_baselines"}


def model_sha256(model: str) -> str:
    """The sha256 (hex) of a model file's bytes, ``model`` a path or a preset name (its file in
    ``vehjax/presets``, as :func:`vehjax.load_model` resolves it): which truck a tuned or fitted
    file was made for, whatever it is called."""
    path = Path(model)
    if path.is_file():
        data = path.read_bytes()
    elif str(model) in vehjax.preset_names():
        data = (resources.files("vehjax") / "presets" / f"{model}.toml").read_bytes()
    else:
        raise vehjax.ModelError(f"{model}: no such model file or preset (presets: {', '.join(vehjax.preset_names())})")
    return hashlib.sha256(data).hexdigest()


def _json_value(value):
    return json.loads(json.dumps(value))  # (a tuple as the list a JSON file holds)


def provenance(config: CabRideConfig) -> dict:
    """What a tuned or fitted file records of the environment it was made on: ``model`` (as the
    config names it), ``model_sha256`` (:func:`model_sha256`: the file's content) and ``variant``
    (the config's :data:`VARIANT_FIELDS`: its fleet, sensor noise and preview, JSON values)."""
    return {
        "model": str(config.model),
        "model_sha256": model_sha256(config.model),
        "variant": {f: _json_value(getattr(config, f)) for f in VARIANT_FIELDS},
    }


def check_provenance(path, saved: dict, config: CabRideConfig, what: str) -> None:
    """A one-line ``ValueError`` naming the file ``path`` where its record ``saved`` (the file's
    JSON, with :func:`provenance`'s fields) is of another model (by content) or variant than
    ``config``; ``what``: ``"fitted"`` (a ``train.fit_gain`` file) or ``"tuned"`` (a
    ``train.tune_baselines`` file). The preview's fields count only where the file was made with a
    preview (a controller that reads it): one made without serves an environment with preview
    too, its controller blind to it. A file without the record (made before files kept it) is an
    error as well: what it was made for is unknown, so it is remade."""
    remake = _REMAKE.get(what, "its maker")
    if not isinstance(saved, dict) or not {"model", "model_sha256", "variant"} <= set(saved):
        raise ValueError(
            f"{path}: records no model and variant it was {what} for (a file of before they were recorded): "
            f"remake it, {remake} --model {config.model}"
        )
    here = provenance(config)
    if saved["model_sha256"] != here["model_sha256"]:
        raise ValueError(
            f"{path}: {what} for model {saved['model']} (sha256 {str(saved['model_sha256'])[:12]}), this environment "
            f"has model {config.model} ({here['model_sha256'][:12]}): remake it, {remake} --model {config.model}"
        )
    was = saved["variant"] if isinstance(saved["variant"], dict) else {}
    default = {f: _json_value(getattr(CabRideConfig, f)) for f in VARIANT_FIELDS}  # (a field not recorded)
    fields = [f for f in VARIANT_FIELDS if f not in PREVIEW_FIELDS or was.get("preview")]
    differ = [f for f in fields if was.get(f, default[f]) != here["variant"][f]]
    if differ:
        then = ", ".join(f"{f}={was.get(f, default[f])!r}" for f in differ)
        now = ", ".join(f"{f}={here['variant'][f]!r}" for f in differ)
        raise ValueError(f"{path}: {what} on {then}, this environment has {now}: use a file {what} on its variant")


def load_lqg_gain(path: str, shape: tuple, name: str = "K", config: CabRideConfig | None = None) -> np.ndarray:
    """The gain ``name`` (float64; ``"K"``, or a preview fit's ``"Kw"``) of a ``python -m
    train.fit_gain`` JSON file, checked against ``shape`` and, given the environment's
    ``config``, fitted for its model and variant (:func:`check_provenance`)."""
    try:
        saved = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a train.fit_gain gain file ({type(err).__name__}: {err})") from None
    if config is not None:
        check_provenance(path, saved, config, "fitted")
    try:
        K = np.asarray(saved[name], np.float64)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a train.fit_gain gain file ({type(err).__name__}: {err})") from None
    if K.shape != tuple(shape) or not np.all(np.isfinite(K)):
        raise ValueError(f"{path}: {name} must be finite with shape {tuple(shape)} (this model's LQG), got {K.shape}")
    return K
