"""Hasomed RehaStim2 stimulator adapter (ScienceMode2 channel list mode over pyserial).

Life of a run, as the runner drives it through :class:`~bridge.safety.GuardedStimulator`:

1. ``set_pw_us(0)`` (arm), ``set_current_ma``, ``set_frequency_hz``: the last one sends
   InitChannelListMode at the plan's frequency and waits for its acknowledgement (outside the
   control loop, so it may block);
2. every tick ``set_pw_us(pw)``: never blocks; it stores the newest PW for the writer thread,
   which sends StartChannelListMode (single pulses, the run's current) whenever the wanted PW
   differs from the one the device has, waiting for each acknowledgement before the next and
   sending at most one update per stimulation period (the device applies the newest at its
   next pulse), except PW 0, which goes at once; values arriving meanwhile are coalesced;
3. ``stop()``: StopChannelListMode, synchronously; safe to call twice, never raises.

A reader thread answers the device's Init (the connection handshake), collects
acknowledgements and watches for StimulationError (emergency switch, electrode, module); the
writer sends a Watchdog when nothing else was sent for ``watchdog_s``, so the device keeps
stimulating only while the bridge lives. An error (negative acknowledgement, no answer within
``ack_timeout_s``, StimulationError, a closed port) is kept and raised by the next
``set_pw_us``: the runner then sets PW 0, calls ``stop()`` and reports ``bridge_error``.

Hard limits of the adapter, whatever the caller sends: PW at most ``max_pw_us`` (clamped),
current at most ``max_current_ma`` (refused), frequency within the device's 8 .. 1024.5 ms
period. PWs of 1 .. 19 us are sent as 0: the firmware would raise them to 20 us, more charge
than the controller asked for.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

from bridge.devices import sciencemode2 as sm2
from bridge.devices.sciencemode2 import Command, Packet
from bridge.devices.serialport import open_serial

log = logging.getLogger(__name__)


class StimulatorError(RuntimeError):
    """The RehaStim2 refused a command, did not answer, or reported a stimulation error."""


class RehaStim2Stimulator:
    """One RehaStim2 channel on the quadriceps (the :class:`~bridge.drivers.Stimulator` protocol).

    Parameters
    ----------
    port : serial device (e.g. ``/dev/ttyUSB0``), or an already open pyserial-like object
        (``read``, ``write``, ``close``).
    channel : stimulation channel 1..8.
    max_pw_us : the adapter's own PW ceiling (<= 500 us, the device's limit).
    max_current_ma : the adapter's own current ceiling (<= 126 mA).
    connect_timeout_s : how long to wait for the device's Init when opening.
    ack_timeout_s : how long a command may wait for its acknowledgement.
    watchdog_s : a Watchdog is sent when nothing else was sent for this long.
    """

    def __init__(self, port: str | Any, *, channel: int = 1, max_pw_us: float = 400.0,
                 max_current_ma: float = sm2.CURRENT_MAX_MA, connect_timeout_s: float = 5.0,
                 ack_timeout_s: float = 0.25, watchdog_s: float = 0.5) -> None:
        if not 0 < max_pw_us <= sm2.PW_MAX_US:
            raise ValueError(f"max_pw_us must be in (0, {sm2.PW_MAX_US}] us")
        if not 0 < max_current_ma <= sm2.CURRENT_MAX_MA:
            raise ValueError(f"max_current_ma must be in (0, {sm2.CURRENT_MAX_MA}] mA")
        sm2.channel_mask([channel])
        self.channel = channel
        self.max_pw_us = float(max_pw_us)
        self.max_current_ma = float(max_current_ma)
        self.ack_timeout_s = ack_timeout_s
        self.watchdog_s = watchdog_s
        self.current_ma = 0
        self.frequency_hz: float | None = None
        self.emergency = False
        """The device reported its emergency switch (see :class:`EmergencySwitch`)."""
        self.updates_sent = 0
        self.clamped_pw_count = 0
        self._port = (open_serial(port, sm2.BAUD_RATE, parity_even=True, timeout_s=0.02)
                      if isinstance(port, str) else port)
        self._number = 0
        self._io_lock = threading.Lock()          # one command/acknowledgement at a time
        self._wire_lock = threading.Lock()        # one frame at a time on the port
        self._state = threading.Condition()       # guards everything below
        self._acks: dict[int, Packet] = {}
        self._error: str | None = None
        self._initialised = False
        self._wanted_pw = 0
        self._device_pw: int | None = None
        self._last_sent_s = time.monotonic()
        self._next_update_s = 0.0
        self._connected = threading.Event()
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="rehastim-reader",
                                        daemon=True)
        self._writer = threading.Thread(target=self._write_loop, name="rehastim-writer",
                                        daemon=True)
        self._reader.start()
        if not self._connected.wait(connect_timeout_s):
            self.close()
            reason = f": {self._error}" if self._error else ""
            raise StimulatorError(f"no Init from the RehaStim2 within {connect_timeout_s:g} s "
                                  f"(is it switched on, in ScienceMode, on this port?){reason}")
        self._writer.start()

    # ------------------------------------------------------------------ Stimulator protocol
    def set_current_ma(self, current_ma: float) -> None:
        """Current of the next run (mA, rounded down to the device's 2 mA steps)."""
        if not (math.isfinite(current_ma) and 0 < current_ma <= self.max_current_ma):
            raise ValueError(f"current {current_ma!r} mA outside (0, {self.max_current_ma:g}]"
                             " (the adapter's limit)")
        self.current_ma = int(current_ma) // 2 * 2

    def set_frequency_hz(self, frequency_hz: float) -> None:
        """Initialise channel list mode at ``frequency_hz`` (blocks for the acknowledgement)."""
        params = sm2.init_channel_list_params([self.channel], frequency_hz)
        self._stop_channel_list()  # a run left initialised (e.g. by a crash) is re-initialised
        with self._state:
            self._wanted_pw, self._device_pw, self._error = 0, None, None
        self._command(Command.INIT_CHANNEL_LIST_MODE, params)
        self.frequency_hz = float(frequency_hz)
        with self._state:
            self._initialised = True
            self._state.notify_all()

    def set_pw_us(self, pw_us: float) -> None:
        """Newest PW for the writer thread (never blocks).

        A pending device error is raised by a PW > 0 during a run (between
        ``set_frequency_hz`` and ``stop``); PW 0 never raises, so the runner's PW 0 and
        stop after the error go through.
        """
        with self._state:
            pw = float(pw_us) if math.isfinite(pw_us) and pw_us > 0 else 0.0
            if self._error is not None and self._initialised and pw > 0:
                raise StimulatorError(self._error)
            if pw > self.max_pw_us:
                pw = self.max_pw_us
                self.clamped_pw_count += 1
            wanted = int(pw) if pw >= sm2.PW_MIN_US else 0
            if wanted != self._wanted_pw:
                self._wanted_pw = wanted
                self._state.notify_all()

    def stop(self) -> None:
        """StopChannelListMode; safe to call twice, logs instead of raising."""
        with self._state:
            self._wanted_pw = 0
            was_initialised, self._initialised = self._initialised, False
        if was_initialised:
            self._stop_channel_list()

    # -------------------------------------------------------------------------- life cycle
    def close(self) -> None:
        """Stop stimulating, end the threads, close the port."""
        if self._closing.is_set():
            return
        if self._connected.is_set():
            self.stop()
        self._closing.set()
        with self._state:
            self._state.notify_all()
        for thread in (self._writer, self._reader):
            if thread.is_alive():
                thread.join(1.0)
        self._port.close()

    @property
    def error(self) -> str | None:
        """The pending device error, if any."""
        return self._error

    @property
    def device_pw_us(self) -> int | None:
        """PW the device acknowledged last (None before the first update of a run)."""
        return self._device_pw

    # ------------------------------------------------------------------------------ wire
    def _stop_channel_list(self) -> None:
        try:
            self._command(Command.STOP_CHANNEL_LIST_MODE)
        except StimulatorError as exc:
            log.error("RehaStim2 stop: %s", exc)

    def _send(self, command: int, params: bytes = b"") -> int:
        with self._wire_lock:
            number = self._number
            self._number = (self._number + 1) % 256
            self._port.write(sm2.encode(number, command, params))
            self._last_sent_s = time.monotonic()
        return number

    def _command(self, command: Command, params: bytes = b"") -> Packet:
        """Send ``command`` and wait for its acknowledgement; raises on a negative result."""
        ack_code = command + 1
        with self._io_lock:
            with self._state:
                self._acks.pop(ack_code, None)
            try:
                number = self._send(command, params)
            except Exception as exc:  # a closed or unplugged port
                raise self._fail(f"{self._name(command)}: write failed: {exc}") from exc
            deadline = time.monotonic() + self.ack_timeout_s
            with self._state:
                while ack_code not in self._acks:
                    left = deadline - time.monotonic()
                    if left <= 0 or self._closing.is_set():
                        raise self._fail(f"{self._name(command)}: no acknowledgement within "
                                         f"{self.ack_timeout_s:g} s")
                    self._state.wait(left)
                ack = self._acks.pop(ack_code)
        if ack.number != number:
            log.warning("RehaStim2 %s acknowledged as packet %d, sent as %d", self._name(command),
                        ack.number, number)
        result = ack.signed(0) if ack.params else -1
        if result != 0:
            raise self._fail(f"{self._name(command)} refused: "
                             f"{sm2.RESULT_TEXT.get(result, f'error {result}')}")
        return ack

    @staticmethod
    def _name(command: Command) -> str:
        """The protocol's name of ``command`` (StartChannelListMode)."""
        return "".join(word.capitalize() for word in command.name.split("_"))

    def _fail(self, message: str) -> StimulatorError:
        with self._state:
            if self._error is None:
                self._error = message
            self._state.notify_all()
        return StimulatorError(message)

    def _read_loop(self) -> None:
        reader = sm2.FrameReader()
        while not self._closing.is_set():
            try:
                data = self._port.read(1)  # blocks up to the port timeout
                if data:
                    data += self._port.read(self._port.in_waiting)
            except Exception as exc:
                if not self._closing.is_set():
                    self._fail(f"serial port read failed: {exc}")
                return
            for frame in reader.feed(data):
                try:
                    self._on_packet(sm2.decode(frame))
                except sm2.FrameError as exc:
                    log.warning("RehaStim2: bad frame dropped (%s)", exc)

    def _on_packet(self, packet: Packet) -> None:
        if packet.command == Command.INIT:
            # the device asks for the handshake (at power-up, or after it lost us)
            with self._wire_lock:
                self._port.write(sm2.encode(packet.number, Command.INIT_ACK, b"\x00"))
            if self._connected.is_set():
                self._fail("the RehaStim2 restarted its connection (Init) during use")
            self._connected.set()
        elif packet.command == Command.STIMULATION_ERROR:
            code = packet.signed(0) if packet.params else 0
            if code == -1:
                self.emergency = True
            self._fail("RehaStim2 stimulation error: "
                       f"{sm2.STIMULATION_ERROR_TEXT.get(code, f'code {code}')}")
        elif packet.command == Command.UNKNOWN_COMMAND:
            self._fail("the RehaStim2 did not understand a command")
        else:
            with self._state:
                self._acks[packet.command] = packet
                self._state.notify_all()

    def _write_loop(self) -> None:
        while not self._closing.is_set():
            with self._state:
                self._state.wait_for(self._update_due, timeout=self.watchdog_s / 2)
                due, pw = self._update_due(), self._wanted_pw
            if self._closing.is_set():
                return
            hold_s = self._next_update_s - time.monotonic()
            if due and pw != 0 and hold_s > 0:
                # at most one update per stimulation period (the device applies the newest
                # at its next pulse anyway); a PW 0 arriving meanwhile wakes us and goes at once
                with self._state:
                    self._state.wait(hold_s)
            elif due:
                self._update(pw)
            elif time.monotonic() - self._last_sent_s >= self.watchdog_s:
                try:
                    self._send(Command.WATCHDOG)
                except Exception as exc:
                    self._fail(f"watchdog write failed: {exc}")

    def _update_due(self) -> bool:
        return (self._closing.is_set() or (self._initialised and self._error is None
                                           and self._wanted_pw != self._device_pw))

    def _update(self, pw: int) -> None:
        params = sm2.start_channel_list_params([(pw, self.current_ma)])
        try:
            self._command(Command.START_CHANNEL_LIST_MODE, params)
        except StimulatorError as exc:
            log.error("RehaStim2 update: %s", exc)
            return
        with self._state:
            if self._initialised:
                self._device_pw = pw
            self.updates_sent += 1
            self._next_update_s = time.monotonic() + 1.0 / (self.frequency_hz or 1000.0)


class EmergencySwitch:
    """The RehaStim2's own emergency switch as a :class:`~bridge.drivers.StopButton`."""

    def __init__(self, stimulator: RehaStim2Stimulator) -> None:
        self.stimulator = stimulator

    def pressed(self) -> bool:
        """True once the device reported its emergency switch."""
        return self.stimulator.emergency
