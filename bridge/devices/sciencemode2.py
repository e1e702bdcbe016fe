"""ScienceMode2 framing for the Hasomed RehaStim2 (serial over USB, 460800 baud, 8E1).

Written from the protocol as published by Hasomed/TU Berlin ("ScienceMode2 - Description and
Protocol") and cross-read against two open drivers (``pysciencemode`` and a C++ driver); no
code is taken from either. One frame on the wire::

    0xF0 | 0x81 | crc ^ 0x55 | 0x81 | len ^ 0x55 | data (stuffed, len bytes) | 0x0F

- ``data`` = packet number, command, parameters; inside it every 0xF0 (start), 0x0F (stop)
  and 0x81 (stuffing) byte is sent as 0x81 followed by the byte XOR 0x55 (the key);
- ``len`` is the number of *stuffed* data bytes, ``crc`` the CRC-8 (polynomial 0x07, initial
  value 0) of the stuffed data bytes; both always travel stuffed (0x81, value ^ 0x55);
- the PC numbers its commands 0, 1, 2, ... (mod 256); the device answers with the same number.

This module is pure (no I/O); :mod:`bridge.devices.rehastim` drives the port.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

START_BYTE = 0xF0
STOP_BYTE = 0x0F
STUFFING_BYTE = 0x81
STUFFING_KEY = 0x55
MUST_STUFF = frozenset({START_BYTE, STOP_BYTE, STUFFING_BYTE})
MAX_FRAME_BYTES = 69
"""Longest frame of the protocol (8 channels in one StartChannelListMode, all stuffed)."""

BAUD_RATE = 460800

PW_MAX_US = 500
"""Largest pulse width of the device; 1..19 us are delivered as 20 us by the firmware."""
PW_MIN_US = 20
CURRENT_MAX_MA = 126
"""Largest current of the device (2 mA steps)."""
MAIN_INTERVAL_MIN_MS = 8.0
MAIN_INTERVAL_MAX_MS = 1024.5
MAIN_INTERVAL_STEP_MS = 0.5
"""The main stimulation interval is coded in 0.5 ms steps from 1 ms: 33 Hz is delivered as
1000 / 30.5 ms = 32.8 Hz (:func:`delivered_frequency_hz`)."""

PROTOCOL_VERSION = 1
"""The ScienceMode2 version byte of the device's Init that this framing is written for."""
MAX_RESPONSE_S = 0.1
"""The device's maximum response time to a command (the protocol description)."""
DEVICE_WATCHDOG_S = 1.2
"""With no command for this long the device stops stimulating, resets its modes and asks for
the Init handshake again."""

MODE_START, MODE_INITIALISED, MODE_RUNNING = 0, 1, 2
"""Modes of GetStimulationModeAck: start mode (no stimulation), channel list mode initialised,
channel list mode started."""


class Command(IntEnum):
    """ScienceMode2 command codes (an acknowledgement is its command + 1)."""

    INIT = 0x01
    INIT_ACK = 0x02
    UNKNOWN_COMMAND = 0x03
    WATCHDOG = 0x04
    GET_STIMULATION_MODE = 0x0A
    GET_STIMULATION_MODE_ACK = 0x0B
    INIT_CHANNEL_LIST_MODE = 0x1E
    INIT_CHANNEL_LIST_MODE_ACK = 0x1F
    START_CHANNEL_LIST_MODE = 0x20
    START_CHANNEL_LIST_MODE_ACK = 0x21
    STOP_CHANNEL_LIST_MODE = 0x22
    STOP_CHANNEL_LIST_MODE_ACK = 0x23
    SINGLE_PULSE = 0x24
    SINGLE_PULSE_ACK = 0x25
    STIMULATION_ERROR = 0x26


RESULT_TEXT = {0: "ok", -1: "transfer error", -2: "parameter error", -3: "wrong mode",
               -8: "busy"}
"""Result byte (signed) of the acknowledgements."""
STIMULATION_ERROR_TEXT = {-1: "emergency switch activated or not connected",
                          -2: "electrode error", -3: "stimulation module error"}
"""Error byte (signed) of a StimulationError the device sends on its own."""


class FrameError(ValueError):
    """Bytes that are not a valid ScienceMode2 frame (the message says what is wrong)."""


@dataclass(frozen=True)
class Packet:
    """One decoded frame: packet number, command and its parameter bytes (unstuffed)."""

    number: int
    command: int
    params: bytes = b""

    def signed(self, index: int) -> int:
        """Parameter byte ``index`` as a signed 8-bit number (result codes are negative)."""
        value = self.params[index]
        return value - 256 if value > 127 else value


def crc8(data: bytes) -> int:
    """CRC-8, polynomial x^8 + x^2 + x + 1 (0x07), initial value 0, no reflection."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def stuff(data: bytes) -> bytes:
    """Escape start, stop and stuffing bytes (0x81, then the byte XOR 0x55)."""
    out = bytearray()
    for byte in data:
        if byte in MUST_STUFF:
            out += bytes((STUFFING_BYTE, byte ^ STUFFING_KEY))
        else:
            out.append(byte)
    return bytes(out)


def unstuff(data: bytes) -> bytes:
    """Undo :func:`stuff`; raises :class:`FrameError` on a raw control byte or a dangling 0x81."""
    out = bytearray()
    escaped = False
    for byte in data:
        if escaped:
            out.append(byte ^ STUFFING_KEY)
            escaped = False
        elif byte == STUFFING_BYTE:
            escaped = True
        elif byte in (START_BYTE, STOP_BYTE):
            raise FrameError(f"unstuffed control byte 0x{byte:02X} inside the data")
        else:
            out.append(byte)
    if escaped:
        raise FrameError("the data end with a stuffing byte")
    return bytes(out)


def encode(number: int, command: int, params: bytes = b"") -> bytes:
    """One frame, ready to write to the port."""
    if not 0 <= number <= 255 or not 0 <= command <= 255:
        raise ValueError("packet number and command are bytes (0..255)")
    data = stuff(bytes((number, command)) + bytes(params))
    if len(data) > 255:
        raise ValueError("frame too long")
    return bytes((START_BYTE, STUFFING_BYTE, crc8(data) ^ STUFFING_KEY,
                  STUFFING_BYTE, len(data) ^ STUFFING_KEY)) + data + bytes((STOP_BYTE,))


def decode(frame: bytes) -> Packet:
    """Check and decode one complete frame (start to stop byte)."""
    if len(frame) < 8:
        raise FrameError(f"frame of {len(frame)} bytes is shorter than 8")
    if frame[0] != START_BYTE or frame[-1] != STOP_BYTE:
        raise FrameError("frame does not run from 0xF0 to 0x0F")
    if frame[1] != STUFFING_BYTE or frame[3] != STUFFING_BYTE:
        raise FrameError("checksum and length must each follow a stuffing byte")
    checksum, length = frame[2] ^ STUFFING_KEY, frame[4] ^ STUFFING_KEY
    data = frame[5:-1]
    if length != len(data):
        raise FrameError(f"length byte says {length}, the frame has {len(data)} data bytes")
    if crc8(data) != checksum:
        raise FrameError(f"checksum 0x{checksum:02X} != CRC-8 0x{crc8(data):02X}")
    plain = unstuff(data)
    if len(plain) < 2:
        raise FrameError("no packet number and command")
    return Packet(plain[0], plain[1], plain[2:])


class FrameReader:
    """Splits a byte stream into frames (a start byte to the next stop byte).

    The byte after a stuffing byte is never a delimiter: the stuffed checksum (CRC XOR 0x55)
    can itself be 0xF0 or 0x0F. Bytes before a start byte are dropped (counted in
    :attr:`dropped_bytes`); a start byte inside an unfinished frame restarts it.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._escaped = False
        self.dropped_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; returns the complete frames they finish."""
        frames: list[bytes] = []
        buf = self._buf
        for byte in data:
            if self._escaped:
                self._escaped = False
                buf.append(byte)
            elif byte == START_BYTE:
                self.dropped_bytes += len(buf)
                buf = bytearray((byte,))
            elif not buf:
                self.dropped_bytes += 1
            else:
                buf.append(byte)
                if byte == STUFFING_BYTE:
                    self._escaped = True
                elif byte == STOP_BYTE:
                    frames.append(bytes(buf))
                    buf = bytearray()
            if len(buf) > MAX_FRAME_BYTES:
                self.dropped_bytes += len(buf)
                buf = bytearray()
                self._escaped = False
        self._buf = buf
        return frames


# ------------------------------------------------------------------------ command parameters
def channel_mask(channels: list[int]) -> int:
    """Bit mask of stimulation channels 1..8 (channel 1 = bit 0)."""
    mask = 0
    for ch in channels:
        if not 1 <= ch <= 8:
            raise ValueError(f"channel {ch} is not in 1..8")
        mask |= 1 << (ch - 1)
    return mask


def main_interval_coded(frequency_hz: float) -> int:
    """The main stimulation interval of ``frequency_hz``: (period_ms - 1) / 0.5, in 0.5 ms steps.

    Raises ValueError outside the device's 8 .. 1024.5 ms (about 0.98 .. 125 Hz).
    """
    period_ms = 1000.0 / frequency_hz
    if not MAIN_INTERVAL_MIN_MS <= period_ms <= MAIN_INTERVAL_MAX_MS:
        raise ValueError(f"frequency {frequency_hz:g} Hz needs a period of {period_ms:.2f} ms, "
                         f"outside the RehaStim2's {MAIN_INTERVAL_MIN_MS:g} .. "
                         f"{MAIN_INTERVAL_MAX_MS:g} ms")
    return round((period_ms - 1.0) / MAIN_INTERVAL_STEP_MS)


def delivered_frequency_hz(frequency_hz: float) -> float:
    """The frequency the device delivers for ``frequency_hz`` (its period on the 0.5 ms grid)."""
    return 1000.0 / (1.0 + main_interval_coded(frequency_hz) * MAIN_INTERVAL_STEP_MS)


def init_channel_list_params(channels: list[int], frequency_hz: float, *,
                             inter_pulse_ms: float = 8.0, low_frequency_factor: int = 0,
                             low_frequency_channels: list[int] | None = None) -> bytes:
    """Parameters of InitChannelListMode.

    Layout: low-frequency factor (0..7), active channels (mask), low-frequency channels
    (mask), inter-pulse interval ((ms - 1.5) * 2), main interval MSB, LSB, channel execution
    (0 = pulses of all channels in one group).
    """
    if not 0 <= low_frequency_factor <= 7:
        raise ValueError("low_frequency_factor is 0..7")
    group = round((inter_pulse_ms - 1.5) * 2.0)
    if not 0 <= group <= 255:
        raise ValueError("inter_pulse_ms is 1.5 .. 129 ms")
    main = main_interval_coded(frequency_hz)
    return bytes((low_frequency_factor, channel_mask(channels),
                  channel_mask(low_frequency_channels or []), group, main >> 8, main & 0xFF, 0))


def start_channel_list_params(pulses: list[tuple[int, float]]) -> bytes:
    """Parameters of StartChannelListMode: per active channel (in channel order) the mode
    (0 = single pulse), pulse width MSB, LSB (us) and current (mA).

    ``pulses`` are (pw_us, current_ma); a PW outside 0..500 us or a current outside 0..126 mA
    raises ValueError (the adapter's own, stricter limits apply before this).
    """
    out = bytearray()
    for pw_us, current_ma in pulses:
        pw, current = int(pw_us), int(current_ma)
        if not 0 <= pw <= PW_MAX_US:
            raise ValueError(f"pulse width {pw} us outside 0..{PW_MAX_US}")
        if not 0 <= current <= CURRENT_MAX_MA:
            raise ValueError(f"current {current} mA outside 0..{CURRENT_MAX_MA}")
        out += bytes((0, pw >> 8, pw & 0xFF, current))
    return bytes(out)
