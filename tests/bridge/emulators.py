"""Hardware emulated at its wire protocol on pseudo-terminals (the only mocks of the bridge).

:class:`RehaStim2Emulator` plays the stimulator side of ScienceMode2 on the master end of a
pty; the adapter opens the slave end (``emulator.port``) with pyserial as it would open
``/dev/ttyUSB0``. The emulator is written from the published protocol description, on its own
(it does not use :mod:`bridge.devices.sciencemode2`, so a mistake there is not mirrored here):
every frame is checked (start and stop byte, stuffing, length, CRC-8, packet number in
sequence, known command, parameter ranges, mode) and each violation is kept in
:attr:`violations`; the device answers as the RehaStim2 does (Init until InitAck, an
acknowledgement with a result code per command, StimulationError on its own, the watchdog
that stops stimulation when the PC falls silent).

:class:`GoniometerEmulator` streams ``$KNEE`` lines (docs/hardware.md) from a function of
time, e.g. the virtual knee.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from nmes.plant import VirtualKnee

F0, F_STOP, STUFF, KEY = 0xF0, 0x0F, 0x81, 0x55
INIT, INIT_ACK, UNKNOWN, WATCHDOG = 0x01, 0x02, 0x03, 0x04
GET_MODE, INIT_CLM, START_CLM, STOP_CLM, STIM_ERROR = 0x0A, 0x1E, 0x20, 0x22, 0x26
START_MODE, INITIALISED, RUNNING = 0, 1, 2
OK, TRANSFER_ERROR, PARAMETER_ERROR, WRONG_MODE = 0, -1, -2, -3


def crc8_bitwise(data: bytes) -> int:
    """CRC-8 (x^8 + x^2 + x + 1), initial 0, computed bit by bit from the definition."""
    reg = 0
    for byte in data:
        for bit in range(7, -1, -1):
            top = (reg >> 7) & 1
            reg = ((reg << 1) & 0xFF) | 0
            if top ^ ((byte >> bit) & 1):
                reg ^= 0x07
    return reg


def device_frame(number: int, command: int, params: bytes = b"") -> bytes:
    """A frame as the device sends it."""
    body = bytearray()
    for b in bytes((number, command)) + params:
        body += bytes((STUFF, b ^ KEY)) if b in (F0, F_STOP, STUFF) else bytes((b,))
    return bytes((F0, STUFF, crc8_bitwise(bytes(body)) ^ KEY, STUFF, len(body) ^ KEY)) + \
        bytes(body) + bytes((F_STOP,))


def open_pty() -> tuple[int, str]:
    """A raw pseudo-terminal: (master fd, slave path)."""
    master, slave, path = open_pty_held()
    os.close(slave)  # the adapter opens it by name, as a real port
    return master, path


def open_pty_held() -> tuple[int, int, str]:
    """A raw pseudo-terminal whose slave side stays open: (master fd, slave fd, slave path).

    A device that is always there: while the emulator holds the slave side, its master never
    reads as hung up between the adapter's opens and closes of the port by name.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


@dataclass
class Update:
    """One StartChannelListMode the emulator accepted: when, and what per channel."""

    t_s: float
    pw_us: int
    current_ma: int


@dataclass
class RehaStim2Emulator:
    """A RehaStim2 in ScienceMode2 on a pty.

    Parameters
    ----------
    watchdog_s : the device stops stimulating when no command came for this long.
    init_every_s : the device repeats Init this often until the PC acknowledges it.
    answer : False = the device goes silent (a pulled cable) from now on.
    """

    watchdog_s: float = 1.0
    init_every_s: float = 0.2
    answer: bool = True
    violations: list[str] = field(default_factory=list)
    updates: list[Update] = field(default_factory=list)
    commands: list[int] = field(default_factory=list)
    mode: int = START_MODE
    pw_us: int = 0
    current_ma: int = 0
    frequency_hz: float = 0.0
    watchdog_expired: int = 0
    stops: int = 0
    refuse: dict[int, int] = field(default_factory=dict)
    """command -> a negative result code its next occurrence is answered with (once)."""

    def __post_init__(self) -> None:
        self.master, self._slave, self.port = open_pty_held()
        self.connected = False
        self._expect_number: int | None = None
        self._last_cmd_s = time.monotonic()
        self._init_number = 0x0F  # a number that must be stuffed: checks the PC's unstuffing
        self._closing = threading.Event()
        self._buf = bytearray()
        self._escaped = False
        self._stopped_itself = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="rehastim-emulator",
                                        daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------------- test controls
    def stimulating(self) -> bool:
        """True while pulses with PW > 0 and current > 0 leave the device."""
        return self.mode == RUNNING and self.pw_us > 0 and self.current_ma > 0

    def press_emergency_switch(self) -> None:
        """The patient hits the device's own emergency switch: stimulation stops."""
        self.stimulation_error(-1)

    def stimulation_error(self, code: int) -> None:
        """The device stops on its own and says why (-1 emergency switch, -2 electrode,
        -3 stimulation module)."""
        with self._lock:
            self._stop_stimulation()
            self._stopped_itself = True  # an update already on its way is no fault of the PC
            self._write(device_frame(0, STIM_ERROR, bytes((code & 0xFF,))))

    def close(self) -> None:
        """Stop the emulator thread and close the master side."""
        self._closing.set()
        self._thread.join(2.0)
        os.close(self._slave)
        os.close(self.master)

    # ------------------------------------------------------------------------- device
    def _write(self, data: bytes) -> None:
        if self.answer:
            with contextlib.suppress(OSError):
                os.write(self.master, data)

    def _stop_stimulation(self) -> None:
        self.mode, self.pw_us = START_MODE, 0

    def _loop(self) -> None:
        import select

        last_init = 0.0
        while not self._closing.is_set():
            now = time.monotonic()
            with self._lock:
                if not self.connected and now - last_init >= self.init_every_s:
                    self._write(device_frame(self._init_number, INIT, b"\x01"))
                    last_init = now
                if (self.connected and self.mode != START_MODE
                        and now - self._last_cmd_s > self.watchdog_s):
                    self.watchdog_expired += 1
                    self._stop_stimulation()
            ready, _, _ = select.select([self.master], [], [], 0.01)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:  # the slave side is closed: wait for the next open
                time.sleep(0.01)
                continue
            with self._lock:
                self._receive(data)

    def _receive(self, data: bytes) -> None:
        for b in data:
            if self._escaped:  # after a stuffing byte: never a delimiter (the header's
                self._escaped = False  # stuffed checksum may be 0xF0 or 0x0F)
                self._buf.append(b)
            elif b == F0:
                if self._buf:
                    self.violations.append(f"start byte inside a frame: {bytes(self._buf)!r}")
                self._buf = bytearray((b,))
            elif not self._buf:
                self.violations.append(f"byte 0x{b:02X} outside a frame")
            elif b == F_STOP:
                self._buf.append(b)
                frame, self._buf = bytes(self._buf), bytearray()
                self._frame(frame)
            else:
                self._escaped = b == STUFF
                self._buf.append(b)

    def _frame(self, frame: bytes) -> None:
        if len(frame) < 8:
            self.violations.append(f"frame of {len(frame)} bytes: {frame!r}")
            return
        if frame[1] != STUFF or frame[3] != STUFF:
            self.violations.append(f"checksum/length not stuffed: {frame!r}")
            return
        checksum, length, body = frame[2] ^ KEY, frame[4] ^ KEY, frame[5:-1]
        if length != len(body):
            self.violations.append(f"length {length} != {len(body)} stuffed data bytes")
            return
        if checksum != crc8_bitwise(body):
            self.violations.append(f"bad checksum in {frame!r}")
            return
        data = bytearray()
        it = iter(body)
        for b in it:
            if b == STUFF:
                nxt = next(it, None)
                if nxt is None:
                    self.violations.append("frame ends with a stuffing byte")
                    return
                data.append(nxt ^ KEY)
            elif b in (F0, F_STOP):
                self.violations.append(f"unstuffed 0x{b:02X} in the data")
                return
            else:
                data.append(b)
        if len(data) < 2:
            self.violations.append("no packet number and command")
            return
        self._command(data[0], data[1], bytes(data[2:]))

    def _command(self, number: int, command: int, params: bytes) -> None:
        self._last_cmd_s = time.monotonic()
        self.commands.append(command)
        if command == INIT_ACK:
            if number != self._init_number or params != b"\x00":
                self.violations.append(f"InitAck {number} {params!r} for Init {self._init_number}")
            self.connected = True
            return
        if not self.connected:
            self.violations.append(f"command 0x{command:02X} before the Init handshake")
            return
        if self._expect_number is not None and number != self._expect_number:
            self.violations.append(f"packet number {number}, expected {self._expect_number}")
        self._expect_number = (number + 1) % 256
        if command == WATCHDOG:
            return
        if command in self.refuse:
            result, extra = self.refuse.pop(command), b""
        else:
            result, extra = self._execute(command, params)
        if result is None:
            self._write(device_frame(number, UNKNOWN))
            self.violations.append(f"unknown command 0x{command:02X}")
            return
        self._write(device_frame(number, command + 1, bytes((result & 0xFF,)) + extra))

    def _execute(self, command: int, params: bytes) -> tuple[int | None, bytes]:
        if command == GET_MODE:
            return OK, bytes((self.mode,))
        if command == STOP_CLM:
            self.stops += 1
            self._stop_stimulation()
            return OK, b""
        if command == INIT_CLM:
            return self._init_channel_list(params), b""
        if command == START_CLM:
            return self._start_channel_list(params), b""
        return None, b""

    def _bad(self, message: str) -> int:
        self.violations.append(message)
        return PARAMETER_ERROR

    def _init_channel_list(self, p: bytes) -> int:
        if self.mode != START_MODE:
            self.violations.append("InitChannelListMode while not in start mode")
            return WRONG_MODE
        if len(p) != 7:
            return self._bad(f"InitChannelListMode with {len(p)} parameter bytes, not 7")
        lf_factor, active, lf_channels, group, msb, lsb, execution = p
        main_coded = (msb << 8) | lsb
        period_ms = main_coded * 0.5 + 1.0
        if lf_factor > 7 or active == 0 or lf_channels & ~active or group > 255 or \
                execution > 1 or not 8.0 <= period_ms <= 1024.5:
            return self._bad(f"InitChannelListMode parameters out of range: {p!r}")
        self.active_channels = [ch + 1 for ch in range(8) if active >> ch & 1]
        self._stopped_itself = False
        self.frequency_hz = 1000.0 / period_ms
        self.mode = INITIALISED
        return OK

    def _start_channel_list(self, p: bytes) -> int:
        if self.mode == START_MODE:
            if not self._stopped_itself:
                self.violations.append("StartChannelListMode before InitChannelListMode")
            return WRONG_MODE
        if len(p) != 4 * len(self.active_channels):
            return self._bad(f"StartChannelListMode: {len(p)} bytes for "
                             f"{len(self.active_channels)} channels")
        mode, msb, lsb, current = p[:4]  # one channel in these tests
        pw = (msb << 8) | lsb
        if mode > 2 or msb > 1 or pw > 500 or current > 126:
            return self._bad(f"StartChannelListMode out of range: mode {mode} pw {pw} "
                             f"current {current}")
        self.pw_us = 20 if 0 < pw < 20 else pw  # the firmware's minimum
        self.current_ma = current
        self.mode = RUNNING
        self.updates.append(Update(time.monotonic(), pw, current))
        return OK


@dataclass
class GoniometerEmulator:
    """A microcontroller streaming ``$KNEE,<angle>,<button>*<xor>`` lines on a pty.

    Parameters
    ----------
    angle_deg : the angle to send at monotonic time t (None = send nothing: cable pulled).
    rate_hz : lines per second.
    """

    angle_deg: Callable[[float], float | None]
    rate_hz: float = 500.0
    button: int = 0
    garbage: bool = False
    lines: int = 0

    def __post_init__(self) -> None:
        self.master, self.port = open_pty()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="goniometer-emulator",
                                        daemon=True)
        self._thread.start()

    @staticmethod
    def line(angle_deg: float, button: int = 0) -> bytes:
        """One line of the protocol, checksum included."""
        body = f"KNEE,{angle_deg:.3f},{button}".encode()
        xor = 0
        for b in body:
            xor ^= b
        return b"$" + body + f"*{xor:02X}\r\n".encode()

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._closing.is_set():
            now = time.monotonic()
            value = self.angle_deg(now)
            if self.garbage:
                out = b"$KNEE,12.0,0*00\r\n\x00noise\r\n"
            elif value is None:
                out = b""
            else:
                out = self.line(value, self.button)
            if out:
                try:
                    os.write(self.master, out)
                    self.lines += 1
                except OSError:
                    pass
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        """Stop streaming, close the master side."""
        self._closing.set()
        self._thread.join(2.0)
        os.close(self.master)


class EmulatedChair:
    """A patient on the chair: the emulated RehaStim2's pulses drive a virtual knee, whose
    angle the emulated goniometer streams (both on ptys, on the real clock).

    Faults a test can inject: :meth:`freeze` (the sensor repeats one value), :attr:`pulled`
    (the goniometer cable is out: nothing arrives), :meth:`press_button` (the patient's button
    wired to the goniometer's microcontroller).
    """

    def __init__(self, knee: VirtualKnee, rate_hz: float = 250.0) -> None:
        self.knee = knee
        self.stim = RehaStim2Emulator()
        self.frozen_deg: float | None = None
        self.pulled = False
        self.last_angle_deg = 0.0
        self._t: float | None = None
        self._current_ma = 0
        self.gonio = GoniometerEmulator(self._angle, rate_hz=rate_hz)

    def _angle(self, now: float) -> float | None:
        if self._t is not None:
            stim = self.stim
            if stim.current_ma and stim.current_ma != self._current_ma:
                self._current_ma = stim.current_ma
                self.knee.set_current_ma(stim.current_ma)
            self.knee.set_pw(stim.pw_us if stim.stimulating() else 0.0)
            self.knee.advance(now - self._t)
        self._t = now
        if self.pulled:
            return None
        if self.frozen_deg is not None:
            return self.frozen_deg
        self.last_angle_deg = self.knee.read_angle_deg()
        return self.last_angle_deg

    def freeze(self) -> None:
        """The sensor sticks at its last value."""
        self.frozen_deg = self.last_angle_deg

    def press_button(self) -> None:
        """The patient presses the stop button."""
        self.gonio.button = 1

    def close(self) -> None:
        """Stop both emulators."""
        self.gonio.close()
        self.stim.close()
