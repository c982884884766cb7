"""The GUI thread and Python's cyclic garbage collector.

A full (generation 2) collection walks every tracked object while holding the interpreter lock,
whichever thread's allocation set it off. The app holds about 200 k such objects once started
(Qt wrappers, pyqtgraph, numba's compiled dispatchers), and one full collection of them took
90-100 ms of CPU here: the GUI thread stalled that long at moments nobody chose, a capture's
included. Those objects live as long as the app; frozen (``gc.freeze``), no collection walks
them again, and a full one walks only what was made since (0.2 ms after 10 s of the live bench).
"""

from __future__ import annotations

import gc
import logging

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


def freeze_startup(*, collect: bool) -> int:
    """Move every object alive now out of the collector's reach; returns how many are frozen.

    ``collect`` first frees what is already garbage (one full collection, ~0.1 s: only before
    the window is shown), so it is not kept for the app's lifetime; without it, nothing is
    walked and the call costs microseconds (safe on any thread at any time).
    """
    if collect:
        gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.debug("%d objects frozen out of the cyclic collector", frozen)
    return frozen


def thaw() -> None:
    """Give the frozen objects back to the collector (the app closing: what it made in cycles
    is collectable again, as a process that builds the window more than once, a test run's,
    needs)."""
    gc.unfreeze()
