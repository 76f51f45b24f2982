"""Gains to and from JSON."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..io import params_to_dict, write_json_atomic
from ..params import ARCGains, PIDGains

__all__ = ["gains_to_dict", "gains_from_dict", "save_gains", "load_gains"]


def gains_to_dict(gains) -> dict:
    """{field: float (gamma: list of 3)} of :class:`ARCGains` or :class:`PIDGains`."""
    return params_to_dict(gains)


def gains_from_dict(data: dict):
    """:class:`ARCGains` or :class:`PIDGains` (told apart by their keys) from :func:`gains_to_dict`'s mapping."""
    arc = {f.name for f in dataclasses.fields(ARCGains)}
    pid = {f.name for f in dataclasses.fields(PIDGains)}
    keys = set(data)
    if keys and keys <= pid and keys - arc:
        cls = PIDGains
    elif keys and keys <= arc:
        cls = ARCGains
    else:
        raise ValueError(f"not a mapping of ARCGains or PIDGains fields: {sorted(keys)}")
    return cls(**{k: (np.asarray(v, float) if isinstance(v, list) else float(v)) for k, v in data.items()})


def save_gains(path, gains) -> None:
    """Write gains as JSON (atomically); :func:`load_gains` reads them back."""
    write_json_atomic(Path(path), {"type": type(gains).__name__, "gains": gains_to_dict(gains)})


def load_gains(path):
    """:class:`ARCGains` / :class:`PIDGains` from :func:`save_gains`' file or a tune.json gains mapping."""
    try:
        data = json.loads(Path(path).read_text())
        return gains_from_dict(data["gains"] if isinstance(data, dict) and "type" in data else data)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError, TypeError, KeyError) as err:
        raise ValueError(f"{path}: not a gains file of ehs_jax.save_gains or a tune.json gains mapping ({err})") from err
