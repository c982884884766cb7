"""Random and over-long lines into the firmware core through the simulated controller: every
non-blank line gets exactly one reply, bad ones an ``err``, and the driver still works after."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.polarizer import Polarizer
from drivers.polarizer_protocol import Reply, parse_line
from sim.controller import VirtualController, VirtualLink

# Real-time bytes act outside lines (PROTOCOL.md §2) and line ends end them: kept out of the
# random lines so that "one line in, one reply out" is the rule being tested.
_EXCLUDED = {0x0A, 0x0D, 0x18, ord("?"), ord("!")}
_ALPHABET = np.array([b for b in range(256) if b not in _EXCLUDED], dtype=np.uint8)
_PRINTABLE = np.array([b for b in range(0x20, 0x7F) if b not in _EXCLUDED], dtype=np.uint8)


def random_lines(rng: np.random.Generator, n: int) -> list[bytes]:
    lengths = rng.choice([rng.integers(1, 64), 64, 65, 200], size=n, p=[0.85, 0.05, 0.05, 0.05])
    lines = []
    for length in lengths:  # building the test input, not a hot path
        # Half printable only: those reach the parser, not just the byte filter.
        alphabet = _PRINTABLE if rng.random() < 0.5 else _ALPHABET
        lines.append(rng.choice(alphabet, size=int(length)).tobytes())
    return lines


@pytest.mark.slow
def test_every_random_line_gets_one_reply_and_bad_ones_an_error(rng: np.random.Generator):
    vc = VirtualController(seed=7)
    vc.advance(0.01)
    vc.read()  # the power-on banner
    lines = random_lines(rng, 3000)
    replies: list[Reply] = []
    expected = 0
    for line in lines:
        vc.write(line + b"\n")
        vc.advance(vc.now_s + 0.001)
        if line.strip(b" \t"):
            expected += 1
        for text in vc.read().split(b"\r\n"):
            if text:
                msg = parse_line(text)  # never garbage back: every device line parses
                if isinstance(msg, Reply):
                    replies.append(msg)
    assert len(replies) == expected
    # Over-long printable lines are err:5 (LINE_TOO_LONG); with a bad byte too, PROTOCOL.md
    # does not say which of 5 and 6 wins, so those are left out of this count.
    blank = [not ln.strip(b" \t") for ln in lines]
    answered = [ln for ln, b in zip(lines, blank, strict=True) if not b]
    long_printable = [
        r for ln, r in zip(answered, replies, strict=True)
        if len(ln) > 64 and all(0x20 <= c <= 0x7E or c == 9 for c in ln)
    ]
    assert long_printable and all(not r.ok and r.code == 5 for r in long_printable)
    assert sum(1 for r in replies if not r.ok) >= expected - 10  # random lines are rarely valid
    # And the device is still itself: the driver connects, homes and moves.
    pol = Polarizer.from_transport(VirtualLink(vc))
    pol.set_setting("vhome", 6400)
    pol.home()
    assert pol.move_to(90.0) == 90.0
    vc.close()
