"""``nmes bridge``: the device bridge next to the stimulator (or a simulated knee)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bridge.drivers import Device
    from bridge.safety import SafetyConfig


def register(sub: Any) -> None:
    """Add the ``bridge`` subcommand."""
    p = sub.add_parser("bridge", help="run the device bridge: claim planned runs, execute, upload")
    p.add_argument("--backend", required=True, help="backend URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--token", default=os.environ.get("NMES_DEVICE_TOKEN"),
                   help="device API token (default: $NMES_DEVICE_TOKEN)")
    p.add_argument("--device", default=None, metavar="MODULE:FACTORY",
                   help="device adapter: MODULE:FACTORY or a name of the nmes.devices entry "
                        "points (simulated, rehastim2); see docs/hardware.md")
    p.add_argument("--device-option", action="append", default=[], metavar="KEY=VALUE",
                   help="option for the device factory (repeatable)")
    p.add_argument("--simulated", choices=["healthy", "sci"], default=None,
                   help="no hardware: a virtual knee of this preset (short for --device "
                        "simulated --device-option condition=PRESET)")
    p.add_argument("--seed", type=int, default=0, help="individual of the simulated preset")
    p.add_argument("--journal", type=Path, default=Path("var/bridge-journal.sqlite3"),
                   help="local SQLite journal (store-and-forward)")
    p.add_argument("--link-lost-s", type=float, default=3.0,
                   help="stop stimulating after this long without backend contact")
    p.add_argument("--frozen-s", type=float, default=1.0,
                   help="identical angle readings for this long stop the run")
    p.add_argument("--safe-range-deg", type=float, nargs=2, default=(-30.0, 95.0),
                   metavar=("MIN", "MAX"), help="safe knee angle range relative to rest")
    p.add_argument("--max-pw-hold-ms", type=float, default=100.0,
                   help="a PW held this long without a control update stops the run (a "
                        "stalled loop; docs/bridge.md says why 100 ms)")
    p.add_argument("--max-angle-age-ms", type=float, default=50.0,
                   help="a PW is never computed from a goniometer reading older than this")
    p.add_argument("--stop-on-tracking-loss", action="store_true",
                   help="end controlled runs once |ref - angle| > 5 deg for 5 s")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                   help="run the control thread under SCHED_FIFO when the system allows it "
                        "(root or CAP_SYS_NICE; default on, says so when refused)")
    p.add_argument("--chunk-samples", type=int, default=100, help="samples per chunk")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the bridge until Ctrl-C (stimulation stops within one tick, uploads drain)."""
    from backend.logs import configure
    from bridge.clock import MonotonicClock
    from bridge.devices.loader import load_device
    from bridge.safety import SafetyConfig
    from bridge.service import Bridge, BridgeConfig

    try:
        configure(level="DEBUG" if args.verbose else None)
    except ValueError as exc:  # NMES_LOG_FORMAT or NMES_LOG_LEVEL misspelt
        print(f"nmes bridge: {exc}", file=sys.stderr)
        return 2
    if not args.token:
        print("nmes bridge: --token (or $NMES_DEVICE_TOKEN) is required", file=sys.stderr)
        return 2
    clock = MonotonicClock()
    try:
        spec, options = device_spec(args)
        safety = SafetyConfig(
            link_lost_s=args.link_lost_s, frozen_s=args.frozen_s,
            safe_angle_min_deg=args.safe_range_deg[0], safe_angle_max_deg=args.safe_range_deg[1],
            max_pw_hold_s=args.max_pw_hold_ms / 1000, max_angle_age_s=args.max_angle_age_ms / 1000,
            stop_on_tracking_loss=args.stop_on_tracking_loss)
        device = load_device(spec, options, clock)
    except ValueError as exc:  # DeviceSpecError included
        print(f"nmes bridge: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # the hardware itself: port missing, device not answering
        print(f"nmes bridge: the device could not be opened: {exc}", file=sys.stderr)
        return 1
    try:
        safety = within_device_limits(safety, device)
    except ValueError as exc:  # a device limit the safety rules cannot take
        device.close()
        print(f"nmes bridge: {exc}", file=sys.stderr)
        return 2
    config = BridgeConfig(backend_url=args.backend, token=args.token, journal_path=args.journal,
                          safety=safety, chunk_samples=args.chunk_samples)
    try:
        bridge = Bridge(config, device, clock=clock)
    except BaseException:
        device.close()
        raise

    def on_sigint(signum: int, frame: FrameType | None) -> None:
        logging.getLogger("nmes.bridge").warning("stopping (signal %d)", signum)
        bridge.request_shutdown()
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C aborts

    signal.signal(signal.SIGINT, on_sigint)
    signal.signal(signal.SIGTERM, on_sigint)
    bridge.start()
    print(f"nmes bridge: {realtime_note(args)}", file=sys.stderr, flush=True)
    try:
        bridge.run_forever()
    finally:
        device.stimulator.stop()
        device.close()
        delivered = bridge.close()
    if not delivered:
        print("nmes bridge: some data are still in the journal; they are delivered at the "
              "next start", file=sys.stderr)
    return 0


def realtime_note(args: argparse.Namespace) -> str:
    """Put the control thread under SCHED_FIFO when asked and allowed; say what happened."""
    from bridge.realtime import set_process_realtime

    late = (f"on a loaded PC ticks may be late; a run stops only if its PW is held "
            f"> {args.max_pw_hold_ms:g} ms")
    if not args.realtime:
        return f"real-time scheduling off (--no-realtime): {late}"
    if set_process_realtime():
        return ("real-time scheduling: the control thread runs under SCHED_FIFO (the "
                "bridge's other threads too, at a lower priority)")
    return (f"real-time scheduling refused by the system (needs root or CAP_SYS_NICE), running "
            f"without: {late}")


def device_spec(args: argparse.Namespace) -> tuple[str, dict[str, str]]:
    """The factory and options ``--device``/``--device-option`` or ``--simulated`` name.

    Raises :class:`~bridge.devices.loader.DeviceSpecError` (a ValueError) when neither or
    both are given, or an option is not KEY=VALUE.
    """
    from bridge.devices.loader import DeviceSpecError, parse_options

    options = parse_options(args.device_option)
    if args.simulated is not None:
        if args.device is not None:
            raise DeviceSpecError("give --device or --simulated, not both")
        # by module path, not the entry point: works in a checkout whose metadata is stale
        return "bridge.devices.simulated:simulated_device", {
            "condition": args.simulated, "seed": str(args.seed), **options}
    if args.device is None:
        raise DeviceSpecError("no device: give --device MODULE:FACTORY (e.g. --device "
                              "rehastim2, docs/hardware.md) or --simulated healthy|sci")
    return args.device, options


def within_device_limits(safety: SafetyConfig, device: Device) -> SafetyConfig:
    """``safety`` with its plan limits lowered to the stimulator's own hard limits.

    A stimulator adapter that declares ``max_pw_us`` / ``max_current_ma`` (the RehaStim2
    does) makes the bridge refuse a plan above them (``plan_refused``) instead of failing the
    run when it is armed.
    """
    from dataclasses import replace

    max_pw = getattr(device.stimulator, "max_pw_us", None)
    if isinstance(max_pw, int | float) and max_pw < safety.pw_limit_us:
        safety = replace(safety, pw_limit_us=float(max_pw))
    max_current = getattr(device.stimulator, "max_current_ma", None)
    if isinstance(max_current, int | float) and max_current < safety.max_current_ma:
        safety = replace(safety, max_current_ma=float(max_current))
    return safety
