"""``nmes tune MODEL``: ranked RISE gains for one reference, tuned on a trained NARX model."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

BOXES = ("default", "spec")
"""Names of the gain boxes ``--box`` offers (nmes.tuning.DEFAULT_BOX and SPEC_BOX)."""


def register(sub: Any) -> None:
    """Add the ``tune`` subcommand."""
    p = sub.add_parser("tune", help="tune the RISE gains on a trained model (IGA or CMA-ES)")
    p.add_argument("model", help="model file written by TrainedModel.to_bytes()")
    p.add_argument("--reference", required=True, choices=["sine", "step"])
    p.add_argument("--condition", default="healthy", choices=["healthy", "sci"])
    p.add_argument("--rho-min", required=True, type=float, metavar="US",
                   help="rho_min: initial PW of the run (us)")
    p.add_argument("--pw-upper", required=True, type=float, metavar="US",
                   help="upper bound of the PW for the session (us, <= 400)")
    p.add_argument("--preset", default="first-session",
                   choices=["first-session", "later-session"],
                   help="IGA settings (and the budget of the other optimisers)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--optimizer", default="iga", choices=["iga", "cmaes", "random"])
    p.add_argument("--budget", type=int, default=None,
                   help="closed-loop simulations for cmaes/random (default: the IGA's)")
    p.add_argument("--box", default="default", choices=sorted(BOXES),
                   help="bounds of the gains: default (alpha1 <= 4, alpha2 <= 5, ks <= 40) or "
                        "spec (SPEC 5's wider box; docs/tuning.md says why default is narrower)")
    p.add_argument("--pw-variation-weight", type=float, default=None, metavar="DEG",
                   help="weight of the cost's PW-variation term (default: the tuner's; "
                        "0 = SPEC 5's J alone)")
    p.add_argument("--trajectories", action="store_true",
                   help="include t_s, ref_deg and each candidate's angle_deg and pw_us")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Tune and print the result as one JSON object on stdout."""
    from nmes.identification import TrainedModel
    from nmes.tuning import DEFAULT_BOX, OPTIMIZERS, SPEC_BOX

    try:
        with open(args.model, "rb") as fh:
            narx = TrainedModel.from_bytes(fh.read()).narx
    except (OSError, ValueError) as exc:
        print(f"nmes tune: cannot read the model {args.model!r}: {exc}", file=sys.stderr)
        return 2
    kwargs: dict[str, Any] = {"pw0_us": args.rho_min, "pw_upper_us": args.pw_upper,
                              "preset": args.preset, "seed": args.seed,
                              "box": {"default": DEFAULT_BOX, "spec": SPEC_BOX}[args.box]}
    if args.pw_variation_weight is not None:
        if args.pw_variation_weight < 0:
            print("nmes tune: --pw-variation-weight must be >= 0", file=sys.stderr)
            return 2
        kwargs["pw_variation_weight"] = args.pw_variation_weight
    if args.optimizer != "iga":
        kwargs["budget"] = args.budget
    elif args.budget is not None:
        print("nmes tune: --budget applies to cmaes and random; the IGA's budget is its preset",
              file=sys.stderr)
        return 2
    try:
        result = OPTIMIZERS[args.optimizer](narx, args.reference, args.condition, **kwargs)
    except ValueError as exc:
        print(f"nmes tune: {exc}", file=sys.stderr)
        return 2
    out = result.to_dict(trajectories=args.trajectories)
    out["model"] = args.model
    print(json.dumps(out))
    return 0
