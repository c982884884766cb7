"""PAIRS.csv: round trip and messages that name the file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.demo import make_scene
from app.io_calib import read_pairs_csv, write_pairs_csv
from fusion.pairs import Pairs

HEADER = "u,v,x,y,z,sigma_px,dop,aop,intensity"


def test_round_trip_keeps_every_column(tmp_path: Path, rng):
    pairs = make_scene(rng, n_pairs=25).pairs
    path = tmp_path / "pairs.csv"
    write_pairs_csv(path, pairs)
    back = read_pairs_csv(path)
    # %.10g keeps 10 significant digits.
    np.testing.assert_allclose(back.uv_px, pairs.uv_px, rtol=1e-9)
    np.testing.assert_allclose(back.xyz_m, pairs.xyz_m, rtol=1e-9)
    for name in ("sigma_px", "dop", "aop_deg", "intensity"):
        np.testing.assert_allclose(getattr(back, name), getattr(pairs, name), rtol=1e-9)
    assert back.source == str(path)


def test_minimal_header_has_no_optional_columns(tmp_path: Path):
    path = tmp_path / "p.csv"
    path.write_text("u,v,x,y,z\n1,2,3,4,5\n\n6,7,8,9,10\n")
    pairs = read_pairs_csv(path)
    assert len(pairs) == 2 and pairs.sigma_px is None and not pairs.has_polarization
    np.testing.assert_array_equal(pairs.sigma, [1.0, 1.0])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", r"line 1: empty file"),
        ("a,b,c\n", r"line 1: header must start with u,v,x,y,z"),
        ("u,v,x,y,z,colour\n", r"line 1: unknown column 'colour'"),
        (f"{HEADER}\n1,2,3,4,5,1,0.1,10,50\n1,2,3,4\n", r"line 3: 4 fields, header has 9"),
        (f"{HEADER}\n1,2,3,4,5,1,0.1,10,abc\n", r"line 2: not a number"),
        (f"{HEADER}\n1,2,3,nan,5,1,0.1,10,50\n", r"line 2: y is nan"),
        (f"{HEADER}\n1,2,3,4,5,0,0.1,10,50\n", r"line 2: sigma_px must be > 0"),
        (f"{HEADER}\n1,2,3,4,5,1,1.5,10,50\n", r"line 2: dop must be in \[0, 1\]"),
        (f"{HEADER}\n1,2,3,4,5,1,0.5,10,300\n", r"line 2: intensity must be 0..255"),
        (f"{HEADER}\n", r"no data lines"),
    ],
)
def test_bad_files_are_named_with_the_line(tmp_path: Path, text: str, message: str):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"bad\.csv: {message}"):
        read_pairs_csv(path)


def test_missing_file(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match=r"none\.csv"):
        read_pairs_csv(tmp_path / "none.csv")


def test_column_lengths_must_agree():
    with pytest.raises(ValueError, match="sigma_px has 2 values for 3 pairs"):
        Pairs(np.zeros((3, 2)), np.zeros((3, 3)), sigma_px=np.ones(2))


def test_spreadsheet_byte_order_mark_is_not_part_of_the_header(tmp_path: Path):
    path = tmp_path / "excel.csv"
    path.write_bytes(b"\xef\xbb\xbfu,v,x,y,z\r\n1,2,3,4,5\r\n6,7,8,9,10\r\n")
    pairs = read_pairs_csv(path)
    np.testing.assert_array_equal(pairs.uv_px, [[1, 2], [6, 7]])


def test_binary_file_is_named_with_the_line_not_a_codec_error(tmp_path: Path):
    path = tmp_path / "photo.csv"
    path.write_bytes(b"u,v,x,y,z\n1,2,3,4,5\n\xff\xd8\xff\xe0 jpeg\n")
    with pytest.raises(ValueError, match=r"photo\.csv: line 3: not UTF-8"):
        read_pairs_csv(path)
