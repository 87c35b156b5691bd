"""One serial line to servos: requests out, replies matched to the request they answer.

Neither protocol numbers its packets: a status packet says which servo sent it and carries
parameters, nothing more. A reply that comes late — after the driver stopped waiting, during
the next request's wait — looks exactly like the answer to that next request when it comes from
the same servo with the same number of parameters (a READ of another 4-byte register, say).
Every reply is therefore matched against a ledger of the replies the line still *owes*:

* A request that got no whole answer leaves an entry (servo ID, parameter count), kept until a
  reply settles it, `OWED_TTL_S` passes, or the servo has been silent for `SILENT_S`. A reply that
  matches an entry is discarded, settles it and is counted in `stats["late"]`; any other reply
  nobody waits for is discarded and counted the same way. A servo that owes `MAX_BACKLOG` replies
  is asked to read nothing more until it catches up (`stats["backlog"]`; writes always go out):
  the ledger stays small enough to keep every late reply apart from the next answer, however far
  behind the servo falls.
* A READ is never sent with a length that an owed reply of its servos has: it is widened by a
  byte or more (the extra bytes are dropped), so no late reply can pass for its answer.
* A status without parameters (WRITE) cannot be told apart that way: one that arrives while such
  a reply is owed is marked `ambiguous`, and the driver confirms the write by reading it back.
* After a timeout the line is drained — read and discarded until it has been quiet for the
  servos' reply window — before anything else is sent, so a late reply is gone before the next
  request, and never collides with it on a half-duplex bus. The wait is paid only when the next
  request comes sooner than that: a control loop's idle time between cycles drains the line for
  free (a probe of a missing servo at the end of a cycle costs one reply window, not two).

The vendor part is a `Wire`: how packets are built, received and picked apart by the SDK.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

log = logging.getLogger(__name__)

OWED_TTL_S = 10.0
"""How long one reply that did not come is still expected (while its servo answers others): no
servo or USB adapter is ever that late."""

SILENT_S = 2.0
"""A servo that owes replies and has sent nothing at all for this long is silent (unplugged, no
power), not slow: its debts are dropped, so it can be probed again (a servo that comes back is
picked up within about this long)."""

MAX_BACKLOG = 3
"""Replies one servo may owe before the line stops sending it reads (they are answered as missing
at once) until it catches up. A computer so busy that the emulator falls seconds behind
otherwise piles request on request, each widened further, until the ledger cannot keep them apart."""

DRAIN_CAP_WINDOWS = 10
"""A drain gives up after this many reply windows of a line that never goes quiet (a babbling servo)."""


@dataclass(frozen=True)
class Reply:
    """One status packet: who sent it, its error byte, its parameters, and whether it might be a
    late answer to an earlier request (see the module docstring)."""

    sid: int
    error: int
    params: bytes
    raw: list[int]
    ambiguous: bool = False


class Wire(Protocol):
    """What a vendor SDK contributes to a line (dynamixel_sdk, scservo_sdk)."""

    ph: Any  # the SDK's packet handler
    ok: int  # COMM_SUCCESS
    timeout: int  # COMM_RX_TIMEOUT
    corrupt: int  # COMM_RX_CORRUPT

    def request(self, sid: int, instruction: int, params: list[int]) -> list[int]:
        """The packet list the SDK's txPacket completes (header, length, checksum)."""

    def field(self, value: int) -> list[int]:
        """An address or length as the protocol's instructions carry it (2 bytes LE / 1 byte)."""

    def receive(self, port: Any, joint: bool = False) -> tuple[list[int], int]:
        """The next status packet and the SDK's result code; `joint`: also one from the broadcast ID
        (a Dynamixel FAST SYNC READ answer, left stuffed as its running CRCs need)."""

    def parse(self, pkt: list[int]) -> tuple[int, int, bytes]:
        """(ID, error byte, parameters) of a received status packet."""


class Link:
    """Requests and replies on one open port, with the owed-reply ledger and drains."""

    def __init__(self, wire: Wire, port: Any, stats: dict[str, int], table_size: int = 256) -> None:
        self.wire = wire
        self.port = port
        self.stats = stats
        for key in ("timeouts", "corrupt", "late", "drains", "widened", "backlog"):
            stats.setdefault(key, 0)
        self.table_size = table_size
        self._owed: dict[int, dict[int, tuple[int, float]]] = {}  # ID → count → (how many, until when)
        self._owed_since: dict[int, float] = {}  # ID → when its oldest debt still open began
        self._heard: dict[int, float] = {}  # ID → when a packet from it last came
        self._clock = time.monotonic
        self.strays: list[tuple[int, int]] | None = None  # set to a list to keep (ID, count) of each one
        self._quiet_until = 0.0  # before this monotonic time the line must stay quiet (a drain is due)
        self._quiet_s = 0.0  # the reply window that set it

    # --- the ledger ------------------------------------------------------------------------------
    def owed(self, sid: int) -> set[int]:
        """Parameter counts of the replies `sid` may still send late."""
        entries = self._owed.get(sid)
        if not entries:
            return set()
        now = self._clock()
        since = self._owed_since.get(sid, now)
        if now - since > SILENT_S and self._heard.get(sid, -1.0) < since:
            entries.clear()  # nothing at all from it since its first open debt: silent, not slow
        for n in [n for n, (_, until) in entries.items() if until <= now]:
            del entries[n]
        if not entries:
            self._owed_since.pop(sid, None)
        return set(entries)

    def backlog(self, sid: int) -> int:
        """How many replies `sid` owes."""
        self.owed(sid)
        return sum(count for count, _ in self._owed.get(sid, {}).values())

    def backed_up(self, sid: int) -> bool:
        """Whether `sid` owes so many replies that nothing more is sent to it until it catches up."""
        return self.backlog(sid) >= MAX_BACKLOG

    def _owe(self, sid: int, n: int) -> None:
        """One more reply of `n` parameters `sid` may send late (the count's expiry renewed)."""
        entries = self._owed.setdefault(sid, {})
        if not entries:
            self._owed_since[sid] = self._clock()
        count, _ = entries.get(n, (0, 0.0))
        entries[n] = (count + 1, self._clock() + OWED_TTL_S)

    def _settle(self, sid: int, n: int) -> None:
        """A reply nobody waits for: it settles an owed one if it matches; counted either way."""
        self.stats["late"] += 1
        self._heard[sid] = self._clock()
        if self.strays is not None:
            self.strays.append((sid, n))
        entries = self._owed.get(sid, {})
        if n in entries:
            count, until = entries[n]
            if count > 1:
                entries[n] = (count - 1, until)
            else:
                del entries[n]
        log.debug("discarded a late reply from ID %d (%d parameters)", sid, n)

    def widen(self, ids: Iterable[int], address: int, length: int,
              count: Callable[[int], int] = lambda n: n) -> tuple[int, int]:
        """(address, length) of a READ that covers `address`..+`length` and whose replies (of
        `count(length)` parameters each) no owed reply of `ids` could pass for."""
        avoid: set[int] = set()
        for sid in ids:
            avoid |= self.owed(sid)
        start, size = address, length
        while count(size) in avoid:
            if start + size < self.table_size:
                size += 1
            elif start > 0:
                start, size = start - 1, size + 1
            else:
                break
        if (start, size) != (address, length):
            self.stats["widened"] += 1
        return start, size

    # --- sending and receiving -----------------------------------------------------------------
    def quiet_left_s(self) -> float:
        """How long the next request must still wait for the line to be drained (0: it need not)."""
        return max(0.0, self._quiet_until - self._clock())

    def transmit(self, pkt: list[int]) -> int:
        """Send a packet (after the drain a timeout left due, and anything unread settled); the SDK's
        result code."""
        if self._quiet_until > self._clock():
            self._drain_until_quiet()
        self._discard_pending()
        try:
            return int(self.wire.ph.txPacket(self.port, pkt))
        finally:
            self.port.is_using = False

    def collect(self, expect: Mapping[int, int], window_ms: float, joint: bool = False,
                drain: bool = True, quiet_ms: float | None = None) -> dict[int, Reply]:
        """The replies to what was just sent: `expect` maps servo IDs to parameter counts. Listens
        until all came or `window_ms` passed; the missing ones are owed, and the line drained until
        quiet for `quiet_ms` (the servos' reply window; default `window_ms`)."""
        ambiguous = {sid for sid, n in expect.items() if n in self.owed(sid)}
        got: dict[int, Reply] = {}
        self.port.setPacketTimeoutMillis(window_ms)
        try:
            while len(got) < len(expect):
                pkt, result = self.wire.receive(self.port, joint)
                if result == self.wire.ok:
                    sid, error, params = self.wire.parse(pkt)
                    if expect.get(sid) == len(params) and sid not in got:
                        got[sid] = Reply(sid, error, params, pkt, sid in ambiguous)
                        self._heard[sid] = self._clock()
                    else:
                        self._settle(sid, len(params))
                    continue
                if result == self.wire.corrupt:
                    self.stats["corrupt"] += 1
                if result == self.wire.timeout or self.port.isPacketTimeout():
                    break
        except BaseException:  # a stop signal mid-wait: what did not come yet may still come
            for sid in expect:
                if sid not in got:
                    self._owe(sid, expect[sid])
            raise
        finally:
            self.port.is_using = False
        missing = [sid for sid in expect if sid not in got]
        if missing:
            self.stats["timeouts"] += 1
            for sid in missing:
                self._owe(sid, expect[sid])
            if drain:  # due before the next request is sent
                self.stats["drains"] += 1
                self._quiet_s = (window_ms if quiet_ms is None else quiet_ms) / 1000.0
                self._quiet_until = self._clock() + self._quiet_s
        return got

    def exchange(self, sid: int, instruction: int, params: list[int], expect: int,
                 window_ms: float, quiet_ms: float | None = None) -> Reply | None:
        """One instruction to one servo and its status packet (None: no whole answer in time). It is
        always sent — a write, torque off above all, must reach a servo however far behind it is."""
        if self.transmit(self.wire.request(sid, instruction, params)) != self.wire.ok:
            return None
        return self.collect({sid: expect}, window_ms, quiet_ms=quiet_ms).get(sid)

    def read(self, sid: int, instruction: int, address: int, length: int, window_ms: float,
             quiet_ms: float | None = None) -> Reply | None:
        """READ `length` bytes at `address`, widened past any owed reply; the reply's parameters are
        exactly the bytes asked for."""
        if self.backed_up(sid):  # a read can wait: nothing more is asked of it until it catches up
            self._catch_up(sid)
            if self.backed_up(sid):
                self.stats["backlog"] += 1
                return None
        start, size = self.widen((sid,), address, length)
        params = self.wire.field(start) + self.wire.field(size)
        reply = self.exchange(sid, instruction, params, size, window_ms, quiet_ms)
        if reply is None:
            return None
        cut = address - start
        return Reply(reply.sid, reply.error, reply.params[cut:cut + length], reply.raw)

    def _catch_up(self, sid: int) -> None:
        """Give a backed-up servo one reply window (the last one used) to send what it owes."""
        self._quiet_until = max(self._quiet_until, self._clock() + max(self._quiet_s, 0.001))
        self._drain_until_quiet()

    def drain(self, quiet_ms: float) -> None:
        """Read and discard until nothing has come for `quiet_ms`, now."""
        self.stats["drains"] += 1
        self._quiet_s = quiet_ms / 1000.0
        self._quiet_until = self._clock() + self._quiet_s
        self._drain_until_quiet()

    def _drain_until_quiet(self) -> None:
        """Read and discard until `_quiet_until`, which every reply that comes pushes one reply window
        on (at most DRAIN_CAP_WINDOWS of them: a babbling line is logged and left)."""
        give_up = self._clock() + DRAIN_CAP_WINDOWS * self._quiet_s
        try:
            while (left := self._quiet_until - self._clock()) > 0:
                self.port.setPacketTimeoutMillis(left * 1000.0)
                pkt, result = self.wire.receive(self.port, True)
                if result == self.wire.ok:
                    sid, _, params = self.wire.parse(pkt)
                    self._settle(sid, len(params))
                    self._quiet_until = self._clock() + self._quiet_s
                elif result != self.wire.timeout:
                    self._quiet_until = self._clock() + self._quiet_s  # bytes came, but no whole packet
                if self._clock() > give_up:
                    log.warning("%s: the line never went quiet for %.1f ms; going on", self.port.port_name,
                                self._quiet_s * 1e3)
                    break
        finally:
            self._quiet_until = 0.0
            self.port.is_using = False

    def _discard_pending(self) -> None:
        """Whatever arrived since the last wait ended is nobody's answer: settle it now."""
        ser = getattr(self.port, "ser", None)
        if ser is None or not ser.in_waiting:
            return
        try:
            while ser.in_waiting:
                self.port.setPacketTimeoutMillis(0.0)
                pkt, result = self.wire.receive(self.port, True)
                if result == self.wire.ok:
                    sid, _, params = self.wire.parse(pkt)
                    self._settle(sid, len(params))
                elif result != self.wire.corrupt:
                    break
        finally:
            self.port.is_using = False
