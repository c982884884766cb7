"""The one JSON-safe converter: numpy in, strict JSON out, non-finite floats as the caller says."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.fileio import OutputError, atomic_write_bytes
from drivers.jsonsafe import dumps, plain


def test_numpy_values_become_plain_json() -> None:
    doc = {"a": np.float32(1.5), "b": np.arange(3), 4: (np.int64(2), [np.bool_(True)])}
    assert json.loads(dumps(doc)) == {"a": 1.5, "b": [0, 1, 2], "4": [2, [True]]}


def test_non_finite_is_null_for_reports_and_refused_for_records_naming_the_key() -> None:
    doc = {"metrics": {"rms_px": [1.0, float("nan")]}, "k": np.array([np.inf])}
    assert plain(doc) == {"metrics": {"rms_px": [1.0, None]}, "k": [None]}
    with pytest.raises(ValueError, match=r"metrics\.rms_px\[1\]: nan"):
        plain(doc, non_finite="refuse")


def test_a_file_where_a_folder_should_be_is_an_output_error(tmp_path: Path) -> None:
    (tmp_path / "f").write_bytes(b"")
    with pytest.raises(OutputError, match="cannot write"):
        atomic_write_bytes(tmp_path / "f" / "sub" / "x.json", b"{}")
