"""Conversion of results to JSON-compatible values (one place for the whole project)."""

import math

import numpy as np

__all__ = ["to_jsonable"]


def to_jsonable(obj):
    """``obj`` with numpy scalars and arrays, tuples and non-string keys made JSON-ready.

    Parameters
    ----------
    obj : object
        Nested dicts, lists, tuples, numpy arrays and scalars, Python scalars.

    Returns
    -------
    object
        The same structure of dicts (string keys), lists, bools, ints, floats, strings and
        None. Non-finite floats become None (JSON has no NaN or infinity).
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj
