"""Dual echo and ML30S+ layouts (no public capture has them): packets built from the spec's
tables by hand here, then decoded, must put every return at its row, FOV and range."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ml30s import FrameAssembler, load_calibration
from drivers.ml30s.calibration import VENDOR_PI

from .conftest import Capture

ML30S_FOV = [0, 6, 1, 7, 2, 4, 3, 5]  # spec §2.7


def _slot_meaning(model: str, echo: int, seq: int, g: int, k: int) -> tuple[int, int, int]:
    """(row, FOV, return) of slot k of group g of packet seq, written out from spec §2.7/§3.1."""
    if model == "ML30S" and echo == 1:
        return seq * 40 + g, ML30S_FOV[k], 0
    if model == "ML30S":  # dual: blocks of 4 = (2b,1st) (2b+1,1st) (2b,2nd) (2b+1,2nd)
        block, w = divmod(k, 4)
        j = 2 * block + w % 2
        return seq * 20 + g, ML30S_FOV[j], w // 2
    if echo == 1:  # ML30S+ single: halves of the frame carry FOVs 0-3 and 4-7
        return (seq % 80) * 80 + g, k + 4 * (seq >= 80), 0
    j, r = divmod(k, 2)  # ML30S+ dual: fire j's two returns side by side
    return (seq % 160) * 40 + g, j + 4 * (seq >= 160), r


@pytest.mark.slow
@pytest.mark.parametrize(("model", "echo"), [("ML30S", 2), ("ML30S+", 1), ("ML30S+", 2)])
def test_synthetic_frame_decodes_to_its_rows_fovs_and_ranges(
    a1: Capture, rng, model: str, echo: int
) -> None:
    cal = load_calibration(a1.cal)
    groups = (40 if model == "ML30S" else 80) // echo
    per_group = 320 // groups
    packets = 160 * echo
    raw_truth = rng.integers(1, 2**19, size=(6400, 8, 2))  # range per row, FOV and return
    frames_in: list[bytes] = []
    truth = np.zeros((packets * 320, 3))  # row, fov, return per slot
    for seq in range(packets):
        words = []
        for g in range(groups):
            for k in range(per_group):
                row, fov, ret = _slot_meaning(model, echo, seq, g, k)
                truth[seq * 320 + g * per_group + k] = row, fov, ret
                words.append(int(raw_truth[row, fov, ret]) << 13 | (0x0C00 | ret << 8 | 77))
        head = (b"\xaa\xaa" if seq == 0 else b"\xcc\xcc") + bytes([echo << 6 | 0x20 | seq >> 8,
                                                                    seq & 0xFF])  # fmt: skip
        tail = (100).to_bytes(6, "big") + (seq // 4).to_bytes(2, "big") + b"\x00\x00"
        type_byte = b"\xff\x04" if model == "ML30S" else b"\x01\x0b"
        body = b"".join(w.to_bytes(4, "big") for w in words)
        frames_in.append(head + body + tail + b"\x00" * 8 + type_byte)
    asm = FrameAssembler(cal)
    out = []
    for i, p in enumerate(frames_in):
        out += asm.push(p, i)
    out += asm.finish()
    (frame,) = out
    assert frame.complete and frame.n_slots == packets * 320
    row, fov, ret = truth.T.astype(int)
    d_true = raw_truth[row, fov, ret] * 0.0015
    np.testing.assert_allclose(frame.distance, d_true, rtol=1e-7)  # float32 of the exact range
    np.testing.assert_array_equal(frame.flags >> 8 & 3, ret)  # the return-type bits, kept raw
    assert (frame.reflectivity == 77).all()
    a = cal.azimuth_deg[row, fov] * VENDOR_PI / 180
    e = cal.elevation_deg[row, fov] * VENDOR_PI / 180
    ref = d_true[:, None] * np.stack([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)], 1)
    # float32 output rounds to half an ulp; one ulp at the largest range here (786 m) is 61 µm.
    np.testing.assert_allclose(frame.xyz, ref, atol=6.2e-5)
    # Both returns of every fire are present once.
    key = (row * 8 + fov) * 2 + ret
    assert np.unique(key).size == key.size == 51200 * echo


def test_layouts_made_apart_are_one_key_and_pickle_without_their_hash() -> None:
    import pickle

    from drivers.ml30s import layout_of

    a, b = layout_of(0x04, 0xFF, 1), layout_of(0x04, 0xFF, 1)
    assert a is not b and a == b and hash(a) == hash(b) and {a: 1}[b] == 1
    assert a != layout_of(0x04, 0, 2) and a != layout_of(0x80, 1, 1) and a != "ML30S"
    back = pickle.loads(pickle.dumps(a))
    assert "_hash" in a.__dict__ and "_hash" not in back.__dict__  # a str hashes per process
    assert back == a and hash(back) == hash(a)
