"""Fixtures for the polarizer tests: the real firmware core in a simulated controller."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from drivers.polarizer import Polarizer
from sim.controller import VirtualController, VirtualLink

# Where the shaft rests at power-on: 2° short of the index, so homing (a + search) is short.
NEAR_INDEX_USTEPS = 12_800 - 72


@pytest.fixture
def vc() -> Iterator[VirtualController]:
    controller = VirtualController(seed=4, rest_usteps=NEAR_INDEX_USTEPS)
    yield controller
    controller.close()


@pytest.fixture
def pol(vc: VirtualController) -> Iterator[Polarizer]:
    """A connected driver over the virtual-time link (not homed yet)."""
    p = Polarizer.from_transport(VirtualLink(vc))
    yield p
    p.close()

