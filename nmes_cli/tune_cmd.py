"""``nmes tune MODEL``: ranked RISE gains for one reference, tuned on a trained model or ensemble.

With the IGA (the default) it selects exactly as the session pipeline does
(:func:`nmes.pipeline.rank_gains`: the trust region of :mod:`nmes.trust` inside SPEC 5's box,
the ensemble's robust cost; ``--safe-gains`` gives the patient's best safe run as the clinic's
job does, and ``--safe-rmse`` its recorded RMSE, which makes it the incumbent the tuner must
beat); ``--box``, ``--uncertainty-k`` and ``--pw-variation-weight`` change that for
comparisons.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

BOXES = ("default", "spec", "trust")
"""Names of the gain boxes ``--box`` offers (nmes.tuning.DEFAULT_BOX, SPEC_BOX and the
pipeline's trust region, nmes.trust)."""


def register(sub: Any) -> None:
    """Add the ``tune`` subcommand."""
    p = sub.add_parser("tune", help="tune the RISE gains on a trained model (IGA or CMA-ES)")
    p.add_argument("model", help="model or ensemble file (nmes identify --out)")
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
    p.add_argument("--box", default="trust", choices=sorted(BOXES),
                   help="bounds of the gains: trust (the pipeline's trust region around the "
                        "protocol's conservative gains and --safe-gains), spec (SPEC 5's whole "
                        "box) or default (the narrow prior box alpha1 <= 4, alpha2 <= 5, "
                        "ks <= 40)")
    p.add_argument("--safe-gains", nargs=4, type=float, action="append", default=[],
                   metavar=("A1", "A2", "KS", "BETA"),
                   help="with --box trust: a gain set that already ran safely on the patient "
                        "(the clinic passes the best one of this reference); repeatable")
    p.add_argument("--safe-rmse", type=float, action="append", default=[], metavar="DEG",
                   help="the recorded RMSE of each --safe-gains run, in the same order: the "
                        "best of them is the incumbent the tuner must beat, as in the clinic "
                        "(nmes.tuning.keep_incumbent)")
    p.add_argument("--uncertainty-k", type=float, default=None, metavar="K",
                   help="k of the ensemble's robust cost mean + k std (default: the "
                        "pipeline's)")
    p.add_argument("--pw-variation-weight", type=float, default=None, metavar="DEG",
                   help="weight of the cost's PW-variation term (default: the tuner's; "
                        "0 = SPEC 5's J alone)")
    p.add_argument("--trajectories", action="store_true",
                   help="include t_s, ref_deg and each candidate's angle_deg and pw_us")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Tune and print the result as one JSON object on stdout."""
    from nmes.bayes import RunObservation
    from nmes.identification.ensemble import load_models
    from nmes.pipeline import rank_gains
    from nmes.trust import TRUST_ANCHORS
    from nmes.tuning import DEFAULT_BOX, OPTIMIZERS, SPEC_BOX, trust_region

    try:
        with open(args.model, "rb") as fh:
            models = load_models(fh.read())
    except (OSError, ValueError) as exc:
        print(f"nmes tune: cannot read the model {args.model!r}: {exc}", file=sys.stderr)
        return 2
    if args.safe_gains and args.box != "trust":
        print("nmes tune: --safe-gains applies to --box trust", file=sys.stderr)
        return 2
    if args.safe_rmse and len(args.safe_rmse) != len(args.safe_gains):
        print("nmes tune: give one --safe-rmse per --safe-gains", file=sys.stderr)
        return 2
    try:
        trust = trust_region([*TRUST_ANCHORS, *map(tuple, args.safe_gains)])
        evidence = [RunObservation(tuple(g), 0, rmse, 1.0, 0.0)
                    for g, rmse in zip(args.safe_gains, args.safe_rmse, strict=False)]
    except ValueError as exc:
        print(f"nmes tune: --safe-gains / --safe-rmse: {exc}", file=sys.stderr)
        return 2
    kwargs: dict[str, Any] = {"preset": args.preset, "seed": args.seed,
                              "box": {"default": DEFAULT_BOX, "spec": SPEC_BOX,
                                      "trust": trust}[args.box]}
    if args.uncertainty_k is not None:
        if not args.uncertainty_k >= 0:
            print("nmes tune: --uncertainty-k must be >= 0", file=sys.stderr)
            return 2
        kwargs["uncertainty_k"] = args.uncertainty_k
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
        if args.optimizer == "iga" and "pw_variation_weight" not in kwargs:
            result = rank_gains(models, reference=args.reference, condition=args.condition,
                                rho_min_us=args.rho_min, pw_upper_us=args.pw_upper,
                                evidence=evidence, **kwargs)
        else:
            result = OPTIMIZERS[args.optimizer](models.narx, args.reference, args.condition,
                                                pw0_us=args.rho_min,
                                                pw_upper_us=args.pw_upper, **kwargs)
    except ValueError as exc:
        print(f"nmes tune: {exc}", file=sys.stderr)
        return 2
    out = result.to_dict(trajectories=args.trajectories)
    out["model"] = args.model
    print(json.dumps(out))
    return 0
