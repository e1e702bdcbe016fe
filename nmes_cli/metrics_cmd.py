"""``nmes metrics FILE.csv``: the paper's metrics of one recorded run."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from nmes.metrics import run_metrics
from nmes.recordings import RecordingError, read_csv


def register(sub: Any) -> None:
    """Add the ``metrics`` subcommand."""
    p = sub.add_parser("metrics", help="RMSE, TEC and AvStd OP of a recording (CSV, SPEC s. 9)")
    p.add_argument("file", help="recording in the interchange format")
    p.add_argument("--reference", choices=["sine", "step"], default=None,
                   help="reference of the run (default: guessed from the ref_deg column)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def guess_reference(ref_deg: Any) -> str:
    """A constant reference is a step, anything else a sine."""
    return "step" if float(ref_deg.max() - ref_deg.min()) < 1e-6 else "sine"


def run(args: argparse.Namespace) -> int:
    """Print the metrics of ``args.file``."""
    try:
        rec = read_csv(args.file)
    except (OSError, RecordingError) as exc:
        print(f"nmes metrics: {exc}", file=sys.stderr)
        return 2
    reference = args.reference or guess_reference(rec.ref_deg)
    m = run_metrics(reference, rec.t_s, rec.ref_deg, rec.angle_deg)
    if args.json:
        print(json.dumps(m.to_dict()))
        return 0
    nc = "NC"
    print(f"reference      {m.reference}")
    print(f"duration       {m.duration_s:.2f} s")
    print(f"RMSE           {nc if m.rmse_deg is None else f'{m.rmse_deg:.3f} deg'}")
    print(f"TEC            {nc if m.tec_s is None else f'{m.tec_s:.2f} s'}")
    if m.avstd_op_deg is not None:
        mean, std = m.avstd_op_deg
        print(f"AvStd OP       {mean:.2f} ({std:.2f}) deg")
    return 0
