"""``nmes bridge``: the device bridge next to the stimulator (or a simulated knee)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import Any


def register(sub: Any) -> None:
    """Add the ``bridge`` subcommand."""
    p = sub.add_parser("bridge", help="run the device bridge: claim planned runs, execute, upload")
    p.add_argument("--backend", required=True, help="backend URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--token", default=os.environ.get("NMES_DEVICE_TOKEN"),
                   help="device API token (default: $NMES_DEVICE_TOKEN)")
    p.add_argument("--simulated", choices=["healthy", "sci"], default=None,
                   help="no hardware: a virtual knee of this preset")
    p.add_argument("--seed", type=int, default=0, help="individual of the simulated preset")
    p.add_argument("--journal", type=Path, default=Path("var/bridge-journal.sqlite3"),
                   help="local SQLite journal (store-and-forward)")
    p.add_argument("--link-lost-s", type=float, default=3.0,
                   help="stop stimulating after this long without backend contact")
    p.add_argument("--frozen-s", type=float, default=1.0,
                   help="identical angle readings for this long stop the run")
    p.add_argument("--safe-range-deg", type=float, nargs=2, default=(-30.0, 95.0),
                   metavar=("MIN", "MAX"), help="safe knee angle range relative to rest")
    p.add_argument("--max-missed-deadlines", type=int, default=5,
                   help="missed deadlines within 1 s that stop the run")
    p.add_argument("--stop-on-tracking-loss", action="store_true",
                   help="end controlled runs once |ref - angle| > 5 deg for 5 s")
    p.add_argument("--realtime", action="store_true",
                   help="run the control thread under SCHED_FIFO (needs CAP_SYS_NICE)")
    p.add_argument("--chunk-samples", type=int, default=100, help="samples per chunk")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the bridge until Ctrl-C (stimulation stops within one tick, uploads drain)."""
    from backend.logs import configure
    from bridge.clock import MonotonicClock
    from bridge.drivers import SimulatedDevice
    from bridge.realtime import set_realtime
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
    if args.simulated is None:
        print("nmes bridge: no hardware driver is configured in this build; use "
              "--simulated healthy|sci (see docs/bridge.md for hardware adapters)",
              file=sys.stderr)
        return 2
    try:
        safety = SafetyConfig(
            link_lost_s=args.link_lost_s, frozen_s=args.frozen_s,
            safe_angle_min_deg=args.safe_range_deg[0], safe_angle_max_deg=args.safe_range_deg[1],
            max_missed_deadlines=args.max_missed_deadlines,
            stop_on_tracking_loss=args.stop_on_tracking_loss)
    except ValueError as exc:
        print(f"nmes bridge: {exc}", file=sys.stderr)
        return 2
    clock = MonotonicClock()
    device = SimulatedDevice.from_preset(args.simulated, args.seed, clock).device()
    config = BridgeConfig(backend_url=args.backend, token=args.token, journal_path=args.journal,
                          safety=safety, chunk_samples=args.chunk_samples)
    bridge = Bridge(config, device, clock=clock)

    def on_sigint(signum: int, frame: FrameType | None) -> None:
        logging.getLogger("nmes.bridge").warning("stopping (signal %d)", signum)
        bridge.request_shutdown()
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C aborts

    signal.signal(signal.SIGINT, on_sigint)
    signal.signal(signal.SIGTERM, on_sigint)
    bridge.start()
    if args.realtime and not set_realtime():
        print("nmes bridge: --realtime refused by the system; running without", file=sys.stderr)
    try:
        bridge.run_forever()
    finally:
        device.stimulator.stop()
        delivered = bridge.close()
    if not delivered:
        print("nmes bridge: some data are still in the journal; they are delivered at the "
              "next start", file=sys.stderr)
    return 0
