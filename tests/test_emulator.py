"""The servo emulator, driven by the real dynamixel_sdk and scservo_sdk over a pseudo-terminal.

No SDK is mocked: these are the vendor packet handlers and group helpers, on pyserial, talking to
the emulator's pty. Timing checks only assert lower bounds (a loaded machine can only be slower).
"""

from __future__ import annotations

import os
import random
import signal
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path

import dynamixel_sdk as dxl
import pytest
import scservo_sdk as scs
from hypothesis import given, settings
from hypothesis import strategies as st

from animaface.controller.bus.dynamixel import _Packets, _Port
from animaface.controller.bus.feetech import _Port as _FtPort
from animaface.controller.bus.ids import parse_ids
from animaface.sim.emulator import EmulatedServo, Emulator
from animaface.sim.emulator.dynamixel import crc16, packet, stuff, unstuff
from animaface.sim.emulator.feetech import checksum

pytestmark = pytest.mark.emulated  # in-process emulators answer against the wall clock: `make test` runs these apart

HOMING_FFFFFD = -131073  # little-endian bytes FF FF FD FF: needs stuffing on the wire
LOADED_MS = 1000.0  # added to the SDKs' own packet timeouts (sized for an idle machine: ~34 ms)


def loaded(port_class: type) -> type:
    """The SDK port, waiting for answers as long as a busy test machine needs (the in-process
    emulator's thread may not run for tens of milliseconds); answers still end each wait at once."""

    class Loaded(port_class):  # type: ignore[misc, valid-type]
        def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 (SDK name)
            super().setPacketTimeout(packet_length)
            self.packet_timeout += LOADED_MS

        def setPacketTimeoutMillis(self, msec: float) -> None:  # noqa: N802 (SDK name)
            super().setPacketTimeoutMillis(msec + LOADED_MS)

    return Loaded


def settled(value: Callable[[], object], want: object, timeout_s: float = 10.0) -> object:
    """`value()` once it equals `want`, or its last value after `timeout_s`: the emulator's thread
    acts on an unanswered packet whenever a busy machine lets it run."""
    deadline = time.monotonic() + timeout_s
    while (got := value()) != want and time.monotonic() < deadline:
        time.sleep(0.005)
    return got


def answer(port: object, size: int, timeout_s: float = 10.0) -> bytes:
    """At least `size` bytes from the line (fewer only if `timeout_s` passes first)."""
    deadline = time.monotonic() + timeout_s
    got = b""
    while len(got) < size and time.monotonic() < deadline:
        got += port.ser.read(100)  # type: ignore[attr-defined]
    return got


def drained(emu: Emulator, port: object) -> None:
    """Once the emulator has written every answer it owes, drop what is on the line (as the drivers do)."""
    settled(lambda: emu.pending_replies, 0)
    time.sleep(0.01)  # the pty hands the last bytes over
    port.ser.reset_input_buffer()  # type: ignore[attr-defined]


@pytest.fixture()
def dx_emu() -> Iterator[Emulator]:
    with Emulator.with_servos("dynamixel", [1, 2, 3], "XL330-M288", baud=1_000_000) as emu:
        yield emu


@pytest.fixture()
def dx_port(dx_emu: Emulator) -> Iterator[dxl.PortHandler]:
    port = loaded(_Port)(dx_emu.port)  # the SDK's PortHandler with our select() wait
    assert port.setBaudRate(1_000_000)
    yield port
    port.closePort()


@pytest.fixture()
def ph() -> dxl.Protocol2PacketHandler:
    return _Packets()


# --- CRC and stuffing ---------------------------------------------------------------------------

def test_crc_matches_the_sdk_and_the_known_ping() -> None:
    sdk = dxl.Protocol2PacketHandler()
    rng = random.Random(7)
    for n in (0, 1, 5, 64, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16(data) == sdk.updateCRC(0, list(data), n)
    assert packet(1, 0x01) == bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=40))
def test_stuffing_round_trips_and_leaves_no_header(body: bytes) -> None:
    s = stuff(body)
    assert unstuff(s) == body
    i = s.find(b"\xff\xff\xfd")
    while i >= 0:
        assert s[i + 3:i + 4] == b"\xfd"
        i = s.find(b"\xff\xff\xfd", i + 4)


def test_stuffing_known_case() -> None:
    assert stuff(bytes.fromhex("03 14 00 FF FF FD FF")) == bytes.fromhex("03 14 00 FF FF FD FD FF")


# --- Dynamixel: byte-exact packets and every instruction ----------------------------------------

def test_ping_is_byte_exact(dx_emu: Emulator, dx_port: dxl.PortHandler, ph: dxl.Protocol2PacketHandler) -> None:
    model, result, error = ph.ping(dx_port, 1)
    assert (model, result, error) == (1200, dxl.COMM_SUCCESS, 0)
    assert dx_emu.rx_log[-1] == bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
    # status: ID 1, LEN 7, 0x55, no error, model 1200 (B0 04), firmware, CRC
    reply = dx_emu.tx_log[-1]
    assert reply[:9] == bytes.fromhex("FF FF FD 00 01 07 00 55 00")
    assert reply[9:11] == (1200).to_bytes(2, "little")
    assert crc16(reply[:-2]) == int.from_bytes(reply[-2:], "little")


def test_sdk_4_1_0_does_not_stuff_what_it_sends() -> None:
    """What plain dynamixel-sdk 4.1.0 puts on the wire for a value containing FF FF FD."""
    master, slave = os.openpty()
    tty.setraw(master)
    try:
        port = dxl.PortHandler(os.ttyname(slave))
        assert port.openPort()
        plain = dxl.PacketHandler(2.0)
        assert plain.write4ByteTxOnly(port, 1, 20, HOMING_FFFFFD & 0xFFFFFFFF) == dxl.COMM_SUCCESS
        time.sleep(0.01)
        sent = os.read(master, 100)
        assert sent == bytes.fromhex("FF FF FD 00 01 09 00 03 14 00 FF FF FD FF") + sent[-2:]  # not stuffed
        assert _Packets().write4ByteTxOnly(port, 1, 20, HOMING_FFFFFD & 0xFFFFFFFF) == dxl.COMM_SUCCESS
        time.sleep(0.01)
        fixed = os.read(master, 100)
        assert fixed[:15] == bytes.fromhex("FF FF FD 00 01 0A 00 03 14 00 FF FF FD FD FF")
        assert crc16(fixed[:-2]) == int.from_bytes(fixed[-2:], "little")
        port.closePort()
    finally:
        os.close(master)
        os.close(slave)


def test_stuffing_both_ways(dx_emu: Emulator, dx_port: dxl.PortHandler, ph: dxl.Protocol2PacketHandler) -> None:
    plain = dxl.PacketHandler(2.0)
    value = HOMING_FFFFFD & 0xFFFFFFFF
    # unstuffed: the emulator (strict, as the protocol says) sees a header inside the packet
    result, _ = plain.write4ByteTxRx(dx_port, 2, 20, value)
    assert result == dxl.COMM_RX_TIMEOUT
    assert dx_emu.servo(2).get_register("homing_offset") == 0
    # stuffed by our handler: accepted
    assert ph.write4ByteTxRx(dx_port, 2, 20, value) == (dxl.COMM_SUCCESS, 0)
    assert dx_emu.servo(2).get_register("homing_offset") == HOMING_FFFFFD
    assert b"\xff\xff\xfd\xfd\xff" in dx_emu.rx_log[-1]
    # and back: the status packet is stuffed, the SDK unstuffs it
    data, result, _ = ph.read4ByteTxRx(dx_port, 2, 20)
    assert (result, data) == (dxl.COMM_SUCCESS, value)
    assert b"\xff\xff\xfd\xfd\xff" in dx_emu.tx_log[-1]


def test_read_write_and_motion(dx_emu: Emulator, dx_port: dxl.PortHandler, ph: dxl.Protocol2PacketHandler) -> None:
    now = [time.monotonic()]  # the servo's motion runs on this clock from here, not on the (busy) machine's
    servo = dx_emu.servo(1)
    servo.clock = lambda: now[0]
    servo.advance()
    assert ph.read4ByteTxRx(dx_port, 1, 132)[:2] == (2048, dxl.COMM_SUCCESS)
    assert ph.write4ByteTxRx(dx_port, 1, 112, 100) == (dxl.COMM_SUCCESS, 0)  # profile velocity
    assert ph.write1ByteTxRx(dx_port, 1, 64, 1) == (dxl.COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(dx_port, 1, 116, 2548) == (dxl.COMM_SUCCESS, 0)
    now[0] += 0.1
    pos, _, _ = ph.read4ByteTxRx(dx_port, 1, 132)
    speed = 100 * 0.229 * 6 / (360 / 4096)  # ticks/s
    assert pos == pytest.approx(2048 + speed * 0.1, abs=1.0)
    vel, _, _ = ph.read4ByteTxRx(dx_port, 1, 128)
    assert vel == 100
    now[0] += 1.0
    assert ph.read4ByteTxRx(dx_port, 1, 132)[0] == 2548  # arrived, and stays
    assert ph.read4ByteTxRx(dx_port, 1, 128)[0] == 0


def test_eeprom_is_write_protected_while_torque_is_on(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                                     ph: dxl.Protocol2PacketHandler) -> None:
    assert ph.write1ByteTxRx(dx_port, 1, 64, 1) == (dxl.COMM_SUCCESS, 0)
    result, error = ph.write1ByteTxRx(dx_port, 1, 9, 0)  # return delay time
    assert result == dxl.COMM_SUCCESS and error == 7  # access error
    assert dx_emu.servo(1).get_register("return_delay_time") == 250
    ph.write1ByteTxRx(dx_port, 1, 64, 0)
    assert ph.write1ByteTxRx(dx_port, 1, 9, 0) == (dxl.COMM_SUCCESS, 0)
    assert dx_emu.servo(1).get_register("return_delay_time") == 0


def test_write_errors(dx_port: dxl.PortHandler, ph: dxl.Protocol2PacketHandler) -> None:
    assert ph.write1ByteTxRx(dx_port, 1, 116, 5)[1] == 5  # data length: half a Goal Position
    assert ph.write2ByteTxRx(dx_port, 1, 132, 5)[1] == 5
    assert ph.write4ByteTxRx(dx_port, 1, 132, 5)[1] == 7  # Present Position is read-only
    assert ph.write1ByteTxRx(dx_port, 1, 7, 253)[1] == 4  # ID out of range
    assert ph.write4ByteTxRx(dx_port, 1, 116, 5000)[1] == 6  # beyond Max Position Limit
    for pkt in (packet(1, 0x05), packet(1, 0x77)):  # ACTION with nothing registered; unknown instruction
        dx_port.ser.write(pkt)  # (the SDK's action() does not wait for the status, so raw bytes)
        reply = answer(dx_port, 11)
        assert reply[7:9] == bytes([0x55, 2])  # instruction error


def test_reg_write_then_action(dx_emu: Emulator, dx_port: dxl.PortHandler, ph: dxl.Protocol2PacketHandler) -> None:
    for sid in (1, 2):
        assert ph.regWriteTxRx(dx_port, sid, 65, 1, [1]) == (dxl.COMM_SUCCESS, 0)
        assert dx_emu.servo(sid).get_register("led") == 0
        assert dx_emu.servo(sid).get_register("registered_instruction") == 1
    assert ph.action(dx_port, dxl.BROADCAST_ID) == dxl.COMM_SUCCESS
    assert settled(lambda: [dx_emu.servo(s).get_register("led") for s in (1, 2, 3)], [1, 1, 0]) == [1, 1, 0]
    assert dx_emu.servo(1).get_register("registered_instruction") == 0


def test_sync_write_and_sync_read_in_listed_order(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                                  ph: dxl.Protocol2PacketHandler) -> None:
    w = dxl.GroupSyncWrite(dx_port, ph, 108, 8)  # profile acceleration + profile velocity
    for sid in (1, 2, 3):
        w.addParam(sid, list((sid * 10).to_bytes(4, "little") + (sid * 100).to_bytes(4, "little")))
    assert w.txPacket() == dxl.COMM_SUCCESS
    velocities = lambda: [dx_emu.servo(s).get_register("profile_velocity") for s in (1, 2, 3)]  # noqa: E731
    assert settled(velocities, [100, 200, 300]) == [100, 200, 300]
    r = dxl.GroupSyncRead(dx_port, ph, 108, 8)
    for sid in (3, 1, 2):
        r.addParam(sid)
    dx_emu.clear_log()
    assert r.txRxPacket() == dxl.COMM_SUCCESS
    assert [r.getData(s, 112, 4) for s in (1, 2, 3)] == [100, 200, 300]
    assert [p[4] for p in dx_emu.tx_log] == [3, 1, 2]
    assert r.fastSyncRead() == dxl.COMM_SUCCESS
    assert [r.getData(s, 108, 4) for s in (1, 2, 3)] == [10, 20, 30]
    assert dx_emu.tx_log[-1][4] == 0xFE and dx_emu.rx_log[-1][7] == 0x8A


def test_bulk_read_and_write(dx_emu: Emulator, dx_port: dxl.PortHandler, ph: dxl.Protocol2PacketHandler) -> None:
    w = dxl.GroupBulkWrite(dx_port, ph)
    assert w.addParam(1, 65, 1, [1]) and w.addParam(3, 112, 4, list((77).to_bytes(4, "little")))
    assert w.txPacket() == dxl.COMM_SUCCESS
    written = lambda: (dx_emu.servo(1).get_register("led"), dx_emu.servo(3).get_register("profile_velocity"))  # noqa: E731
    assert settled(written, (1, 77)) == (1, 77)
    r = dxl.GroupBulkRead(dx_port, ph)
    r.addParam(1, 65, 1)
    r.addParam(3, 112, 4)
    r.addParam(2, 144, 2)
    assert r.txRxPacket() == dxl.COMM_SUCCESS
    assert (r.getData(1, 65, 1), r.getData(3, 112, 4), r.getData(2, 144, 2)) == (1, 77, 50)
    assert r.fastBulkRead() == dxl.COMM_SUCCESS
    assert (r.getData(1, 65, 1), r.getData(3, 112, 4), r.getData(2, 144, 2)) == (1, 77, 50)


def test_reboot_restores_ram_and_clears_alarms(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                               ph: dxl.Protocol2PacketHandler) -> None:
    ph.write1ByteTxRx(dx_port, 2, 64, 1)
    dx_emu.raise_alarm(2, "overload")
    assert dx_emu.servo(2).get_register("torque_enable") == 0  # Shutdown has the overload bit
    _, result, error = ph.read1ByteTxRx(dx_port, 2, 70)
    assert error & 0x80
    assert ph.write1ByteTxRx(dx_port, 2, 64, 1)[1] & 0x7F == 1  # result fail until reboot
    assert ph.reboot(dx_port, 2) == (dxl.COMM_SUCCESS, 0x80)
    time.sleep(0.08)
    value, result, error = ph.read1ByteTxRx(dx_port, 2, 70)
    assert (value, result, error) == (0, dxl.COMM_SUCCESS, 0)


def test_broadcast_ping_answers_in_id_order(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                            ph: dxl.Protocol2PacketHandler) -> None:
    dx_emu.add_servo(EmulatedServo("XM430-W350", 0, baud=1_000_000))
    assert ph.txPacket(dx_port, [0, 0, 0, 0, 0xFE, 3, 0, 1, 0, 0]) == dxl.COMM_SUCCESS
    dx_port.is_using = False
    assert settled(lambda: [p[4] for p in dx_emu.tx_log], [0, 1, 2, 3]) == [0, 1, 2, 3]
    assert dx_emu.tx_log[0][9:11] == (1020).to_bytes(2, "little")


def test_status_return_level_and_crc_error(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                           ph: dxl.Protocol2PacketHandler) -> None:
    assert ph.write1ByteTxRx(dx_port, 1, 68, 1) == (dxl.COMM_SUCCESS, 0)  # answer PING and READ only
    assert ph.write1ByteTxRx(dx_port, 1, 65, 1)[0] == dxl.COMM_RX_TIMEOUT
    assert dx_emu.servo(1).get_register("led") == 1
    assert ph.read1ByteTxRx(dx_port, 1, 65)[:2] == (1, dxl.COMM_SUCCESS)
    bad = bytearray(packet(2, 0x02, bytes([65, 0, 1, 0])))
    bad[-1] ^= 0x55
    dx_port.ser.write(bytes(bad))
    reply = answer(dx_port, 11)
    assert reply[4] == 2 and reply[8] == 3  # CRC error


def test_return_delay_and_baud_pacing(dx_emu: Emulator, ph: dxl.Protocol2PacketHandler) -> None:
    port = loaded(_Port)(dx_emu.port)
    assert port.setBaudRate(57_600)
    try:
        assert ph.ping(port, 1)[1] == dxl.COMM_RX_TIMEOUT  # servos listen at 1 Mbps
        dx_emu.servo(1).set_register("baud_rate", 1)  # 57600
        dx_emu.servo(1).set_register("return_delay_time", 254)  # 508 µs
        t0 = time.perf_counter()
        data, result, _ = ph.readTxRx(port, 1, 132, 4)
        elapsed = time.perf_counter() - t0
        assert result == dxl.COMM_SUCCESS
        assert elapsed >= (14 + 15) * 10 / 57_600 + 508e-6  # both packets on the wire, plus the delay
    finally:
        port.closePort()


# --- faults -------------------------------------------------------------------------------------

def test_faults_drop_corrupt_delay_remove(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                          ph: dxl.Protocol2PacketHandler) -> None:
    dx_emu.drop_replies(1, 2)
    assert ph.ping(dx_port, 1)[1] == dxl.COMM_RX_TIMEOUT
    assert ph.ping(dx_port, 1)[1] == dxl.COMM_RX_TIMEOUT
    assert ph.ping(dx_port, 1)[1] == dxl.COMM_SUCCESS
    dx_emu.corrupt_replies(2)
    assert ph.ping(dx_port, 2)[1] == dxl.COMM_RX_CORRUPT
    assert ph.ping(dx_port, 2)[1] == dxl.COMM_SUCCESS
    late_s = LOADED_MS / 1000 + 0.2  # later than the (loaded) wait
    dx_emu.set_delay(3, late_s)
    assert ph.ping(dx_port, 3)[1] == dxl.COMM_RX_TIMEOUT
    dx_emu.set_delay(3, 0.0)
    drained(dx_emu, dx_port)  # the late answer
    assert ph.ping(dx_port, 3)[1] == dxl.COMM_SUCCESS
    gone = dx_emu.remove_servo(3)
    assert ph.ping(dx_port, 3)[1] == dxl.COMM_RX_TIMEOUT
    dx_emu.add_servo(gone)
    assert ph.ping(dx_port, 3)[1] == dxl.COMM_SUCCESS


def test_faults_from_the_constructor() -> None:
    from animaface.sim.emulator import Faults

    servos = [EmulatedServo("XL330-M288", i, baud=1_000_000) for i in (1, 2)]
    with Emulator("dynamixel", servos, faults={2: Faults(drop=1, silent=False)}) as emu:
        port = loaded(_Port)(emu.port)
        assert port.setBaudRate(1_000_000)
        ph = _Packets()
        assert [ph.ping(port, 2)[1], ph.ping(port, 2)[1], ph.ping(port, 1)[1]] == [
            dxl.COMM_RX_TIMEOUT, dxl.COMM_SUCCESS, dxl.COMM_SUCCESS]
        port.closePort()


def test_fast_sync_read_cut_short_by_a_silent_servo(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                                    ph: dxl.Protocol2PacketHandler) -> None:
    r = dxl.GroupSyncRead(dx_port, ph, 132, 4)
    for sid in (1, 2, 3):
        r.addParam(sid)
    dx_emu.set_silent(2)
    assert r.fastSyncRead() != dxl.COMM_SUCCESS
    dx_emu.set_silent(2, False)
    drained(dx_emu, dx_port)  # what the cut-short answer left on the line (the SDK does not drain it)
    assert r.fastSyncRead() == dxl.COMM_SUCCESS


def test_link_replaces_the_motion_model(dx_emu: Emulator, dx_port: dxl.PortHandler,
                                        ph: dxl.Protocol2PacketHandler) -> None:
    seen: dict[int, int] = {}

    def physics(goals: dict[int, int], dt: float) -> dict[int, float]:
        seen.update(goals)
        return {sid: goal - 10 for sid, goal in goals.items()}  # a sim that lags by 10 ticks

    dx_emu.link(physics, rate_hz=200)
    ph.write1ByteTxRx(dx_port, 1, 64, 1)
    ph.write4ByteTxRx(dx_port, 1, 116, 3000)
    assert settled(lambda: seen.get(1), 3000) == 3000
    assert ph.read4ByteTxRx(dx_port, 1, 132)[0] == 2990
    dx_emu.link(None)


def test_a_starved_link_loses_motion_instead_of_catching_it_all_up(dx_emu: Emulator) -> None:
    """A link step never simulates more than LINK_MAX_STEP_S: after a stall (here the link's own) the
    rest of the motion is lost and counted, so the next answers do not wait for it."""
    from animaface.sim.emulator.server import LINK_MAX_STEP_S

    steps: list[float] = []

    def physics(goals: dict[int, int], dt: float) -> dict[int, float]:
        steps.append(dt)
        if len(steps) == 3:
            time.sleep(0.3)  # the serving thread held up, as a busy machine holds it
        return {}

    dx_emu.link(physics, rate_hz=200)
    settled(lambda: len(steps) >= 6, True)
    dx_emu.link(None)
    assert max(steps) <= LINK_MAX_STEP_S
    assert steps[3] == pytest.approx(LINK_MAX_STEP_S)  # the step after the stall
    assert 0.2 <= dx_emu.link_lost_s <= 0.3 + 0.5  # (a busy machine adds its own stalls)


def test_parse_ids() -> None:
    assert parse_ids("1-4,7") == [1, 2, 3, 4, 7]
    for bad in ("1-3,2", "one", "1-x", "300", ""):
        with pytest.raises(ValueError, match="distinct servo IDs 0-252"):
            parse_ids(bad)


# --- Feetech ------------------------------------------------------------------------------------

@pytest.fixture()
def ft_emu() -> Iterator[Emulator]:
    servos = [EmulatedServo("STS3215", 1, baud=1_000_000), EmulatedServo("STS3215", 2, baud=1_000_000),
              EmulatedServo("SCS0009", 7, baud=1_000_000)]
    with Emulator("feetech", servos) as emu:
        yield emu


@pytest.fixture()
def ft_port(ft_emu: Emulator) -> Iterator[scs.PortHandler]:
    port = loaded(_FtPort)(ft_emu.port)
    assert port.setBaudRate(1_000_000)
    yield port
    port.closePort()


def test_feetech_ping_and_checksum_are_byte_exact(ft_emu: Emulator, ft_port: scs.PortHandler) -> None:
    ph = scs.PacketHandler(0)
    assert ph.ping(ft_port, 1) == (777, scs.COMM_SUCCESS, 0)
    assert ft_emu.rx_log[0] == bytes.fromhex("FF FF 01 02 01 FB")
    assert ft_emu.tx_log[0] == bytes.fromhex("FF FF 01 02 00 FC")
    body = bytes.fromhex("01 04 00 09 03")  # ID 1, LEN 4, no error, model number 777 little-endian
    assert ft_emu.tx_log[1] == b"\xff\xff" + body + bytes([checksum(body)])


def test_feetech_sign_magnitude_and_byte_order(ft_emu: Emulator, ft_port: scs.PortHandler) -> None:
    ph = scs.PacketHandler(0)
    assert ph.write2ByteTxRx(ft_port, 1, 31, scs.SCS_TOSCS(-100, 11)) == (scs.COMM_SUCCESS, 0)
    assert ft_emu.servo(1).get_register("homing_offset") == -100
    assert bytes(ft_emu.servo(1).mem[31:33]) == (100 | 1 << 11).to_bytes(2, "little")
    ft_emu.servo(2).set_register("present_position", -300)  # multi-turn: bit 15 is the sign
    value, result, _ = ph.read2ByteTxRx(ft_port, 2, 56)
    assert scs.SCS_TOHOST(value, 15) == -300
    # SCS is big-endian: model number 1284 is 05 04 at addresses 3-4
    data, result, _ = ph.readTxRx(ft_port, 7, 3, 2)
    assert bytes(data) == bytes.fromhex("05 04")
    assert ph.writeTxRx(ft_port, 7, 42, 2, [0x01, 0x23]) == (scs.COMM_SUCCESS, 0)
    assert ft_emu.servo(7).get_register("goal_position") == 0x0123


def test_feetech_sync_read_write_and_reg_write(ft_emu: Emulator, ft_port: scs.PortHandler) -> None:
    ph = scs.PacketHandler(0)
    w = scs.GroupSyncWrite(ft_port, ph, 46, 2)
    w.addParam(1, [0x10, 0x00])
    w.addParam(2, [0x20, 0x00])
    assert w.txPacket() == scs.COMM_SUCCESS
    assert settled(lambda: [ft_emu.servo(s).get_register("goal_velocity") for s in (1, 2)], [16, 32]) == [16, 32]
    r = scs.GroupSyncRead(ft_port, ph, 46, 2)
    r.addParam(2)
    r.addParam(1)
    assert r.txRxPacket() == scs.COMM_SUCCESS
    assert (r.getData(1, 46, 2), r.getData(2, 46, 2)) == (16, 32)
    # SCS firmware has no SYNC READ: silent
    r7 = scs.GroupSyncRead(ft_port, ph, 56, 2)
    r7.addParam(7)
    assert r7.txRxPacket() == scs.COMM_RX_TIMEOUT
    assert ph.regWriteTxRx(ft_port, 1, 41, 1, [9]) == (scs.COMM_SUCCESS, 0)
    assert ft_emu.servo(1).get_register("acceleration") == 0
    assert ph.action(ft_port, 1) == scs.COMM_SUCCESS
    assert ft_emu.servo(1).get_register("acceleration") == 9


def test_feetech_bad_checksum_is_ignored(ft_emu: Emulator, ft_port: scs.PortHandler) -> None:
    ft_port.ser.write(bytes.fromhex("FF FF 01 02 01 00"))
    time.sleep(0.01)
    assert ft_port.ser.read(10) == b""
    assert scs.PacketHandler(0).ping(ft_port, 1)[1] == scs.COMM_SUCCESS


def test_feetech_lock_decides_what_survives_power_off(ft_emu: Emulator, ft_port: scs.PortHandler) -> None:
    ph = scs.PacketHandler(0)
    ph.write1ByteTxRx(ft_port, 1, 55, 1)  # locked: EEPROM writes work until power-off
    ph.write1ByteTxRx(ft_port, 1, 13, 60)  # max temperature limit
    assert ft_emu.servo(1).get_register("max_temperature_limit") == 60
    ft_emu.power_cycle(1)
    assert ft_emu.servo(1).get_register("max_temperature_limit") == 70
    ph.write1ByteTxRx(ft_port, 1, 55, 0)  # unlocked: saved
    ph.write1ByteTxRx(ft_port, 1, 13, 60)
    ft_emu.power_cycle(1)
    assert ft_emu.servo(1).get_register("max_temperature_limit") == 60


def test_feetech_alarm_bits_in_the_status(ft_emu: Emulator, ft_port: scs.PortHandler) -> None:
    ph = scs.PacketHandler(0)
    ph.write1ByteTxRx(ft_port, 2, 40, 1)
    ft_emu.raise_alarm(2, "overload", "input_voltage")
    _, result, error = ph.read1ByteTxRx(ft_port, 2, 65)
    assert result == scs.COMM_SUCCESS and error == 0b100001
    assert ft_emu.servo(2).get_register("torque_enable") == 0  # unloading condition has overload
    ft_emu.clear_alarm(2)
    assert ph.ping(ft_port, 2) == (777, scs.COMM_SUCCESS, 0)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_emulate_command_prints_the_port_and_serves_until_stopped(tmp_path: Path, sig: signal.Signals) -> None:
    import select
    import subprocess
    import sys

    link = tmp_path / "ttyFT"
    proc = subprocess.Popen([sys.executable, "-m", "animaface.sim", "emulate", "feetech", "--ids", "1-3",
                             "--silent", "2", "--link", str(link)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready, "emulate printed no device path"
        path = proc.stdout.readline().strip()  # type: ignore[union-attr]
        assert link.is_symlink()
        port = loaded(_FtPort)(path)
        assert port.setBaudRate(1_000_000)
        ph = scs.PacketHandler(0)
        assert ph.ping(port, 1) == (777, scs.COMM_SUCCESS, 0)
        assert ph.ping(port, 2)[1] == scs.COMM_RX_TIMEOUT
        port.closePort()
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 128 + sig
        assert not os.path.exists(path)
        assert not link.exists() and not link.is_symlink()  # its link is gone with it
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
