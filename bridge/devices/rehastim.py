"""Hasomed RehaStim2 stimulator adapter (ScienceMode2 channel list mode over pyserial).

Life of a run, as the runner drives it through :class:`~bridge.safety.GuardedStimulator`:

1. ``set_pw_us(0)`` (arm), ``set_current_ma``, ``set_frequency_hz``: the last one sends
   InitChannelListMode at the plan's frequency and waits for its acknowledgement (outside the
   control loop, so it may block; it also waits for a device that is reconnecting);
2. every tick ``set_pw_us(pw)``: never blocks; it stores the newest PW for the writer thread,
   which sends StartChannelListMode (single pulses, the run's current) whenever the wanted PW
   differs from the one last sent, one update in flight, at most one per stimulation period
   counted from its sending (the device applies the newest at its next pulse); values
   arriving meanwhile are coalesced. PW 0 goes at once, with current 0, also while an update
   still waits for its acknowledgement and also with a device error pending;
3. ``stop()``: PW 0 and current 0 at once, then StopChannelListMode, retried, and confirmed by
   GetStimulationMode (start mode). Unconfirmed after :data:`STOP_CONFIRM_S` from the call,
   the adapter falls silent (no Watchdog, the port closed), so the device's own watchdog
   (:data:`~bridge.devices.sciencemode2.DEVICE_WATCHDOG_S`) ends stimulation at most
   1.2 s after the last frame it got, and raises :class:`StimulatorError` with cause
   ``stop_unconfirmed`` (``stimulator_lost`` when the port itself is gone). Safe to call twice.

A reader thread answers the device's Init (the connection handshake, version byte checked),
matches acknowledgements to their commands by packet number, and watches for StimulationError
(emergency switch, electrode, module) and UnknownCommand. The writer sends a Watchdog when
nothing else was sent for ``watchdog_s``, and only while the device is safe to keep alive: a
run without a pending error, or between runs after a confirmed stop. An error (negative
acknowledgement, no answer within ``ack_timeout_s``, StimulationError, a closed port) is kept
and raised by the next ``set_pw_us`` with a PW > 0; its :attr:`StimulatorError.stop_cause`
says what the run's stored cause is (``electrode_error``, ``stimulator_lost``, else the
runner's ``bridge_error``).

A port that fails (a pulled USB cable) is closed and reopened by name once the device path
exists again; the device then asks for Init (after its watchdog reset) and the adapter is
usable for the next run. An already open port object cannot be reopened: the adapter then
logs that the device is out of use until the bridge restarts.

Hard limits of the adapter, whatever the caller sends: PW at most ``max_pw_us`` (clamped),
current at most ``max_current_ma`` (refused), frequency within the device's 8 .. 1024.5 ms
period. PWs of 1 .. 19 us are sent as 0: the firmware would raise them to 20 us, more charge
than the controller asked for.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

from bridge.devices import sciencemode2 as sm2
from bridge.devices.sciencemode2 import Command, Packet
from bridge.devices.serialport import USB_SERIAL_SYSFS, ftdi_latency_timer_ms, open_serial
from bridge.safety import StopCause

log = logging.getLogger(__name__)

ACK_TIMEOUT_S = 0.15
"""How long a command waits for its acknowledgement: the device's maximum response time
(0.1 s) plus twice the 16 ms an FTDI latency timer left at its Linux default can hold a
frame back, plus a few ms for the scheduler."""
STOP_RETRY_S = sm2.MAX_RESPONSE_S
"""In the stop path each StopChannelListMode and GetStimulationMode waits only the device's
maximum response time before the next attempt (an extra stop does no harm)."""
STOP_CONFIRM_S = 0.25
"""A stop must be confirmed within this time of its call, else the adapter falls silent. The
device's watchdog then ends stimulation 1.2 s after the last frame, all within 1.5 s of the
stop (0.25 + 1.2 s, 0.05 s left for the pty or USB path)."""
RECONNECT_POLL_S = 0.2
"""How often a lost port's path is looked for."""
RECONNECT_WAIT_S = 2.0
"""How long arming a run waits for a device that is reconnecting (its watchdog reset, 1.2 s,
then its Init)."""


class StimulatorError(RuntimeError):
    """The RehaStim2 refused a command, did not answer, or reported a stimulation error.

    Attributes
    ----------
    stop_cause : the run's stop cause this error means (``electrode_error``,
        ``stimulator_lost``, ``stop_unconfirmed``, ``patient_button``), None for the
        runner's default (``bridge_error``).
    """

    def __init__(self, message: str, stop_cause: StopCause | None = None) -> None:
        super().__init__(message)
        self.stop_cause = stop_cause


@dataclass
class _Pending:
    """A command sent that waits for its acknowledgement (by packet number)."""

    command: int
    ack: Packet | None = None


class RehaStim2Stimulator:
    """One RehaStim2 channel on the quadriceps (the :class:`~bridge.drivers.Stimulator` protocol).

    Parameters
    ----------
    port : serial device (e.g. ``/dev/ttyUSB0``, better its ``/dev/serial/by-id/...`` link,
        which comes back under the same name after a replug), or an already open pyserial-like
        object (``read``, ``write``, ``close``, ``in_waiting``).
    channel : stimulation channel 1..8.
    max_pw_us : the adapter's own PW ceiling (<= 500 us, the device's limit).
    max_current_ma : the adapter's own current ceiling (<= 126 mA).
    connect_timeout_s : how long to wait for the device's Init when opening.
    ack_timeout_s : how long a command may wait for its acknowledgement (:data:`ACK_TIMEOUT_S`).
    watchdog_s : a Watchdog is sent when nothing else was sent for this long.
    stop_confirm_s : the stop's confirmation deadline (:data:`STOP_CONFIRM_S`).
    latency_sysfs : where the USB-serial latency timer is looked for (a fake tree in tests);
        it is set to 1 ms where writable, with a warning when it stays larger.
    """

    def __init__(self, port: str | Any, *, channel: int = 1, max_pw_us: float = 400.0,
                 max_current_ma: float = sm2.CURRENT_MAX_MA, connect_timeout_s: float = 5.0,
                 ack_timeout_s: float = ACK_TIMEOUT_S, watchdog_s: float = 0.5,
                 stop_confirm_s: float = STOP_CONFIRM_S,
                 latency_sysfs: str = USB_SERIAL_SYSFS) -> None:
        if not 0 < max_pw_us <= sm2.PW_MAX_US:
            raise ValueError(f"max_pw_us must be in (0, {sm2.PW_MAX_US}] us")
        if not 0 < max_current_ma <= sm2.CURRENT_MAX_MA:
            raise ValueError(f"max_current_ma must be in (0, {sm2.CURRENT_MAX_MA}] mA")
        if not 0 < watchdog_s < sm2.DEVICE_WATCHDOG_S:
            raise ValueError(f"watchdog_s must be in (0, {sm2.DEVICE_WATCHDOG_S}) s")
        sm2.channel_mask([channel])
        self.channel = channel
        self.max_pw_us = float(max_pw_us)
        self.max_current_ma = float(max_current_ma)
        self.ack_timeout_s = ack_timeout_s
        self.watchdog_s = watchdog_s
        self.stop_confirm_s = stop_confirm_s
        self.current_ma = 0
        self.frequency_hz: float | None = None
        """The frequency the device delivers (the plan's, on the device's 0.5 ms grid)."""
        self.emergency = False
        """The device reported its emergency switch (see :class:`EmergencySwitch`)."""
        self.updates_sent = 0
        self.clamped_pw_count = 0
        self.reconnects = 0
        """Times the port was reopened after it failed or after an unconfirmed stop."""
        self.last_stop_s: float | None = None
        """How long the last confirmed stop took, from its call to GetStimulationMode's answer."""
        self._path: str | None = port if isinstance(port, str) else None
        self._latency_sysfs = latency_sysfs
        self.latency_timer_ms = (ftdi_latency_timer_ms(port, sysfs_root=latency_sysfs)
                                 if isinstance(port, str) else None)
        """The port's FTDI latency timer after setting it (None: the port has none)."""
        self._port: Any = (open_serial(port, sm2.BAUD_RATE, parity_even=True, timeout_s=0.02)
                           if isinstance(port, str) else port)
        self._number = 0
        self._wire_lock = threading.Lock()        # one frame at a time on the port
        self._update_lock = threading.Lock()      # the writer's decide-and-send of an update
        self._state = threading.Condition()       # guards everything below
        self._pending: dict[int, _Pending] = {}
        self._error: str | None = None
        self._error_cause: StopCause | None = None
        self._initialised = False
        self._needs_stop = False                  # channel list mode may be on in the device
        self._wanted_pw = 0
        self._device_pw: int | None = None
        self._sent_pw: int | None = None
        self._last_sent_s = time.monotonic()
        self._next_update_s = 0.0
        self._version_warned = False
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
                                  f"(is it switched on, in ScienceMode, on this port?){reason}",
                                  StopCause.STIMULATOR_LOST)
        self._writer.start()

    # ------------------------------------------------------------------ Stimulator protocol
    def set_current_ma(self, current_ma: float) -> None:
        """Current of the next run (mA, rounded down to the device's 2 mA steps)."""
        if not (math.isfinite(current_ma) and 0 < current_ma <= self.max_current_ma):
            raise ValueError(f"current {current_ma!r} mA outside (0, {self.max_current_ma:g}]"
                             " (the adapter's limit)")
        self.current_ma = int(current_ma) // 2 * 2

    def set_frequency_hz(self, frequency_hz: float) -> None:
        """Initialise channel list mode at ``frequency_hz`` (blocks for the acknowledgement).

        :attr:`frequency_hz` is then the frequency the device delivers (0.5 ms period grid).
        """
        params = sm2.init_channel_list_params([self.channel], frequency_hz)
        if not self._connected.wait(RECONNECT_WAIT_S):
            raise StimulatorError("the RehaStim2 is not connected (cable, power, or it has "
                                  "not asked for Init again yet)", StopCause.STIMULATOR_LOST)
        self.stop()  # a run left initialised (e.g. by a crash) is stopped and confirmed first
        with self._state:
            self._wanted_pw, self._device_pw, self._sent_pw = 0, None, None
            self._error, self._error_cause = None, None
            self._needs_stop = True
        self._command(Command.INIT_CHANNEL_LIST_MODE, params)
        self.frequency_hz = sm2.delivered_frequency_hz(frequency_hz)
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
                raise StimulatorError(self._error, self._error_cause)
            if pw > self.max_pw_us:
                pw = self.max_pw_us
                self.clamped_pw_count += 1
            wanted = int(pw) if pw >= sm2.PW_MIN_US else 0
            if wanted != self._wanted_pw:
                self._wanted_pw = wanted
                self._state.notify_all()

    def stop(self) -> None:
        """PW 0 and current 0, StopChannelListMode until GetStimulationMode confirms it.

        Raises :class:`StimulatorError` (cause ``stop_unconfirmed`` or ``stimulator_lost``)
        when it cannot be confirmed within ``stop_confirm_s``; the adapter has then fallen
        silent and closed the port, so the device's watchdog ends stimulation. Does nothing
        when no channel list mode was started since the last confirmed stop.
        """
        called_s = time.monotonic()
        with self._state:
            self._wanted_pw = 0
            self._initialised = False
            needs_stop = self._needs_stop
            self._state.notify_all()
        if not needs_stop:
            return
        with self._update_lock:  # an update being sent goes out before the PW 0 below
            pass
        self._confirm_stop(called_s)

    # -------------------------------------------------------------------------- life cycle
    def close(self) -> None:
        """Stop stimulating, end the threads, close the port."""
        if self._closing.is_set():
            return
        if self._connected.is_set():
            try:
                self.stop()
            except StimulatorError as exc:
                log.error("RehaStim2 close: %s", exc)
        self._closing.set()
        with self._state:
            self._state.notify_all()
        for thread in (self._writer, self._reader):
            if thread.is_alive():
                thread.join(5.0)  # a loaded machine: a reopen in flight ends first
        self._drop_port()

    @property
    def error(self) -> str | None:
        """The pending device error, if any."""
        return self._error

    @property
    def device_pw_us(self) -> int | None:
        """PW the device acknowledged last (None before the first update of a run)."""
        return self._device_pw

    @property
    def connected(self) -> bool:
        """True while the device has an acknowledged handshake with this adapter."""
        return self._connected.is_set()

    # ------------------------------------------------------------------------ stop path
    def _confirm_stop(self, called_s: float) -> None:
        deadline = called_s + self.stop_confirm_s
        if self._sent_pw is not None:  # channel list mode was started: PW 0, current 0
            pause = sm2.start_channel_list_params([(0, 0)])
            # at once, not behind an update waiting for its acknowledgement; a failure means
            # the port is gone, and the attempts below fail fast as well
            with contextlib.suppress(StimulatorError):
                self._send(Command.START_CHANNEL_LIST_MODE, pause, track=False)
        attempts = 0
        while (left := deadline - time.monotonic()) > 0:
            attempts += 1
            try:
                self._ask(Command.STOP_CHANNEL_LIST_MODE, b"", min(STOP_RETRY_S, left))
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                # asked also when the stop's acknowledgement was lost: the mode is the truth
                mode = self._ask(Command.GET_STIMULATION_MODE, b"", min(STOP_RETRY_S, left))
            except StimulatorError:
                break  # the port failed: nothing more can be sent
            if mode is not None and mode.params[:1] == b"\x00" and \
                    mode.params[1:2] == bytes((sm2.MODE_START,)):
                with self._state:
                    self._needs_stop = False
                self.last_stop_s = time.monotonic() - called_s
                if attempts > 1:
                    log.warning("RehaStim2 stop confirmed after %d attempts (%.0f ms)",
                                attempts, self.last_stop_s * 1e3)
                return
        gone = self._port is None
        lost = gone or self._error_cause is StopCause.STIMULATOR_LOST
        cause = StopCause.STIMULATOR_LOST if lost else StopCause.STOP_UNCONFIRMED
        why = "; its port is gone" if gone else "; it stopped answering" if lost else ""
        message = (f"the RehaStim2 did not confirm the stop within {self.stop_confirm_s:g} s "
                   f"({attempts} attempts{why}): the bridge "
                   f"stopped talking to it and closed the port, so its own watchdog ends "
                   f"stimulation within {sm2.DEVICE_WATCHDOG_S:g} s; the port is reopened "
                   "when the device asks for Init again")
        log.error("%s", message)
        with self._state:
            self._needs_stop = False  # nothing more the adapter can do: the watchdog stops it
        self._drop_port()
        self._fail(message, cause)
        raise StimulatorError(message, cause)

    def _ask(self, command: Command, params: bytes, timeout_s: float) -> Packet | None:
        """Send ``command`` and wait up to ``timeout_s`` for its acknowledgement (None: none)."""
        number = self._send(command, params)
        return self._await(number, timeout_s)

    # ------------------------------------------------------------------------------ wire
    def _send(self, command: int, params: bytes = b"", *, track: bool = True) -> int:
        """Write one frame; ``track``: its acknowledgement is kept for :meth:`_await`."""
        with self._wire_lock:
            port = self._port
            if port is None or (command != Command.INIT_ACK and not self._connected.is_set()):
                raise StimulatorError("the RehaStim2 is not connected",
                                      StopCause.STIMULATOR_LOST)
            number = self._number
            self._number = (self._number + 1) % 256
            if track:
                with self._state:
                    self._pending[number] = _Pending(command)
            try:
                port.write(sm2.encode(number, command, params))
                failure = None
            except Exception as exc:  # a closed or unplugged port
                failure = exc
                with self._state:
                    self._pending.pop(number, None)
            else:
                self._last_sent_s = time.monotonic()
        if failure is not None:
            self._lost(f"write failed: {failure}", port)
            raise StimulatorError(f"write failed: {failure}",
                                  StopCause.STIMULATOR_LOST) from failure
        return number

    def _await(self, number: int, timeout_s: float) -> Packet | None:
        deadline = time.monotonic() + timeout_s
        with self._state:
            pending = self._pending.get(number)
            while pending is not None and pending.ack is None and not self._closing.is_set():
                left = deadline - time.monotonic()
                if left <= 0 or self._pending.get(number) is not pending:
                    break
                self._state.wait(left)
            self._pending.pop(number, None)
            return pending.ack if pending is not None else None

    def _command(self, command: Command, params: bytes = b"") -> Packet:
        """Send ``command`` and wait for its acknowledgement; raises on a negative result."""
        ack = self._ask(command, params, self.ack_timeout_s)
        if ack is None:
            raise self._fail(f"{self._name(command)}: no acknowledgement within "
                             f"{self.ack_timeout_s:g} s", StopCause.STIMULATOR_LOST)
        self._check_result(command, ack)
        return ack

    def _check_result(self, command: int, ack: Packet) -> None:
        if ack.command == Command.UNKNOWN_COMMAND:
            echoed = f"0x{ack.params[0]:02X}" if ack.params else "?"
            raise self._fail(f"the RehaStim2 did not understand {self._name(command)} "
                             f"(it echoed command {echoed})")
        result = ack.signed(0) if ack.params else -1
        if result != 0:
            raise self._fail(f"{self._name(command)} refused: "
                             f"{sm2.RESULT_TEXT.get(result, f'error {result}')}")

    @staticmethod
    def _name(command: int) -> str:
        """The protocol's name of ``command`` (StartChannelListMode)."""
        try:
            return "".join(word.capitalize() for word in Command(command).name.split("_"))
        except ValueError:
            return f"command 0x{command:02X}"

    def _fail(self, message: str, cause: StopCause | None = None) -> StimulatorError:
        with self._state:
            if self._error is None:
                self._error, self._error_cause = message, cause
            self._state.notify_all()
        return StimulatorError(message, cause)

    def _drop_port(self) -> None:
        """Close the port (quietly) and forget the connection; the reader reopens by name."""
        with self._wire_lock:
            port, self._port = self._port, None
            self._connected.clear()
            if port is not None:
                try:
                    port.close()
                except Exception as exc:  # an unplugged port may fail to close
                    log.debug("RehaStim2: closing the port: %s", exc)
        with self._state:
            for pending in self._pending.values():
                pending.ack = None
            self._pending.clear()  # no acknowledgement will come on a closed port
            self._state.notify_all()

    def _lost(self, message: str, port: Any) -> None:
        """The port failed: end stimulation by the device's watchdog, reconnect if we can."""
        if self._port is not port or self._closing.is_set():
            return  # already dropped (an unconfirmed stop, a second failure)
        self._fail(f"the RehaStim2's port failed ({message})", StopCause.STIMULATOR_LOST)
        self._drop_port()
        if self._path is None:
            log.error("RehaStim2 lost (%s): the port was handed over open and cannot be "
                      "reopened; the device's watchdog ends stimulation within %g s; the "
                      "stimulator is out of use until the bridge restarts", message,
                      sm2.DEVICE_WATCHDOG_S)
        else:
            log.error("RehaStim2 lost (%s): the device's watchdog ends stimulation within "
                      "%g s; %s is reopened when it reappears", message,
                      sm2.DEVICE_WATCHDOG_S, self._path)

    def _reopen(self) -> Any | None:
        """Open the port again by name once its path exists (None: not yet)."""
        if self._path is None or not os.path.exists(self._path):
            return None
        try:
            port = open_serial(self._path, sm2.BAUD_RATE, parity_even=True, timeout_s=0.02)
        except Exception as exc:  # still settling (udev), or taken by another program
            log.debug("RehaStim2: reopening %s: %s", self._path, exc)
            return None
        if self._closing.is_set():  # closed meanwhile: the port is not ours to keep
            port.close()
            return None
        with self._wire_lock:
            self._port = port
        self.reconnects += 1
        # a replugged chip starts again at its default (16 ms)
        self.latency_timer_ms = ftdi_latency_timer_ms(self._path, sysfs_root=self._latency_sysfs)
        log.warning("RehaStim2: %s reopened; waiting for the device's Init", self._path)
        return port

    def _read_loop(self) -> None:
        try:
            self._read_frames()
        except Exception as exc:  # a bug must not end the reader silently
            log.exception("RehaStim2 reader thread failed")
            self._fail(f"the RehaStim2 reader failed: {exc}", StopCause.STIMULATOR_LOST)
            self._drop_port()  # silent: the device's watchdog ends stimulation

    def _read_frames(self) -> None:
        reader = sm2.FrameReader()
        while not self._closing.is_set():
            port = self._port
            if port is None:
                if self._path is None:
                    return  # logged by _lost: nothing to reopen
                if self._reopen() is None:
                    self._closing.wait(RECONNECT_POLL_S)
                reader = sm2.FrameReader()
                continue
            try:
                data = port.read(1)  # blocks up to the port timeout
                if data:
                    data += port.read(port.in_waiting)
            except Exception as exc:
                if self._closing.is_set():
                    return
                if port is self._port:
                    self._lost(f"read failed: {exc}", port)
                continue
            for frame in reader.feed(data):
                try:
                    self._on_packet(sm2.decode(frame))
                except sm2.FrameError as exc:
                    log.warning("RehaStim2: bad frame dropped (%s)", exc)

    def _on_packet(self, packet: Packet) -> None:
        if packet.command == Command.INIT:
            self._on_init(packet)
        elif packet.command == Command.STIMULATION_ERROR:
            code = packet.signed(0) if packet.params else 0
            if code == -1:
                self.emergency = True
            cause = {-1: StopCause.PATIENT_BUTTON,
                     -2: StopCause.ELECTRODE_ERROR}.get(code)
            log.error("RehaStim2 stimulation error: %s",
                      sm2.STIMULATION_ERROR_TEXT.get(code, f"code {code}"))
            self._fail("RehaStim2 stimulation error: "
                       f"{sm2.STIMULATION_ERROR_TEXT.get(code, f'code {code}')}", cause)
        else:
            with self._state:
                pending = self._pending.get(packet.number)
                if pending is not None and packet.command in (pending.command + 1,
                                                              Command.UNKNOWN_COMMAND):
                    pending.ack = packet
                    self._state.notify_all()
                    return
            if packet.command == Command.UNKNOWN_COMMAND:
                echoed = f"0x{packet.params[0]:02X}" if packet.params else "?"
                self._fail(f"the RehaStim2 did not understand command {echoed}")
            else:  # late (after its timeout) or an answer to a fire-and-forget PW 0
                log.debug("RehaStim2: acknowledgement 0x%02X of packet %d not awaited",
                          packet.command, packet.number)

    def _on_init(self, packet: Packet) -> None:
        """The device asks for the handshake (at power-up, after its watchdog reset)."""
        version = packet.params[0] if packet.params else None
        if version != sm2.PROTOCOL_VERSION:
            if not self._version_warned:
                self._version_warned = True
                log.error("RehaStim2 Init with protocol version %s; this adapter speaks "
                          "ScienceMode2 version %d: not answered", version,
                          sm2.PROTOCOL_VERSION)
            self._fail(f"the RehaStim2 speaks protocol version {version}, not "
                       f"{sm2.PROTOCOL_VERSION}")
            return
        with self._wire_lock:
            port = self._port
            if port is None:
                return
            try:
                port.write(sm2.encode(packet.number, Command.INIT_ACK, b"\x00"))
            except Exception as exc:
                log.error("RehaStim2: InitAck not written: %s", exc)
                return
            self._last_sent_s = time.monotonic()
        with self._state:
            in_run = self._initialised
            self._needs_stop = False  # the device comes out of a reset in start mode
        if in_run:
            self._fail("the RehaStim2 restarted its connection (Init) during the run: its "
                       "watchdog or a power loss reset it", StopCause.STIMULATOR_LOST)
        elif self._connected.is_set():
            log.warning("RehaStim2 asked for Init again between runs (its watchdog or a "
                        "power loss reset it): answered")
        if self.reconnects:
            log.warning("RehaStim2 connected again (handshake %d)", self.reconnects + 1)
        self._connected.set()

    # ---------------------------------------------------------------------------- writer
    def _write_loop(self) -> None:
        try:
            self._write_updates()
        except Exception as exc:  # a bug must not end the writer silently
            log.exception("RehaStim2 writer thread failed")
            self._fail(f"the RehaStim2 writer failed: {exc}", StopCause.STIMULATOR_LOST)
            self._drop_port()  # silent: the device's watchdog ends stimulation

    def _write_updates(self) -> None:
        inflight: tuple[int, int, float] | None = None  # number, pw, sent
        while not self._closing.is_set():
            with self._state:
                self._state.wait(self._writer_sleep_s(inflight))
                if self._closing.is_set():
                    return
                if inflight is not None:
                    inflight = self._settle(inflight)
            with self._update_lock:
                inflight = self._maybe_update(inflight)
            if (time.monotonic() - self._last_sent_s >= self.watchdog_s
                    and self._may_feed_watchdog()):
                try:
                    self._send(Command.WATCHDOG, track=False)
                except StimulatorError as exc:
                    log.debug("RehaStim2 watchdog: %s", exc)

    def _writer_sleep_s(self, inflight: tuple[int, int, float] | None) -> float:
        """Until the watchdog, the in-flight update's timeout or the next update is due (the
        reader's acknowledgement and a new PW wake the writer earlier)."""
        now = time.monotonic()
        sleep = self.watchdog_s - (now - self._last_sent_s)
        if inflight is not None:
            sleep = min(sleep, inflight[2] + self.ack_timeout_s - now)
        wanted = self._update_wanted()
        if wanted == 0:
            sleep = 0.0
        elif wanted is not None and inflight is None:
            sleep = min(sleep, self._next_update_s - now)
        return max(sleep, 0.001)

    def _update_wanted(self) -> int | None:
        """The PW to send now, if one is due (called with the state held)."""
        if not self._connected.is_set():
            return None
        if self._error is not None or not self._initialised:
            # PW 0 goes also with an error pending; stop() sends its own
            return 0 if self._initialised and self._sent_pw not in (0, None) else None
        return self._wanted_pw if self._wanted_pw != self._sent_pw else None

    def _settle(self, inflight: tuple[int, int, float]) -> tuple[int, int, float] | None:
        """The in-flight update's acknowledgement, or its timeout (state held)."""
        number, pw, sent_s = inflight
        pending = self._pending.get(number)
        if pending is not None and pending.ack is not None:
            self._pending.pop(number)
            try:
                self._check_result(Command.START_CHANNEL_LIST_MODE, pending.ack)
            except StimulatorError as exc:
                log.error("RehaStim2 update: %s", exc)
                return None
            if self._initialised:
                self._device_pw = pw
            self.updates_sent += 1
            return None
        if pending is None or time.monotonic() - sent_s > self.ack_timeout_s:
            self._pending.pop(number, None)
            if self._initialised:
                timeout = self._fail(f"StartChannelListMode: no acknowledgement within "
                                     f"{self.ack_timeout_s:g} s", StopCause.STIMULATOR_LOST)
                log.error("RehaStim2 update: %s", timeout)
            return None
        return inflight

    def _maybe_update(self, inflight: tuple[int, int, float] | None,
                      ) -> tuple[int, int, float] | None:
        with self._state:
            pw = self._update_wanted()
            if pw is None:
                return inflight
            now = time.monotonic()
            # PW 0 overtakes an update waiting for its acknowledgement and the period's hold
            if pw != 0 and (inflight is not None or now < self._next_update_s):
                return inflight
            current = self.current_ma if pw > 0 else 0
        try:
            number = self._send(Command.START_CHANNEL_LIST_MODE,
                                sm2.start_channel_list_params([(pw, current)]))
        except StimulatorError as exc:
            self._fail(f"StartChannelListMode: {exc}", exc.stop_cause)
            return inflight
        with self._state:
            self._sent_pw = pw
            # one update per stimulation period, counted from the sending (not the ack)
            self._next_update_s = time.monotonic() + 1.0 / (self.frequency_hz or 1000.0)
            if inflight is not None:  # the overtaken update: its ack is no longer awaited
                self._pending.pop(inflight[0], None)
        return (number, pw, time.monotonic())

    def _may_feed_watchdog(self) -> bool:
        """Keep the device alive only while that is safe: a run without an error, or between
        runs once the stop was confirmed (an unconfirmed stop has closed the port)."""
        with self._state:
            if not self._connected.is_set():
                return False
            if self._initialised:
                return self._error is None
            return not self._needs_stop


class EmergencySwitch:
    """The RehaStim2's own emergency switch as a :class:`~bridge.drivers.StopButton`."""

    def __init__(self, stimulator: RehaStim2Stimulator) -> None:
        self.stimulator = stimulator

    def pressed(self) -> bool:
        """True once the device reported its emergency switch."""
        return self.stimulator.emergency
