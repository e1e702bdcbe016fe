"""Hardware emulated at its wire protocol on pseudo-terminals (the only mocks of the bridge).

:class:`RehaStim2Emulator` plays the stimulator side of ScienceMode2 on the master end of a
pty; the adapter opens the slave end (``emulator.port``) with pyserial as it would open
``/dev/ttyUSB0``. The emulator is written from the published protocol description, on its own
(it does not use :mod:`bridge.devices.sciencemode2`, so a mistake there is not mirrored here):
every frame is checked (start and stop byte, stuffing, length, CRC-8, packet number in
sequence, known command, parameter ranges, mode) and each violation is kept in
:attr:`violations`; the device answers as the RehaStim2 does: Init until InitAck, with its
version byte; each command executed in order after a response time of 10-100 ms and
acknowledged with its packet number and a result code; -1 for a damaged frame; UnknownCommand
echoing the command byte; StimulationError on its own; the 1.2 s watchdog that stops
stimulation, resets the modes and asks for Init again when the PC falls silent. It records
every pulse it delivers, so tests assert on the device's side. Faults a test injects: lost
frames and lost acknowledgements (one or all, per command), refused commands, stimulation
errors, a pulled and replugged cable behind a by-id style link.

:class:`GoniometerEmulator` streams ``$KNEE`` lines (docs/hardware.md) from a function of
time, e.g. the virtual knee.
"""

from __future__ import annotations

import contextlib
import os
import random
import termios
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
    """One StartChannelListMode the emulator executed: when, and what per channel."""

    t_s: float
    pw_us: int
    current_ma: int


@dataclass
class Pulse:
    """One stimulating pulse the device delivered (PW > 0 and current > 0)."""

    t_s: float
    pw_us: int
    current_ma: int


LOSE_ALL = -1
"""In :attr:`RehaStim2Emulator.lose_frames` / ``lose_acks``: every one from now on."""


def device_response_s(rng: random.Random) -> float:
    """One response time of the device: 10 ms at least, 17 ms on average (Hasomed gives
    10-24 ms on average), a tail up to the protocol's maximum of 100 ms."""
    return min(0.010 + rng.expovariate(1.0 / 0.007), 0.100)


@dataclass
class RehaStim2Emulator:
    """A RehaStim2 in ScienceMode2 on a pty.

    The device executes the commands in the order they arrive, each after a response time
    drawn by :func:`device_response_s`, and answers each with its acknowledgement (packet
    number echoed). Its stimulation is recorded pulse by pulse in :attr:`pulses` (on the
    stimulation period's grid, from the state in force at each pulse): the tests assert on
    what the device delivered, not on what the adapter believes.

    Parameters
    ----------
    watchdog_s : with no command for this long the device stops stimulating, resets its
        modes and asks for Init again (the RehaStim2: 1.2 s).
    init_every_s : the device repeats Init this often until the PC acknowledges it.
    answer : False = the device goes silent (its answers are lost) from now on.
    instant : answer at once (the old, flattering emulation; for framing tests only).
    link : a path the emulator keeps as a symlink to its pty, as udev's
        ``/dev/serial/by-id`` link: :meth:`unplug` removes it, :meth:`replug` points it at a
        new pty.
    seed : of the response times.
    version : the protocol version byte of its Init.
    """

    watchdog_s: float = 1.2
    init_every_s: float = 0.2
    answer: bool = True
    instant: bool = False
    link: str | None = None
    seed: int = 0
    version: int = 1
    violations: list[str] = field(default_factory=list)
    updates: list[Update] = field(default_factory=list)
    pulses: list[Pulse] = field(default_factory=list)
    commands: list[int] = field(default_factory=list)
    arrivals: list[tuple[float, int]] = field(default_factory=list)
    """(time, command) of every frame that reached the device."""
    mode: int = START_MODE
    pw_us: int = 0
    current_ma: int = 0
    frequency_hz: float = 0.0
    watchdog_expired: int = 0
    watchdog_expired_at: list[float] = field(default_factory=list)
    stops: int = 0
    refuse: dict[int, int] = field(default_factory=dict)
    """command -> a negative result code its next occurrence is answered with (once)."""
    lose_frames: dict[int, int] = field(default_factory=dict)
    """command -> how many of its next frames are lost on the way to the device (LOSE_ALL:
    every one): the device never sees them (no effect, no answer, no watchdog reset)."""
    lose_acks: dict[int, int] = field(default_factory=dict)
    """command -> how many of its next acknowledgements are lost on the way back (the device
    executed the command)."""

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self.connected = False
        self._expect_number: int | None = None
        self._last_cmd_s = time.monotonic()
        self._init_number = 0x0F  # a number that must be stuffed: checks the PC's unstuffing
        self._closing = threading.Event()
        self._buf = bytearray()
        self._escaped = False
        self._stopped_itself = False
        self._lock = threading.Lock()
        self._queue: list[tuple[float, int, int, bytes]] = []  # due, number, command, params
        self._next_pulse_s: float | None = None
        self.active_channels: list[int] = []
        self._plugged = False
        self._plug()
        self._thread = threading.Thread(target=self._loop, name="rehastim-emulator",
                                        daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------------- test controls
    @property
    def port(self) -> str:
        """The path the adapter opens (the link, if any, else the pty)."""
        return self.link or self.pty_path

    def stimulating(self) -> bool:
        """True while pulses with PW > 0 and current > 0 leave the device."""
        return self.mode == RUNNING and self.pw_us > 0 and self.current_ma > 0

    def last_pulse_s(self) -> float | None:
        """Time of the last stimulating pulse delivered so far (None: none yet)."""
        with self._lock:
            self._advance_pulses(time.monotonic())
            return self.pulses[-1].t_s if self.pulses else None

    def pulses_between(self, t0_s: float, t1_s: float) -> list[Pulse]:
        """Stimulating pulses delivered in [t0_s, t1_s)."""
        with self._lock:
            self._advance_pulses(time.monotonic())
            return [p for p in self.pulses if t0_s <= p.t_s < t1_s]

    def press_emergency_switch(self) -> None:
        """The patient hits the device's own emergency switch: stimulation stops."""
        self.stimulation_error(-1)

    def stimulation_error(self, code: int) -> None:
        """The device stops on its own and says why (-1 emergency switch, -2 electrode,
        -3 stimulation module)."""
        with self._lock:
            self._advance_pulses(time.monotonic())
            self._stop_stimulation()
            self._stopped_itself = True  # an update already on its way is no fault of the PC
            self._write(device_frame(0, STIM_ERROR, bytes((code & 0xFF,))))

    def unplug(self) -> None:
        """The USB cable comes out: the port and its path vanish; the device goes on
        stimulating until its watchdog stops it."""
        with self._lock:
            if not self._plugged:
                return
            self._plugged = False
            if self.link is not None:
                with contextlib.suppress(OSError):
                    os.unlink(self.link)
            os.close(self._slave)
            os.close(self.master)
            self._buf, self._escaped = bytearray(), False

    def replug(self) -> None:
        """The cable goes back in: a new pty behind the same link."""
        with self._lock:
            self._plug()

    def close(self) -> None:
        """Stop the emulator thread and close the master side."""
        self._closing.set()
        self._thread.join(2.0)
        self.unplug()

    # ------------------------------------------------------------------------- device
    def _plug(self) -> None:
        self.master, self._slave, self.pty_path = open_pty_held()
        self._raw_attrs = termios.tcgetattr(self._slave)
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)
            os.symlink(self.pty_path, self.link)
        self._plugged = True

    def _reset_termios(self) -> None:
        """Back to the pty's own raw settings while no PC is connected: a pty drops the
        parity flag pyserial sets (8E1), and pyserial's next open of it then fails (EINVAL);
        a real USB tty has no such quirk. Harmless to an adapter that has it open (raw
        either way; a pty has no baud rate)."""
        if self._plugged:
            with contextlib.suppress(OSError, termios.error):
                termios.tcsetattr(self._slave, termios.TCSANOW, self._raw_attrs)

    def _write(self, data: bytes) -> None:
        if self.answer and self._plugged:
            with contextlib.suppress(OSError):
                os.write(self.master, data)

    def _stop_stimulation(self) -> None:
        self.mode, self.pw_us = START_MODE, 0
        self._next_pulse_s = None

    def _advance_pulses(self, until_s: float) -> None:
        """Deliver the pulses due before ``until_s`` with the state in force now."""
        if self.mode != RUNNING or self._next_pulse_s is None or not self.frequency_hz:
            return
        period = 1.0 / self.frequency_hz
        while self._next_pulse_s < until_s:
            if self.pw_us > 0 and self.current_ma > 0:
                self.pulses.append(Pulse(self._next_pulse_s, self.pw_us, self.current_ma))
            self._next_pulse_s += period

    def _watchdog(self, now: float) -> None:
        expiry = self._last_cmd_s + self.watchdog_s
        if self.connected and now > expiry:
            self._advance_pulses(expiry)  # pulses end at the expiry, not when we notice
            self.watchdog_expired += 1
            self.watchdog_expired_at.append(expiry)
            self._stop_stimulation()
            self._queue.clear()
            self.connected = False  # the device resets its modes and asks for Init again
            self._expect_number = None

    def _loop(self) -> None:
        import select

        last_init = 0.0
        while not self._closing.is_set():
            now = time.monotonic()
            with self._lock:
                self._watchdog(now)
                if not self.connected and now - last_init >= self.init_every_s:
                    self._reset_termios()
                    self._write(device_frame(self._init_number, INIT, bytes((self.version,))))
                    last_init = now
                while self._queue and self._queue[0][0] <= now:
                    due, number, command, params = self._queue.pop(0)
                    self._advance_pulses(due)
                    self._execute_and_answer(number, command, params)
                self._advance_pulses(now)
                plugged, master = self._plugged, self.master
                wait = 0.005 if self._queue else 0.01
            if not plugged:
                time.sleep(0.01)
                continue
            try:
                ready, _, _ = select.select([master], [], [], wait)
            except (OSError, ValueError):  # unplugged meanwhile
                continue
            if not ready:
                continue
            try:
                data = os.read(master, 4096)
            except OSError:  # the slave side is closed: wait for the next open
                time.sleep(0.01)
                continue
            with self._lock:
                if self._plugged and master == self.master:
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

    @staticmethod
    def _unstuff(body: bytes) -> bytes | None:
        data = bytearray()
        it = iter(body)
        for b in it:
            if b == STUFF:
                nxt = next(it, None)
                if nxt is None:
                    return None
                data.append(nxt ^ KEY)
            elif b in (F0, F_STOP):
                return None
            else:
                data.append(b)
        return bytes(data)

    def _transfer_error(self, body: bytes) -> None:
        """A frame that arrived damaged: the device answers the command it can still read
        with result -1 (transfer error)."""
        data = self._unstuff(body)
        if data is not None and len(data) >= 2 and self.connected:
            self._answer(data[0], data[1] + 1, bytes((TRANSFER_ERROR & 0xFF,)))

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
            self._transfer_error(body)
            return
        if checksum != crc8_bitwise(body):
            self.violations.append(f"bad checksum in {frame!r}")
            self._transfer_error(body)
            return
        data = self._unstuff(body)
        if data is None:
            self.violations.append(f"bad stuffing in {frame!r}")
            return
        if len(data) < 2:
            self.violations.append("no packet number and command")
            return
        self._arrive(data[0], data[1], bytes(data[2:]))

    @staticmethod
    def _take(counts: dict[int, int], command: int) -> bool:
        """One of ``command``'s losses (True), counted down."""
        left = counts.get(command, 0)
        if left == 0:
            return False
        if left > 0:
            counts[command] = left - 1
        return True

    def _arrive(self, number: int, command: int, params: bytes) -> None:
        if self._take(self.lose_frames, command):
            if self._expect_number is not None:  # a gap the test made, not the PC's fault
                self._expect_number = (number + 1) % 256
            return  # lost on the wire: the device never saw it
        now = time.monotonic()
        self._last_cmd_s = now
        self.arrivals.append((now, command))
        self.commands.append(command)
        if command == INIT_ACK:
            if number != self._init_number or params != b"\x00":
                self.violations.append(f"InitAck {number} {params!r} for Init {self._init_number}")
            self.connected = True
            self._expect_number = None
            return
        if not self.connected:
            self.violations.append(f"command 0x{command:02X} before the Init handshake")
            return
        if self._expect_number is not None and number != self._expect_number:
            self.violations.append(f"packet number {number}, expected {self._expect_number}")
        self._expect_number = (number + 1) % 256
        if command == WATCHDOG:
            return
        # executed in order, each after its response time
        due = now if self.instant else now + device_response_s(self._rng)
        if self._queue:
            due = max(due, self._queue[-1][0])
        self._queue.append((due, number, command, params))

    def _answer(self, number: int, command: int, params: bytes) -> None:
        if self._take(self.lose_acks, command - 1):
            return
        self._write(device_frame(number, command, params))

    def _execute_and_answer(self, number: int, command: int, params: bytes) -> None:
        if command in self.refuse:
            result, extra = self.refuse.pop(command), b""
        else:
            result, extra = self._execute(command, params)
        if result is None:
            self.violations.append(f"unknown command 0x{command:02X}")
            self._write(device_frame(number, UNKNOWN, bytes((command,))))  # echoes it
            return
        self._answer(number, command + 1, bytes((result & 0xFF,)) + extra)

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
        if self.mode != RUNNING:  # the first pulse goes at once, then one per period
            self._next_pulse_s = time.monotonic()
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

    def __init__(self, knee: VirtualKnee, rate_hz: float = 250.0,
                 stim_link: str | None = None) -> None:
        self.knee = knee
        self.stim = RehaStim2Emulator(link=stim_link)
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
