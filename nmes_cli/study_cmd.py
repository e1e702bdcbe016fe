"""``nmes study``: the paper's experiment on a virtual cohort, with its tables and plots.

Seven healthy and two SCI virtual subjects, sessions as in the paper; writes ``study.json``,
``tables.md``, ``report.html`` and one ``subject-<name>.html`` per subject into ``--out``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    """Add the ``study`` subcommand."""
    p = sub.add_parser("study", help="run the paper's study on a virtual cohort")
    p.add_argument("--quick", action="store_true",
                   help="H1 with two sessions and P1 only (a few minutes)")
    p.add_argument("--out", default="reports/study", help="output folder")
    p.add_argument("--seed", type=int, default=None,
                   help="study seed (which virtual cohort; default 0)")
    p.add_argument("--cohort", choices=("design", "evaluation"), default=None,
                   help="run and pool the study seeds of a fixed cohort instead of --seed: "
                        "design (0-1, where the method's choices are made) or evaluation "
                        "(2-9, kept for the figures); nmes.study.cohort")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: one per core); results do not depend on it")
    p.add_argument("--no-compare", action="store_true",
                   help="skip the current-session-only model of later sessions")
    p.add_argument("--oracle", action="store_true",
                   help="the ceiling: before each tuned run, the best on twins of the plant of "
                        "the tuned gains, the incumbent, the tuner's candidates and a CMA-ES "
                        "search of --ceiling-runs plant runs in SPEC 5's box; slow")
    p.add_argument("--ceiling-runs", type=int, default=None, metavar="N",
                   help="plant runs of the ceiling's CMA-ES search (default 300)")
    p.add_argument("--plant-iga", action="store_true",
                   help="diagnostic: also run the first-session IGA on the plant itself "
                        "(32 plant runs in the trust region; the former --oracle)")
    p.add_argument("--sessions", type=int, default=None, metavar="N",
                   help="give every subject N sessions instead of the paper's (e.g. 8); "
                        "empirical sets beyond the fifth cycle (nmes.paper)")
    p.add_argument("--ranking-sets", type=int, default=30, metavar="N",
                   help="per tuning, rank N gain sets drawn in the box on the model and on "
                        "copies of the plant (Spearman); 0 skips it (default 30)")
    p.add_argument("--tuner", choices=("iga", "bayes"), default="iga",
                   help="who picks the tuned gains of sessions 2 and later: the IGA on the "
                        "model (the paper's) or the safe Bayesian optimiser learning from the "
                        "subject's runs (docs/bayes.md)")
    p.add_argument("--box", choices=("trust", "spec", "default"), default="trust",
                   help="the tuner's gain box: the trust region in SPEC 5's box that the "
                        "subject's safe runs move (the default, the clinic's), SPEC 5's whole "
                        "box, or the narrow prior box")
    p.add_argument("--members", type=int, default=None,
                   help="models of the pipeline's ensemble (default: ENSEMBLE_MEMBERS)")
    p.add_argument("--uncertainty-k", type=float, default=None,
                   help="k of the tuner's robust cost mean + k std (default: UNCERTAINTY_K)")
    p.add_argument("--no-closed-loop-segments", action="store_true",
                   help="ablation: identification without the closed-loop segments")
    plant = p.add_mutually_exclusive_group()
    plant.add_argument("--plant-family", choices=("knee", "hill"), default=None,
                       help="the virtual patients: knee (VirtualKnee, the default) or hill "
                            "(HillKnee, the held-out family)")
    plant.add_argument("--plant", default=None, metavar="MODULE:FACTORY",
                       help="build each subject as FACTORY(condition, seed) from MODULE (on "
                            "PYTHONPATH); see docs/plant.md for the protocol")
    p.set_defaults(func=run)


def _fmt(x: float | None) -> str:
    return "NC" if x is None else f"{x:.2f}"


def run(args: argparse.Namespace) -> int:
    """Run the study and write its outputs."""
    from nmes.plant_families import build_plant
    from nmes.study import SessionOptions, cohort, run_study, write_study
    from nmes.study.cohort import COHORTS
    from nmes.study.session import REFERENCES
    from nmes.study.yardstick import CEILING_CMAES_RUNS

    ceiling_runs = CEILING_CMAES_RUNS if args.ceiling_runs is None else args.ceiling_runs
    if ceiling_runs < 1:
        print("nmes study: --ceiling-runs must be at least 1", file=sys.stderr)
        return 2
    if args.cohort and args.seed is not None:
        print("nmes study: give --seed or --cohort, not both", file=sys.stderr)
        return 2
    args.seed = 0 if args.seed is None else args.seed
    if args.seed < 0:
        print("nmes study: --seed must be >= 0", file=sys.stderr)
        return 2
    if args.ranking_sets < 0 or args.ranking_sets == 1:
        print("nmes study: --ranking-sets must be 0 (off) or at least 2", file=sys.stderr)
        return 2
    if args.sessions is not None and args.sessions < 1:
        print("nmes study: --sessions must be at least 1", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("nmes study: --workers must be at least 1", file=sys.stderr)
        return 2
    problem = _unwritable(Path(args.out))
    if problem:  # said now, not after minutes of simulation
        print(f"nmes study: cannot write to --out {args.out!r}: {problem}", file=sys.stderr)
        return 2
    seeds = COHORTS[args.cohort] if args.cohort else (args.seed,)
    pooled = len(seeds) > 1
    # pooled seeds: each individual named with its study seed (H1-2 is H1 of seed 2)
    subjects = [replace(s, name=f"{s.name}-{seed}") if pooled else s for seed in seeds
                for s in cohort(seed, quick=args.quick, sessions=args.sessions)]
    plant = args.plant or args.plant_family or "knee"
    try:  # a bad factory is said now, with its reason, not from inside a worker
        for condition in sorted({s.condition for s in subjects}):
            build_plant(plant, condition, subjects[0].seed)
    except Exception as exc:  # any failure of a user's factory is reported
        print(f"nmes study: --plant {plant}: {exc}", file=sys.stderr)
        return 2
    from nmes.identification.ensemble import ENSEMBLE_MEMBERS
    from nmes.tuning import DEFAULT_BOX, SPEC_BOX, UNCERTAINTY_K

    members = ENSEMBLE_MEMBERS if args.members is None else args.members
    k_std = UNCERTAINTY_K if args.uncertainty_k is None else args.uncertainty_k
    if members < 1 or not k_std >= 0:
        print("nmes study: --members must be >= 1 and --uncertainty-k >= 0", file=sys.stderr)
        return 2
    options = SessionOptions(compare_current_only=not args.no_compare,
                             plant_oracle=args.plant_iga, ceiling=args.oracle,
                             ceiling_runs=ceiling_runs, ranking_sets=args.ranking_sets,
                             tuner=args.tuner, ensemble_members=members,
                             uncertainty_k=k_std,
                             box={"trust": None, "spec": SPEC_BOX,
                                  "default": DEFAULT_BOX}[args.box],
                             closed_loop_segments=not args.no_closed_loop_segments)
    which = (f"{args.cohort} cohort (seeds {', '.join(map(str, seeds))})" if args.cohort
             else f"seed {args.seed}")
    print(f"In-silico study, {which}, plant {plant}: {len(subjects)} subjects, "
          f"{sum(s.sessions for s in subjects)} sessions")

    def progress(spec: Any, sessions: list[Any]) -> None:
        rmse = {ref: [(o.run(ref, "empirical").metrics.rmse_deg,
                       o.run(ref, "tuned").metrics.rmse_deg) for o in sessions]
                for ref in REFERENCES}
        text = "; ".join(f"{ref} " + ", ".join(f"{_fmt(e)}->{_fmt(t)}" for e, t in pairs)
                         for ref, pairs in rmse.items())
        print(f"  {spec.name} ({spec.condition}, {len(sessions)} sessions, "
              f"{sum(o.elapsed_s for o in sessions):.0f} s): RMSE empirical->tuned {text}",
              flush=True)

    study = run_study(subjects, workers=args.workers, options=options, progress=progress,
                      plant=plant)
    command = ("nmes study" + (" --quick" if args.quick else "")
               + (f" --cohort {args.cohort}" if args.cohort else f" --seed {args.seed}")
               + (f" --plant {plant}" if args.plant else "")
               + (f" --plant-family {plant}" if args.plant_family else "")
               + (f" --sessions {args.sessions}" if args.sessions else "")
               + (f" --tuner {args.tuner}" if args.tuner != "iga" else ""))
    meta = {"title": f"virtual cohort ({plant}), {which}"
            + (" (quick)" if args.quick else ""), "plant": plant,
            "command": command + (" --no-compare" if args.no_compare else "")
            + (" --oracle" if args.oracle else "")
            + (f" --ceiling-runs {ceiling_runs}" if args.ceiling_runs is not None else "")
            + (" --plant-iga" if args.plant_iga else "")
            + (f" --ranking-sets {args.ranking_sets}" if args.ranking_sets != 30 else "")
            + (f" --box {args.box}" if args.box != "trust" else "")
            + (f" --members {members}" if args.members is not None else "")
            + (f" --uncertainty-k {k_std:g}" if args.uncertainty_k is not None else "")
            + (" --no-closed-loop-segments" if args.no_closed_loop_segments else ""),
            "seed": None if args.cohort else args.seed, "cohort": args.cohort,
            "study_seeds": list(seeds), "quick": args.quick, "sessions": args.sessions,
            "tuner": args.tuner,
            "workers": study.workers,
            "elapsed_s": study.elapsed_s,
            "subjects": [{"name": s.name, "condition": s.condition, "sessions": s.sessions,
                          "seed": s.seed} for s in subjects]}
    paths = write_study(study.results, args.out, meta)
    import json

    heads = json.loads(paths["json"].read_text(encoding="utf-8"))["headline"]
    for ref, d in heads.items():
        e, t = d["empirical"], d["tuned"]
        ratio = d["ratio_tuned_to_empirical"]
        print(f"{ref}: mean RMSE empirical {_fmt(e['mean_rmse_deg'])} deg "
              f"(NC {e['nc']}/{e['runs']}) -> tuned {_fmt(t['mean_rmse_deg'])} deg "
              f"(NC {t['nc']}/{t['runs']}), ratio {_fmt(ratio)}"
              + (f"; plant-IGA diagnostic {_fmt(d['plant_oracle']['mean_rmse_deg'])} deg"
                 f" (tuned / plant-IGA {_fmt(d['ratio_tuned_to_oracle'])})"
                 if "plant_oracle" in d else "")
              + f"; median ranking Spearman {_fmt(d['prediction']['median_spearman'])}"
              f" (model's RMSE {_fmt(d['prediction']['median_spearman_rmse'])})"
              f" over {d['prediction']['tunings_checked']} tunings")
        print(f"  {ref} yardstick: {yardstick_line(d)}")
    print(f"wrote {paths['markdown']}, {paths['json']}, {paths['html']} "
          f"({study.elapsed_s:.0f} s, {study.workers} workers)")
    return 0


def yardstick_line(d: dict[str, Any]) -> str:
    """One line of a reference's paired headline (study.json's ``headline.<ref>``)."""
    def ratio(x: dict[str, Any], key: str) -> str:
        ci = x.get("ci95")
        return _fmt(x.get(key)) + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")

    b = d["baselines"]
    return (f"paired tuned / empirical {ratio(d['paired'], 'ratio')} (n {d['paired']['n']}), "
            f"first session {ratio(d['first_session'], 'ratio_tuned_to_empirical')}, "
            f"later {ratio(d['later_sessions'], 'ratio_tuned_to_empirical')}; tuned / "
            f"best empirical so far {ratio(b['best_empirical_so_far'], 'ratio_tuned_to_baseline')}"
            f", / incumbent {ratio(b['incumbent'], 'ratio_tuned_to_baseline')}, / population "
            f"set {ratio(b['population_set'], 'ratio_tuned_to_baseline')}; tuned / ceiling "
            + ("- (no --oracle)" if d.get("ceiling") is None
               else ratio(d["ceiling"], "ratio_tuned_to_ceiling"))
            + f"; NC tuned {d['nc']['tuned']}, "
            f"empirical {d['nc']['empirical']} of {d['nc']['runs']}")


def _unwritable(folder: Path) -> str | None:
    """Why ``folder`` cannot take the study's outputs (created if missing), or None."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder):
            pass
    except OSError as exc:
        return exc.strerror or str(exc)
    return None
