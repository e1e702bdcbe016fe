"""``nmes bench [TARGET] [options]``: benchmarks, apart from the tests.

Each target is a function ``run(args) -> dict`` in its own module, listed in ``TARGETS``; it
measures side by side in one run and returns medians (and ratios). Without a target the
methodology benchmark runs (identification + IGA, the paper's times beside ours).
"""

from __future__ import annotations

import argparse
import importlib
import json
from typing import Any

from nmes_cli.bench_clinic import OPTIONS as CLINIC_OPTIONS

DEFAULT_TARGET = "tuning"
TARGETS: dict[str, str] = {
    # name: "module:function"
    "core": "nmes_cli.bench_core:run",
    "tuning": "nmes_cli.bench_tuning:run",
    "bayes": "nmes_cli.bench_bayes:run",
    "bridge": "nmes_cli.bench_bridge:run",
    "workers": "nmes_cli.bench_workers:run",
    "api": "nmes_cli.bench_api:run",
    "api-put": "nmes_cli.bench_put:run",
    "ui-history": "nmes_cli.bench_ui:run",
    "identification": "nmes_cli.identify_cmd:bench",
    "clinic": "nmes_cli.bench_clinic:run",
}
TABLES: dict[str, str] = {
    # targets that print their own readable table ("module:function(result) -> str")
    "clinic": "nmes_cli.bench_clinic:table",
}
TARGET_HELP: dict[str, str] = {
    "core": "the science core's kernels",
    "tuning": "the methodology: identification + IGA, the paper's times beside ours (default)",
    "bayes": "the Bayesian tuner beside the IGA",
    "bridge": "the bridge's real-time loop (a soak of --duration-s)",
    "workers": "Celery workers: jobs end to end",
    "api": "the backend on PostgreSQL through HTTP: ingest, read-back, stop latency; with "
           "--devices N, N simulated real-time devices (PostgreSQL + Redis, 2 API processes)",
    "api-put": "API-worker CPU per 100-sample chunk PUT (one uvicorn process, PostgreSQL + "
               "Redis); with --baseline-tree PATH another checkout beside this one",
    "ui-history": "the history pages",
    "identification": "training times of both configurations",
    "clinic": "the study's figure through the clinic: an unseen virtual patient driven over "
              "HTTP as the wizard does it, two sessions, real time (docs/study.md)",
}
TARGET_OPTIONS: dict[str, list[tuple[str, dict[str, Any]]]] = {
    "clinic": CLINIC_OPTIONS,
    # options of one target only (the common ones are on every target)
    "bridge": [
        ("--device", {"default": "", "metavar": "DEVICE",
                      "help": "rehastim2-emulated: controlled runs through the RehaStim2 "
                              "adapter on the emulated device (a source checkout): PW updates "
                              "delivered per second and the controller-to-pulse delay "
                              "(--duration-s per run, default 20 s; --repeats runs)"}),
    ],
    "bayes": [
        ("--platform", {"action": "store_true",
                        "help": "also time the worker's proposal step on a seeded database "
                                "(a patient with 10 stored sessions; seeding takes minutes)"}),
    ],
    "api": [
        ("--devices", {"type": int, "default": 0, "metavar": "N",
                       "help": "simulate N devices at once, each a run with its commands long "
                               "poll and 0.5 s chunks at 200 Hz (0: the throughput measures)"}),
        ("--fast", {"action": "store_true",
                    "help": "with --devices: send each device's chunks as fast as the server "
                            "answers instead of in real time"}),
        ("--workers", {"type": int, "default": 2, "help": "API processes (uvicorn workers)"}),
        ("--kill-api-at-s", {"type": float, "default": 0.0, "metavar": "T",
                             "help": "with --devices and --workers >= 2: SIGKILL one API "
                                     "process T s into the runs (do the others carry its "
                                     "chairs without a 3 s gap?)"}),
    ],
    "api-put": [
        ("--puts", {"type": int, "default": 100, "help": "sequential PUTs per round"}),
        ("--devices", {"type": int, "default": 20, "metavar": "N",
                       "help": "runs (each its own device token) the PUTs go round robin to"}),
        ("--baseline-tree", {"default": "", "metavar": "PATH",
                             "help": "another source tree (e.g. a checkout of main), measured "
                                     "in alternating rounds beside this one"}),
    ],
}


def _common(p: argparse.ArgumentParser, default: Any) -> None:
    """The options of every target (``default=SUPPRESS`` below the target: the value given
    before or after the target name counts)."""
    p.add_argument("--json", action="store_true",
                   default=False if default is None else default, help="print one JSON object")
    p.add_argument("--repeats", type=int, default=5 if default is None else default,
                   help="runs per measurement (median)")
    p.add_argument("--duration-s", type=float, default=default,
                   help="soak length (bridge); each device's run length (api --devices, "
                        "default 20 s)")


def register(sub: Any) -> None:
    """Add the ``bench`` subcommand, with one sub-parser per target (``nmes bench TARGET
    --help`` describes that target's options)."""
    p = sub.add_parser("bench", help="benchmarks: medians of several runs (not tests)",
                       description="Benchmarks (medians of several runs, not tests). "
                                   f"Without a target: {DEFAULT_TARGET}.")
    _common(p, None)
    targets = p.add_subparsers(dest="target", metavar="TARGET")
    for name in TARGETS:
        t = targets.add_parser(name, help=TARGET_HELP[name], description=TARGET_HELP[name])
        _common(t, argparse.SUPPRESS)
        for flag, options in TARGET_OPTIONS.get(name, []):
            t.add_argument(flag, **options)
    p.set_defaults(func=run)


def _with_defaults(args: argparse.Namespace) -> argparse.Namespace:
    """Fill the target's own options with their defaults when they were not given."""
    for flag, options in TARGET_OPTIONS.get(args.target, []):
        dest = flag.lstrip("-").replace("-", "_")
        if not hasattr(args, dest):
            setattr(args, dest, options.get("default", False))
    return args


def run(args: argparse.Namespace) -> int:
    """Run one benchmark target and print its result."""
    args.target = args.target or DEFAULT_TARGET
    if args.target not in TARGETS:
        known = ", ".join(TARGETS) or "none"
        print(f"nmes bench: unknown target {args.target!r}; known: {known}")
        return 2
    args = _with_defaults(args)
    module_name, func_name = TARGETS[args.target].split(":")
    result: dict[str, Any] = getattr(importlib.import_module(module_name), func_name)(args)
    if args.json:
        print(json.dumps(result))
    elif args.target in TABLES:
        module_name, func_name = TABLES[args.target].split(":")
        print(getattr(importlib.import_module(module_name), func_name)(result))
    else:
        for key, value in result.items():
            print(f"{key:32s} {value}")
    return 0
