"""The PWM bridge's portable core compiled for this machine: its own C unit tests (protocol, control
table rules, motion, watchdog, settings), and its CRC and byte stuffing checked against
dynamixel_sdk's own functions on packets the SDK never had to make itself."""

from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import dynamixel_sdk as dxl
import pytest

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """firmware/test/test_core.c built with the project's Makefile (a C compiler is all it needs)."""
    missing = [tool for tool in ("make", "cc") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"no {' or '.join(missing)} on this machine; scripts/setup.sh installs the toolchain")
    out = tmp_path_factory.mktemp("core")
    done = subprocess.run(["make", "-C", str(FIRMWARE), f"BUILD={out}", f"{out}/test_core"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"the core's tests did not build:\n{done.stdout}\n{done.stderr}"
    return out / "test_core"


def test_core_unit_tests_pass(runner: Path) -> None:
    done = subprocess.run([str(runner)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.strip().endswith(", 0 failed"), done.stdout
    checks = int(done.stdout.split("core: ")[1].split(" checks")[0])
    assert checks > 1000  # the property loops ran


def test_crc_matches_dynamixel_sdk(runner: Path) -> None:
    rng = random.Random(7)
    packets = [bytes([0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01])]
    packets += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(40)]
    done = subprocess.run([str(runner), "crc", *(p.hex() for p in packets)], capture_output=True, text=True,
                          timeout=60, check=True)
    ours = [int(x) for x in done.stdout.split()]
    ph = dxl.Protocol2PacketHandler()
    assert ours == [ph.updateCRC(0, list(p), len(p)) for p in packets]
    assert ours[0] == 0x4E19  # the e-manual's PING example


@pytest.mark.parametrize("params", [
    b"", bytes([0x57, 0x50, 0x01]), bytes([0xFF, 0xFF, 0xFD]), bytes([0xFF, 0xFF, 0xFD, 0xFD, 0xFF, 0xFF, 0xFD]),
    bytes([0x00, 0xFF, 0xFF, 0xFD, 0x12]), bytes(range(256))[200:] + bytes([0xFF, 0xFF, 0xFD]),
], ids=["empty", "ping", "header", "two-headers", "inside", "long"])
def test_status_packets_unstuff_and_check_with_dynamixel_sdk(runner: Path, params: bytes) -> None:
    done = subprocess.run([str(runner), "status", "9", params.hex()], capture_output=True, text=True, timeout=60,
                          check=True)
    pkt = list(bytes.fromhex(done.stdout.strip()))
    ph = dxl.Protocol2PacketHandler()
    length = pkt[5] | pkt[6] << 8
    assert len(pkt) == 7 + length
    assert ph.updateCRC(0, pkt, len(pkt) - 2) == pkt[-2] | pkt[-1] << 8
    body = pkt[7:-2]
    assert not any(body[i:i + 4] == [0xFF, 0xFF, 0xFD, 0x00] for i in range(len(body)))  # no header inside
    plain = ph.removeStuffing(list(pkt))
    assert plain[4] == 9 and plain[7] == 0x55 and plain[8] == 0
    assert bytes(plain[9:9 + len(params)]) == params


# --- what the core costs on the AVR itself ---------------------------------------------------------

CYCLES_PER_BYTE = 160  # 16 MHz CPU, 1 Mbps UART: 10 bits a byte
STATE_REPLY = 11 + 28  # a status packet with the driver's state block (Realtime Tick .. Present Temperature)


@pytest.fixture(scope="module")
def avr_cycles(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, int]]:
    """firmware/test/cycles.c on each chip in simavr: {board: {measure: CPU cycles}}."""
    missing = [tool for tool in ("make", "avr-gcc", "simavr") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"no {', '.join(missing)}; scripts/setup.sh installs gcc-avr avr-libc simavr")
    out = tmp_path_factory.mktemp("cycles")
    done = subprocess.run(["nice", "-n", "10", "make", "-s", "-C", str(FIRMWARE), f"BUILD={out}", "cycles"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    boards: dict[str, dict[str, int]] = {}
    for line in done.stdout.split():
        if line.endswith(":"):
            board = boards.setdefault(line[:-1], {})
        else:
            name, value = line.split("=")
            board[name] = int(value)
    assert set(boards) == {"mega", "uno"} and all("ping" in b for b in boards.values()), done.stdout
    return boards


@pytest.mark.parametrize("board", ["mega", "uno"])
def test_the_board_keeps_up_with_the_wire(avr_cycles: dict[str, dict[str, int]], board: str) -> None:
    """Every channel's answer to the control loop's SYNC READ is ready sooner than the wire carries the
    one before it, so a whole chain of answers leaves at the wire's pace (counts are simulated cycles:
    exact, whatever this machine's load)."""
    c = avr_cycles[board]
    n = c["channels"]
    assert n == (12 if board == "mega" else 18)
    assert c["sync_read_state"] / n <= STATE_REPLY * CYCLES_PER_BYTE, c
    assert c["sync_read_state_first_reply"] <= 500 * 16, c  # the first answer within 0.5 ms
    assert c["sync_write_goals"] / n <= 5 * CYCLES_PER_BYTE, c  # a goal taken sooner than its 5 bytes arrive
    # a channel's motion step keeps the host's bytes waiting for less than 25 of them: the smaller
    # queue (the ATmega328P's) holds 64
    assert c["frame_longest_channel"] <= 25 * CYCLES_PER_BYTE, c
    assert c["ping_first_reply"] <= 100 * 16, c


@pytest.mark.parametrize("board", ["mega", "uno"])
def test_timed_frames_keep_up_with_the_wire(avr_cycles: dict[str, dict[str, int]], board: str) -> None:
    """A SYNC WRITE of timed goals (play time and goal, 9 bytes a channel) is taken sooner than its bytes
    arrive, and the motion step that applies a whole frame keeps the host's bytes waiting for fewer
    than 32 of them (the UART's queue holds 128 on both boards)."""
    c = avr_cycles[board]
    assert c["timed_channels"] == (12 if board == "mega" else 10), c  # what one packet carries
    assert c["sync_write_timed"] / c["timed_channels"] <= 9 * CYCLES_PER_BYTE, c
    assert c["frame_timed_apply"] <= 32 * CYCLES_PER_BYTE, c
