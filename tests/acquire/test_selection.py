"""Frame selection: a pure function of the recorded timestamps, checked against the sim's truth."""

from __future__ import annotations

import pytest

from app.acquire import CameraTiming, CaptureSettings, MoveRecord, frame_verdict, select_frames
from drivers.session import open_session

MS = 1_000_000
TIMING = CameraTiming(exposure_s=0.040, latency_s=0.012)


def _t_ns_for_exposure_start(start_ns: int) -> int:
    return start_ns + 52 * MS  # exposure 40 ms + delivery latency 12 ms


@pytest.mark.parametrize(("start_ms", "want"), [
    (-45, "before"),    # exposure ends 5 ms before the move was sent
    (-40, "before"),    # ends exactly when it was sent
    (-39, "moving"),    # overlaps the start of the move
    (500, "moving"),    # during the move
    (559, "moving"),    # began 1 ms before DONE arrived
    (560, "settling"),  # began at the move's end: still within settle
    (619, "settling"),
    (620, "still"),     # began exactly settle (60 ms) after the end
])
def test_verdict_boundaries_from_timestamps(start_ms: int, want: str) -> None:
    move = MoveRecord(45.0, sent_ns=1_000 * MS, done_ns=1_560 * MS)
    t_ns = _t_ns_for_exposure_start((1_000 + start_ms) * MS)
    assert frame_verdict(t_ns, timing=TIMING, move=move, settle_s=0.060) == want


def test_a_move_whose_end_is_not_known_keeps_nothing() -> None:
    move = MoveRecord(45.0, sent_ns=1_000 * MS)
    t_ns = _t_ns_for_exposure_start(5_000 * MS)
    assert frame_verdict(t_ns, timing=TIMING, move=move, settle_s=0.060) == "moving"


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"frames_per_angle": 0}, "frames_per_angle"),
    ({"frames_per_angle": 10**9}, "frames_per_angle"),
    ({"angles_deg": (0.0, 360.0)}, "angles_deg"),
    ({"settle_s": -1.0}, "settle_s"),
])
def test_bad_settings_are_refused_naming_the_field(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        CaptureSettings(**kwargs)
    with pytest.raises(ValueError, match="field_order"):
        CameraTiming(field_order="sideways")


@pytest.mark.slow
def test_offline_selection_from_the_index_is_what_the_capture_kept(rendered) -> None:
    s = open_session(rendered)
    m = s.manifest
    frames = [(int(r["seq"]), int(r["t_ns"])) for r in s.camera_index()]
    moves = [MoveRecord(**mv) for mv in m["moves"]]
    cap = m["settings"]["capture"]
    settings = CaptureSettings(frames_per_angle=cap["frames_per_angle"],
                               settle_s=cap["settle_s"], timing=CameraTiming(**{
                                   **cap["timing"], "size_px": tuple(cap["timing"]["size_px"])}))
    assert select_frames(frames, moves, settings=settings) == m["frames_kept"]


@pytest.mark.slow
def test_every_kept_frame_was_exposed_with_the_shaft_still(rendered) -> None:
    # Ground truth: the sim's true angles over each frame's two fields (truth.json). The capture
    # never saw them; a kept frame must not have moved, and the truly moving frames are many.
    s = open_session(rendered)
    truth = s.read_json("truth.json")["camera_frames"]
    kept = [q for seqs in s.manifest["frames_kept"].values() for q in seqs]
    assert len(kept) == 4 * 8
    assert not [q for q in kept if truth[str(q)]["moving"]]
    for q in kept:
        sweep = abs(truth[str(q)]["angle_end_deg"] - truth[str(q)]["angle_start_deg"])
        assert sweep < 1e-3  # the sim's own "moving" threshold, degrees over the exposure
    moving = [r for r in s.camera_index() if truth[r["seq"]]["moving"]]
    assert len(moving) >= 30
    assert all(r["verdict"] in ("moving", "settling") for r in moving)
