"""Opening a serial port with pyserial, imported only here and only when a port is opened
(the bridge, the simulated knee and the tests of the rest run without the extra); the FTDI
USB-serial latency timer (:func:`ftdi_latency_timer_ms`)."""

from __future__ import annotations

import logging
import os
from typing import Any

log = logging.getLogger(__name__)


def open_serial(port: str, baudrate: int, *, parity_even: bool, timeout_s: float) -> Any:
    """``port`` opened 8 data bits, one stop bit, even or no parity, read timeout ``timeout_s``.

    Raises RuntimeError if pyserial is not installed, ``serial.SerialException`` (an OSError)
    if the port cannot be opened.
    """
    try:
        import serial
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise RuntimeError("pyserial is missing: pip install 'nmes-rise[rehastim]'") from exc
    return serial.Serial(port, baudrate, bytesize=serial.EIGHTBITS,
                         parity=serial.PARITY_EVEN if parity_even else serial.PARITY_NONE,
                         stopbits=serial.STOPBITS_ONE, timeout=timeout_s)


USB_SERIAL_SYSFS = "/sys/bus/usb-serial/devices"
"""Where Linux lists USB-serial ports (``ttyUSB0``), each with its ``latency_timer`` (FTDI)."""
LATENCY_TIMER_MS = 1
"""The FTDI latency timer the ScienceMode2 protocol description asks for. The chip holds
received bytes back for up to this long before it passes them on over USB (16 ms by
default on Linux): each acknowledgement, and so each PW update, waits for it."""


def ftdi_latency_timer_ms(port: str, *, sysfs_root: str = USB_SERIAL_SYSFS,
                          set_ms: int | None = LATENCY_TIMER_MS) -> int | None:
    """The latency timer of the USB-serial chip behind ``port`` (ms), set to ``set_ms`` first
    where the file is writable; warns when it stays above :data:`LATENCY_TIMER_MS`.

    Parameters
    ----------
    port : the serial device or a link to it (``/dev/serial/by-id/...`` resolves to ttyUSBn).
    sysfs_root : the ``usb-serial/devices`` directory (a fake tree in tests).
    set_ms : the value to write (None: only read).

    Returns None where the port has no latency timer (not a USB-serial chip, e.g. a pty or
    a CDC-ACM device), or it cannot be read.
    """
    path = os.path.join(sysfs_root, os.path.basename(os.path.realpath(port)), "latency_timer")
    try:
        with open(path) as f:
            value = int(f.read().strip())
    except (OSError, ValueError):
        return None
    if set_ms is not None and value != set_ms:
        try:
            with open(path, "w") as f:
                f.write(f"{set_ms}\n")
            with open(path) as f:
                value = int(f.read().strip())
        except (OSError, ValueError) as exc:  # not root and no udev rule: warned below
            log.debug("latency timer of %s not set: %s", port, exc)
    if value > LATENCY_TIMER_MS:
        log.warning("the USB-serial latency timer of %s is %d ms (the protocol asks for %d "
                    "ms): every acknowledgement may wait that long; install the udev rule of "
                    "docs/hardware.md or write %d to %s as root", port, value,
                    LATENCY_TIMER_MS, LATENCY_TIMER_MS, path)
    return value
