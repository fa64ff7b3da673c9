"""Strict-JSON copies of results: numpy scalars and arrays to Python values, NaN/inf to None."""

from __future__ import annotations

import math

import numpy as np


def json_safe(obj):
    """``obj`` with dict keys as strings, sequences as lists, numpy values as Python ones and
    non-finite floats as None (so ``json.dumps(..., allow_nan=False)`` accepts it)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj
