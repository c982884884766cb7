"""One JSON-safe converter: numpy values, tuples and non-finite floats made ready for strict JSON.

What a non-finite float becomes is the caller's choice, said at the call: a report for a person
(``--json`` output) shows an unmeasured value as ``null``; a record the project reads back (a
session manifest, truth.json) refuses it, so a NaN never passes silently for a number.
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["dumps", "plain"]


def plain(value: Any, *, non_finite: str = "null") -> Any:
    """``value`` with numpy arrays and scalars as lists and Python numbers, keys as strings.

    non_finite : {"null", "refuse"} — NaN and ±inf become ``None``, or raise ``ValueError``.
    """
    if non_finite not in ("null", "refuse"):
        raise ValueError(f"non_finite={non_finite!r}: expected 'null' or 'refuse'")
    return _plain(value, non_finite == "null", "")


def _plain(value: Any, null: bool, where: str) -> Any:
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _plain(v, null, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v, null, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        if null:
            return None
        raise ValueError(f"{where.lstrip('.') or 'value'}: {value} is not a number JSON can hold")
    return value


def dumps(payload: Any, *, non_finite: str = "null", indent: int | None = 2,
          sort_keys: bool = False) -> str:
    """Strict JSON text of ``payload`` (:func:`plain` first)."""
    return json.dumps(plain(payload, non_finite=non_finite), indent=indent, allow_nan=False,
                      sort_keys=sort_keys)
