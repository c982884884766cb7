"""Frame assembly: datagrams in arrival order → :class:`~drivers.types.LidarFrame` with exact loss.

A frame is the packets of one sweep, seq 0 … packets−1, seq 0 flagged 0xAAAA (spec §8). Within a
frame the device time never decreases with seq, and a frame spans less than the 100 ms frame
period. That decides where a packet belongs even when the network reorders or repeats packets:
a packet joins an open frame when its slot is empty, its device time lies between those of its
received neighbours in seq, and the frame would still span less than 100 ms. Two frames are held
open (the last one and the one before it) so a packet delayed past the next frame's start still
lands in its own frame; the older one is delivered once the newer holds ``hold_packets`` packets.

Accounting (DESIGN.md; counts per frame in ``LidarFrame.stats``, for the stream in ``totals``):

* received — distinct packets placed in a frame;
* duplicated — a packet whose slot already holds the same bytes (also when the repeat comes
  after its frame was delivered, up to the last frame delivered);
* out_of_order — a packet that arrived after a packet its device sent later (counted once for
  the packet that came late, also across a frame boundary);
* missing — an empty slot between the first and the last packet of the stream; the stream's
  first frame may start and its last frame may end mid-frame (partial, not missing). Frames
  lost whole are found from the device time (frames come every 100 ms) and their packets
  counted in ``totals.missing`` and ``frames_lost`` (up to 10 s of them: a longer jump is a
  clock step);
* malformed — a datagram that is not a valid point packet (wrong length, unknown flag or model,
  flag and seq that disagree); counted on the frame open when it arrived.

``LidarFrame.missing`` marks every slot whose packet is absent, partial ends included, so
``frame.complete`` is False for a partial frame; such slots hold distance 0, xyz 0, flags 0 and
t_ns 0. Without an angle table every xyz is NaN. ``LidarFrame.meta`` holds ``device`` (the
model), ``layout`` (its :class:`~drivers.ml30s.packet.Layout`), ``t_dev_ns`` (device time of the
frame's first packet), ``host_t_ns`` (host time its first packet arrived) and ``partial``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from drivers.ml30s.calibration import AngleTable, CalCollector
from drivers.ml30s.correction import plus_far_correction
from drivers.ml30s.packet import (
    FLAG_ALT,
    FLAG_OTHER,
    FLAG_START,
    FRAME_PERIOD_NS,
    MODEL_ML30S_PLUS,
    MODEL_ML30S_PLUS_EP1,
    PACKET_LEN,
    POINTS_PER_PACKET,
    RANGE_UNIT_M,
    Layout,
    SlotTables,
    check_packet,
    layout_of,
    packet_time_ns,
    point_words,
    slot_tables,
)
from drivers.types import LidarFrame, LidarStats

log = logging.getLogger(__name__)

MARK_TAG = b"zvision-lidar-mark-tag"  # a user's frame marker in recordings (spec §7.4)
# A forward jump of the device clock beyond this many frames is a clock step or a pause of the
# device, not packet loss (10 s).
MAX_LOST_FRAMES = 100


@dataclass
class _Open:
    """A frame under assembly."""

    number: int
    layout: Layout
    buf: np.ndarray  # (packets, 1304) uint8; a row holds a packet only where ``filled``
    filled: np.ndarray  # (packets,) bool
    t_dev: np.ndarray  # (packets,) int64 device time of each placed packet
    t_host: np.ndarray  # (packets,) int64 host time of arrival
    t_min: int
    t_max: int
    last_seq: int
    first_of_stream: bool
    stats: LidarStats = field(default_factory=LidarStats)


class FrameAssembler:
    """Turns datagrams of the data port into frames, streaming.

    Parameters
    ----------
    cal : the angle table; None gives frames whose ``xyz`` is NaN (counting and ranges only)
        until the device's own table arrives as CAL packets on the data port (angle sending
        switched on, spec §4.2); from then on frames carry XYZ.
    hold_packets : packets of the next frame to wait for before delivering a frame, so late and
        repeated packets still find it (32 ≈ 8 ms at full rate).
    ep1 : the ML30S+ B1 EP1 variant (packets cannot tell it apart).
    plus_correction : apply the vendor SDK's ML30S+ far-range angle correction (spec §3.3); off
        by default, as in the vendor's ROS driver.
    exact_pi : degrees to radians with ``math.pi`` instead of the vendor's 3.1416.
    gps_year_base : see :func:`drivers.ml30s.packet.packet_time_ns`.
    """

    def __init__(
        self,
        cal: AngleTable | None = None,
        *,
        hold_packets: int = 32,
        ep1: bool = False,
        plus_correction: bool = False,
        exact_pi: bool = False,
        gps_year_base: int = 2000,
    ) -> None:
        if hold_packets < 1:
            raise ValueError(f"hold_packets={hold_packets}: must be >= 1")
        self.cal = cal
        self.hold_packets = hold_packets
        self.ep1 = ep1
        self.plus_correction = plus_correction
        self.exact_pi = exact_pi
        self.gps_year_base = gps_year_base
        self.totals = LidarStats()
        self.frames_delivered = 0
        self.complete_frames = 0
        self.markers = 0
        self.layout: Layout | None = None
        self._prev: _Open | None = None
        self._cur: _Open | None = None
        self._frames_opened = 0
        self._stream_start = True  # the next frame opened starts a stream (may start mid-frame)
        self._pending_malformed = 0
        self._max_key = (-1, -1)
        self._tables: dict[Layout, tuple[SlotTables, np.ndarray]] = {}
        self._layouts: dict[tuple[int, int, int], Layout] = {}
        self._last_t_min: int | None = None  # device time of the last frame delivered
        self._last_delivered: _Open | None = None  # its packets, to know a late repeat
        self._spare: _Open | None = None  # the one delivered before it: arrays to reuse
        self._profile: dict[Layout, np.ndarray] = {}
        self._cal_stream = CalCollector(source="CAL packets on the data port")
        self.frames_lost = 0
        self._checked: set[tuple[int, Layout]] = set()

    # ------------------------------------------------------------------ intake

    def push(self, payload: bytes, t_host_ns: int) -> list[LidarFrame]:
        """Take one datagram of the data port; return the frames it completes (often none)."""
        why, layout = check_packet(payload, ep1=self.ep1, layouts=self._layouts)
        if why is not None or layout is None:
            if CalCollector.is_cal_packet(payload):
                table = self._cal_stream.add(payload) if self.cal is None else None
                if table is not None:
                    log.info("angle table received on the data port (%d rows)", table.rows)
                    self.cal = table
                return []
            if payload.startswith(MARK_TAG):
                self.markers += 1
                log.info("a user's frame marker in the stream")
                return []
            log.debug("malformed datagram: %s", why)
            self.totals.malformed += 1
            target = self._cur
            if target is None:
                self._pending_malformed += 1
            else:
                target.stats.malformed += 1
            return []
        seq = ((payload[2] & 0x0F) << 8) | payload[3]
        t = packet_time_ns(payload, gps_year_base=self.gps_year_base)
        out: list[LidarFrame] = []
        for frame in (self._prev, self._cur):
            if frame is not None and self._holds(frame, layout, seq, payload):
                frame.stats.duplicated += 1
                self.totals.duplicated += 1
                return out
        for frame in (self._prev, self._cur):
            if frame is not None and self._fits(frame, layout, seq, t):
                self._place(frame, seq, t, payload, t_host_ns)
                return self._deliver_held(out)
        cur = self._cur
        if cur is not None and cur.t_min <= t <= cur.t_max and cur.layout == layout:
            log.debug("seq %d at device time %d fits neither open frame; new frame", seq, t)
        elif (
            cur is not None
            and t < cur.t_min
            and self._last_t_min is not None
            and t >= self._last_t_min - FRAME_PERIOD_NS
        ):
            # A packet of a frame already delivered: too late to place. (Anything older is a
            # device clock stepping back, and starts a new frame below.) A repeat of a packet
            # that frame holds is a duplicate, not a late packet; either is counted on the
            # frame now open, the delivered one's counts being already handed out.
            last = self._last_delivered
            if last is not None and self._holds(last, layout, seq, payload):
                cur.stats.duplicated += 1
                self.totals.duplicated += 1
                return out
            log.warning("packet seq %d arrived too late for its frame; dropped", seq)
            cur.stats.out_of_order += 1
            self.totals.out_of_order += 1
            return out
        if cur is not None and cur.layout == layout:
            self._count_lost_frames(cur, seq, t)
        if self._prev is not None:
            out.append(self._deliver(self._prev, last_of_stream=False))
        self._prev = self._cur
        self._cur = self._open(layout)
        self._place(self._cur, seq, t, payload, t_host_ns)
        return self._deliver_held(out)

    def push_batch(self, packets: np.ndarray, t_host_ns: np.ndarray) -> list[LidarFrame]:
        """Take many 1304-byte datagrams at once; the same frames and counts as ``push`` each.

        Parameters
        ----------
        packets : (n, 1304) uint8, the datagrams in arrival order.
        t_host_ns : (n,) int64, host time each arrived, ns.

        The usual packet — the next of the open frame, in order — is placed in bulk; any other
        (a frame's first packet, a late, repeated or malformed one, a frame still held open
        before it) goes through :meth:`push`, so the accounting is that of :meth:`push` exactly.
        """
        pk = np.asarray(packets, dtype=np.uint8)
        if pk.ndim != 2 or pk.shape[1] != PACKET_LEN:
            raise ValueError(f"packets of shape {pk.shape}: expected (n, {PACKET_LEN})")
        th = np.asarray(t_host_ns, dtype=np.int64)
        if th.shape != (len(pk),):
            raise ValueError(f"t_host_ns of shape {th.shape}: expected ({len(pk)},)")
        h = _BatchHeaders.of(pk, self)
        out: list[LidarFrame] = []
        i, n = 0, len(pk)
        while i < n:
            k = self._in_order_run(pk, h, i)
            if k == 0:
                if self._opens_next(pk, h, i, int(th[i])):
                    out = self._deliver_held(out)
                else:
                    out += self.push(pk[i].tobytes(), int(th[i]))
                i += 1
                continue
            cur = self._cur
            assert cur is not None  # a run needs an open frame
            rows = slice(i, i + k)
            s, t = h.seq[rows], h.t_ns[rows]
            # Seqs rise within a run; without a gap they are one slice of the frame.
            at = slice(int(s[0]), int(s[-1]) + 1) if s[-1] - s[0] == k - 1 else s
            cur.buf[at] = pk[rows]
            cur.filled[at] = True
            cur.t_dev[at] = t
            cur.t_host[at] = th[rows]
            cur.t_min = min(cur.t_min, int(t[0]))  # times never fall within a run
            cur.t_max = max(cur.t_max, int(t[-1]))
            cur.last_seq = int(s[-1])
            cur.stats.received += k
            self.totals.received += k
            # In order within the newest frame: never before a packet already placed.
            self._max_key = (cur.number, cur.last_seq)
            out = self._deliver_held(out)
            i += k
        return out

    def _opens_next(self, pk: np.ndarray, h: _BatchHeaders, i: int, t_host_ns: int) -> bool:
        """Open the next frame with datagram ``i`` as :meth:`push` would, where it plainly
        starts one (every frame of a clean stream starts so); False, and nothing done, else.

        Plainly: a valid packet of the open frame's layout whose slot that frame holds and
        which is later than all of it, with no frame held before it. Such a packet is no
        repeat (a repeat carries its original's time, at most the frame's latest), does not
        fit (its slot is taken) and is not late, so push counts the frames lost between and
        opens a frame with it; this does the same without push's per-packet checks.
        """
        cur = self._cur
        if cur is None or self._prev is not None or not h.fast[i]:
            return False
        layout, seq, t = h.layout[h.kind[i]], int(h.seq[i]), int(h.t_ns[i])
        if layout is not cur.layout or not cur.filled[seq] or t <= cur.t_max:
            return False
        self._count_lost_frames(cur, seq, t)
        self._prev, self._cur = cur, self._open(layout)
        self._place(self._cur, seq, t, pk[i], t_host_ns)
        return True

    def _in_order_run(self, pk: np.ndarray, h: _BatchHeaders, i: int) -> int:
        """How many datagrams from ``i`` on :meth:`push` would place, in order, in the open frame.

        Each must be valid, of the open frame's layout, with a higher seq and no earlier device
        time than the packet before it, keep the frame under a frame period, and be neither a
        repeat of nor a fit for the frame held before it (the caller delivers that frame after
        the run, once the open one holds ``hold_packets``).
        """
        cur, prev = self._cur, self._prev
        if cur is None or cur.last_seq >= cur.layout.packets - 1:
            return 0  # a full frame: the next packet opens one (every frame ends so)
        if not h.fast[i] or h.layout[h.kind[i]] != cur.layout:
            return 0
        # The run may go past the packet whose placement delivers the held frame: push would
        # place each later one in the open frame too (it fits, and is checked below as neither
        # a repeat of nor a fit for the held frame, which only makes the run shorter), and
        # that frame is delivered after the run, before anything else can happen.
        w = min(len(pk) - i, cur.layout.packets - 1 - cur.last_seq)
        t = h.t_ns[i : i + w]
        if w <= 0 or h.seq[i] <= cur.last_seq or t[0] < cur.t_dev[cur.last_seq]:
            return 0
        step = h.steps(cur.layout)[i : i + w - 1]
        k = w if step.all() else int(step.argmin()) + 1
        # Times do not fall within the run, and the frame spans less than a period so far:
        # the run ends where it would reach a period past the frame's first packet.
        k = min(k, int(np.searchsorted(t[:k], cur.t_min + FRAME_PERIOD_NS)))
        if prev is not None and prev.layout == cur.layout and k > 0:
            s, t = h.seq[i : i + k], t[:k]
            held = prev.filled[s]
            # A slot prev holds: a repeat if the bytes match, checked only where the device
            # times match too (a repeat's do; a packet of the next sweep's do not), which
            # spares gathering and comparing whole packets for every run (0.05 ms a frame).
            maybe = held & (t == prev.t_dev[s])
            same = np.zeros(k, dtype=bool)
            if maybe.any():
                same[maybe] = (prev.buf[s[maybe]] == pk[i : i + k][maybe]).all(axis=1)
            span = np.maximum(t, prev.t_max) - np.minimum(t, prev.t_min)
            ok = ~same & (held | (span >= FRAME_PERIOD_NS))
            k = k if ok.all() else int(ok.argmin())
        return k

    def finish(self) -> list[LidarFrame]:
        """End of stream: deliver what is open (the last frame may be partial)."""
        out = []
        if self._prev is not None:
            out.append(self._deliver(self._prev, last_of_stream=self._cur is None))
        if self._cur is not None:
            out.append(self._deliver(self._cur, last_of_stream=True))
        self._prev = self._cur = None
        self._stream_start = True
        return out

    # ----------------------------------------------------------------- internals

    def _offsets(self, layout: Layout) -> np.ndarray:
        """Device time of each seq after seq 0: learned from the last complete frame, else the
        nominal packet spacing (the 2020 A1 firmware's timing is irregular, spec §2.5)."""
        learned = self._profile.get(layout)
        if learned is not None:
            return learned
        step = layout.fire_interval_ns * POINTS_PER_PACKET / layout.echo
        return (np.arange(layout.packets) * step).astype(np.int64)

    def _count_lost_frames(self, cur: _Open, seq: int, t: int) -> None:
        """Frames that vanished whole between ``cur`` and a packet opening a new frame.

        Their slots lie between the first and last packet received, so they are missing too.
        """
        offsets = self._offsets(cur.layout)
        # Compare with the received packet nearest in seq, so an unlearned, irregular timing
        # profile has the least room to mislead.
        if cur.filled[seq]:  # the usual case: seq 0 opening the next frame
            s0 = seq
        else:
            have = np.flatnonzero(cur.filled)
            s0 = int(have[np.abs(have - seq).argmin()])
        start_cur = int(cur.t_dev[s0]) - int(offsets[s0])
        k = round((t - int(offsets[seq]) - start_cur) / FRAME_PERIOD_NS)
        if k > MAX_LOST_FRAMES:
            log.warning(
                "device time jumped %.1f s ahead: a clock step or a pause, not counted as loss",
                (t - start_cur) / 1e9,
            )
        elif k > 1:
            lost = (k - 1) * cur.layout.packets
            log.warning("%d whole frames (%d packets) never arrived", k - 1, lost)
            self.frames_lost += k - 1
            self.totals.missing += lost

    def _open(self, layout: Layout) -> _Open:
        if self.layout is not None and layout != self.layout:
            log.info("capture mode changed from %s to %s", self.layout.name, layout.name)
        self.layout = layout
        P = layout.packets
        spare, self._spare = self._spare, None
        if spare is not None and len(spare.filled) == P:
            # The arrays of the frame delivered two frames ago, which nothing reads any more:
            # a fresh 208 kB buffer a frame is fresh memory (page faults, cache misses) to
            # write every packet into. Only the rows of placed packets are ever read
            # (decode_frame skips the others), so the buffer is not cleared.
            buf, filled, t_dev, t_host = spare.buf, spare.filled, spare.t_dev, spare.t_host
            filled[:] = False
            t_dev[:] = 0
            t_host[:] = 0
        else:
            buf = np.empty((P, PACKET_LEN), dtype=np.uint8)
            filled = np.zeros(P, dtype=bool)
            t_dev, t_host = np.zeros(P, dtype=np.int64), np.zeros(P, dtype=np.int64)
        frame = _Open(
            number=self._frames_opened, layout=layout, buf=buf, filled=filled, t_dev=t_dev,
            t_host=t_host, t_min=0, t_max=0, last_seq=-1, first_of_stream=self._stream_start,
        )  # fmt: skip
        frame.stats.malformed += self._pending_malformed
        self._pending_malformed = 0
        self._stream_start = False
        self._frames_opened += 1
        return frame

    @staticmethod
    def _holds(frame: _Open, layout: Layout, seq: int, payload: bytes) -> bool:
        """Whether ``frame`` already holds exactly this packet (so ``payload`` is a repeat)."""
        return frame.layout == layout and bool(frame.filled[seq]) and (
            frame.buf[seq].tobytes() == payload
        )

    @staticmethod
    def _fits(frame: _Open, layout: Layout, seq: int, t: int) -> bool:
        if frame.layout != layout or frame.filled[seq]:
            return False
        if max(t, frame.t_max) - min(t, frame.t_min) >= FRAME_PERIOD_NS:
            return False
        if seq > frame.last_seq:  # the usual case: the next packet in order
            return t >= int(frame.t_dev[frame.last_seq])
        lower = frame.filled[:seq]
        upper = frame.filled[seq + 1 :]
        t_lo = int(frame.t_dev[:seq][lower].max()) if lower.any() else t
        t_hi = int(frame.t_dev[seq + 1 :][upper].min()) if upper.any() else t
        return t_lo <= t <= t_hi

    def _place(
        self, frame: _Open, seq: int, t: int, payload: bytes | np.ndarray, t_host_ns: int
    ) -> None:
        frame.buf[seq] = (
            payload if isinstance(payload, np.ndarray) else np.frombuffer(payload, np.uint8)
        )
        frame.filled[seq] = True
        frame.t_dev[seq] = t
        frame.t_host[seq] = t_host_ns
        first = frame.stats.received == 0
        frame.t_min = t if first else min(frame.t_min, t)
        frame.t_max = t if first else max(frame.t_max, t)
        frame.last_seq = max(frame.last_seq, seq)
        frame.stats.received += 1
        self.totals.received += 1
        key = (frame.number, seq)
        if key < self._max_key:
            frame.stats.out_of_order += 1
            self.totals.out_of_order += 1
        else:
            self._max_key = key

    def _deliver_held(self, out: list[LidarFrame]) -> list[LidarFrame]:
        cur = self._cur
        if self._prev is not None and cur is not None and cur.stats.received >= self.hold_packets:
            out.append(self._deliver(self._prev, last_of_stream=False))
            self._prev = None
        return out

    def _check_options(self, layout: Layout) -> None:
        """Warn, once per table and layout, of a table or correction not for these packets."""
        key = (id(self.cal), layout)
        if key in self._checked:
            return
        self._checked.add(key)
        why = self.cal.mismatch(layout) if self.cal is not None else None
        if why is not None:
            log.warning("%s", why)
        if self.plus_correction and not layout.model.startswith(MODEL_ML30S_PLUS):
            log.warning(
                "the ML30S+ far-range correction does not apply to %s packets; not applied",
                layout.name,
            )

    def _slot_info(self, layout: Layout) -> tuple[SlotTables, np.ndarray]:
        info = self._tables.get(layout)
        if info is None:
            info = (slot_tables(layout), np.arange(layout.n_slots, dtype=np.int32))
            self._tables[layout] = info
        return info

    def _deliver(self, frame: _Open, *, last_of_stream: bool) -> LidarFrame:
        filled = frame.filled
        idx = np.flatnonzero(filled)
        lo = int(idx[0]) if frame.first_of_stream else 0
        hi = int(idx[-1]) if last_of_stream else len(filled) - 1
        missing_pk = int((~filled[lo : hi + 1]).sum())
        frame.stats.missing = missing_pk
        self.totals.missing += missing_pk
        self._check_options(frame.layout)
        lf = decode_frame(
            frame.buf, filled, frame.t_dev, frame.layout, self.cal,
            tables=self._slot_info(frame.layout), frame_id=self.frames_delivered,
            plus_correction=self.plus_correction, exact_pi=self.exact_pi,
        )  # fmt: skip
        lf.stats = frame.stats
        lf.meta.update(
            host_t_ns=int(frame.t_host[idx].min()),
            partial=bool(lo > 0 or hi < len(filled) - 1),
        )
        self._last_t_min = frame.t_min
        self._spare = self._last_delivered  # no longer needed to tell a late repeat
        self._last_delivered = frame
        self.frames_delivered += 1
        if filled.all():  # lf.complete, from 160 packets rather than 51,200 slots
            self.complete_frames += 1
            self._profile[frame.layout] = frame.t_dev - frame.t_dev[0]
        return lf


@dataclass(frozen=True)
class _BatchHeaders:
    """What :meth:`FrameAssembler.push_batch` reads from each packet's header, in bulk.

    fast : bool, a valid point packet with PTP time that fits int64 ns (others go by ``push``).
    seq : int64; t_ns : int64 device time (valid where ``fast``); kind : int64 index into
    ``layout`` (the packet's layout, None for an unknown one).
    """

    fast: np.ndarray
    seq: np.ndarray
    t_ns: np.ndarray
    kind: np.ndarray
    layout: list[Layout | None]

    _steps: dict[Layout, np.ndarray] = field(default_factory=dict)

    def steps(self, layout: Layout) -> np.ndarray:
        """(n-1,) bool: packet j+1 is a valid one of ``layout`` that may follow packet j in a
        frame (higher seq, no earlier device time)."""
        got = self._steps.get(layout)
        if got is None:
            same = np.array([lay == layout for lay in self.layout], dtype=bool)[self.kind]
            seq, t = self.seq, self.t_ns
            got = (self.fast & same)[1:] & (seq[1:] > seq[:-1]) & (t[1:] >= t[:-1])
            self._steps[layout] = got
        return got

    @classmethod
    def of(cls, pk: np.ndarray, asm: FrameAssembler) -> _BatchHeaders:
        b2 = pk[:, 2].astype(np.int64)
        flag = (pk[:, 0].astype(np.int64) << 8) | pk[:, 1]
        seq = ((b2 & 0x0F) << 8) | pk[:, 3]
        fast = (flag == FLAG_START) & (seq == 0) | (flag == FLAG_OTHER) & (seq != 0)
        fast |= flag == FLAG_ALT
        keys = (pk[:, 1303].astype(np.int64) << 16) | (pk[:, 1302].astype(np.int64) << 8) | (
            b2 >> 6
        )  # fmt: skip
        if len(keys) and (keys == keys[0]).all():  # one capture mode: no sort
            uniq, kind = keys[:1], np.zeros(len(keys), dtype=np.int64)
        else:
            uniq, kind = np.unique(keys, return_inverse=True)
        layouts: list[Layout | None] = []
        for key in uniq.tolist():
            tkey = (key >> 16, (key >> 8) & 0xFF, key & 0xFF)
            lay = asm._layouts.get(tkey)
            if lay is None:
                try:
                    # Kept where push keeps the layouts it met, so a stream compares one object.
                    lay = asm._layouts[tkey] = layout_of(*tkey, ep1=asm.ep1)
                except ValueError:
                    lay = None
            layouts.append(lay)
        packets = np.array([lay.packets if lay else 0 for lay in layouts], dtype=np.int64)
        fast &= seq < packets[kind]
        # PTP time: 48-bit seconds, ms, µs (packet_time_ns). Calendar (GPS) time, and seconds
        # too large for int64 ns, are left to the scalar path.
        t = pk[:, 1284:1294].astype(np.int64)
        sec = (t[:, 0] << 40) | (t[:, 1] << 32) | (t[:, 2] << 24) | (t[:, 3] << 16)
        sec |= (t[:, 4] << 8) | t[:, 5]
        ms, us = (t[:, 6] << 8) | t[:, 7], (t[:, 8] << 8) | t[:, 9]
        fast &= ((b2 & 0x20) != 0) & (sec < 1 << 33)
        t_ns = np.where(fast, sec, 0) * 1_000_000_000 + (ms * 1000 + us) * 1000
        return cls(fast=fast, seq=seq, t_ns=t_ns, kind=kind.reshape(-1), layout=layouts)


def decode_frame(
    packets: np.ndarray,
    filled: np.ndarray,
    t_dev_ns: np.ndarray,
    layout: Layout,
    cal: AngleTable | None,
    *,
    tables: tuple[SlotTables, np.ndarray] | None = None,
    frame_id: int = 0,
    plus_correction: bool = False,
    exact_pi: bool = False,
) -> LidarFrame:
    """Decode a frame's packets, placed by seq, into a :class:`LidarFrame` (vectorised).

    Parameters
    ----------
    packets : (layout.packets, 1304) uint8, row ``seq`` = the packet of that seq.
    filled : (layout.packets,) bool, which rows hold a received packet (the others are not
        read: their slots decode as zero words).
    t_dev_ns : (layout.packets,) int64, each packet's device time.
    cal : angle table (None: ``xyz`` is NaN).
    tables : ``(slot_tables(layout), arange(n_slots))`` when the caller keeps them.
    """
    st, point_index = tables if tables is not None else (
        slot_tables(layout), np.arange(layout.n_slots, dtype=np.int32)
    )  # fmt: skip
    from drivers.ml30s.fastdecode import decode_slots  # numba's import only where it decodes

    plus = layout.model in (MODEL_ML30S_PLUS, MODEL_ML30S_PLUS_EP1)
    far = cal is not None and plus_correction and plus and layout.echo == 1
    axes = cal.directions_by_axis(layout, exact_pi=exact_pi) if cal is not None else None
    xyz, distance, reflectivity, flags, missing, valid, t_ns = decode_slots(
        packets, filled, t_dev_ns, axes, st.time_offset_ns[:POINTS_PER_PACKET])
    if far:
        assert cal is not None
        azi, ele = cal.angles_rad(layout, exact_pi=exact_pi)
        words = point_words(packets)
        words[~np.asarray(filled, dtype=bool)] = 0  # rows of absent packets are not read
        dist64 = (words.reshape(-1) >> 13) * RANGE_UNIT_M
        xyz = plus_far_correction(dist64, azi, ele, st.fov, per_group=layout.per_group).astype(
            np.float32)
    return LidarFrame(
        xyz=xyz, distance=distance, reflectivity=reflectivity, flags=flags,
        point_index=point_index, missing=missing, valid=valid, t_ns=t_ns,
        frame_id=frame_id,
        meta={"device": layout.model, "layout": layout, "t_dev_ns": int(t_dev_ns[filled].min())},
    )
