"""Selection audit (issue 17): how good are the tuner's choices on the plant itself?

A diagnostic of the in-silico study, apart from the product. ``run`` runs ``nmes study`` with,
before every tuned run, the incumbent (the patient's best safe run) and every candidate the
IGA returned (before the incumbent rule) on twin copies of the plant (same state, same noise
draws as the real tuned run, so each figure is the plant's own answer for that session); with
``--random-sets N`` also N gain sets drawn uniformly in SPEC 5's box (a plant-side random
search: what the plant allows in that session). ``report`` compares selection rules on those
answers (each session's choice counterfactually; the history the real study fed forward is
the current rule's) and the first sessions' ceiling.

It wraps private functions of ``nmes.study.session`` and ``nmes.pipeline`` (a diagnostic, not
an API)::

    python tools/selection_audit.py run OUT.json [--random-sets N] -- study --seed 0 \
        --no-compare --ranking-sets 0 --workers 1 --plant-family knee
    python tools/selection_audit.py report OUT.json [OUT2.json ...]
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

Capture = dict[str, Any]


def run(out_path: str, random_sets: int, study_args: list[str]) -> int:
    """Run the study with the twin runs; write what was captured to ``out_path``."""
    import nmes.pipeline as pipeline
    import nmes.study.session as session
    from nmes.tuning import SPEC_BOX

    cap: dict[str, Any] = {"runs": []}
    where: dict[str, Any] = {}

    def key(reference: str) -> str:
        return f"{where['subject']}|{where['session']}|{reference}"

    def candidates(result: Any) -> list[dict[str, Any]]:
        return [{"gains": list(c.gains.as_tuple()), "rmse": c.rmse_deg, "cost": c.cost,
                 "tracks": bool(c.tracks)} for c in result.candidates]

    tune_iga, keep_incumbent = pipeline.tune_iga, pipeline.keep_incumbent

    def tune(*args: Any, **kwargs: Any) -> Any:
        result = tune_iga(*args, **kwargs)
        cap[key(result.reference)] = {"first": where["session"] == 0,
                                      "box": [list(result.box.lower), list(result.box.upper)],
                                      "cands": candidates(result)}
        return result

    def keep(result: Any, model: Any, gains: Any, recorded_rmse_deg: float,
             **kwargs: Any) -> Any:
        kept = keep_incumbent(result, model, gains, recorded_rmse_deg, **kwargs)
        note = kept.settings["incumbent"]
        cap[key(result.reference)].update(
            incumbent=list(map(float, gains)), recorded_rmse_deg=float(recorded_rmse_deg),
            inc_model=note["model_rmse_deg"], kept=note["kept"])
        return kept

    prepare = session._prepare

    def prepare_here(history: Any, ctx: Any, *args: Any) -> Any:
        where.update(subject=ctx.subject, session=ctx.session_index)
        return prepare(history, ctx, *args)

    controlled = session._Context.controlled

    def controlled_twins(self: Any, model: Any, reference: str, gain_set: str, gains: Any,
                         order: int, *, knee: Any = None,
                         simulated_angle_deg: Any = None) -> Any:
        k = f"{self.subject}|{self.session_index}|{reference}"
        if gain_set == "tuned" and knee is None and k in cap:
            c = cap[k]
            sets = ([c["incumbent"]] if "incumbent" in c else []) + [x["gains"]
                                                                    for x in c["cands"]]
            if random_sets:
                rng = np.random.default_rng(len(cap))
                lo, hi = np.asarray(SPEC_BOX.lower), np.asarray(SPEC_BOX.upper)
                c["random"] = [list(map(float, lo + rng.random(4) * (hi - lo)))
                               for _ in range(random_sets)]
                sets += c["random"]
            c["true"] = [controlled(self, model, reference, "tuned", type(gains)(*g), order,
                                    knee=copy.deepcopy(self.knee),
                                    simulated_angle_deg=np.zeros(1)).metrics.rmse_deg
                         for g in sets]
        outcome = controlled(self, model, reference, gain_set, gains, order, knee=knee,
                             simulated_angle_deg=simulated_angle_deg)
        if knee is None:
            cap["runs"].append({"key": k, "gain_set": gain_set,
                                "rmse": outcome.metrics.rmse_deg})
        return outcome

    pipeline.tune_iga, pipeline.keep_incumbent = tune, keep
    session._prepare = prepare_here
    session._Context.controlled = controlled_twins  # type: ignore[method-assign]
    from nmes_cli.main import main

    rc = main(study_args)
    with open(out_path, "w") as f:
        json.dump(cap, f)
    return int(rc or 0)


# --- report -----------------------------------------------------------------------------

Rule = Callable[[Capture], int]


def _rules() -> dict[str, Rule]:
    from nmes.tuning import CANDIDATE_SEPARATION, gain_separation

    def dist(a: list[float], b: list[float]) -> float:
        return float(gain_separation(a, [b])[0])

    def err(v: Capture) -> float:
        return abs(v["inc_model"] - v["recorded_rmse_deg"])

    def current(v: Capture) -> int:
        best = v["cands"][0]
        wins = (best["tracks"] and dist(best["gains"], v["incumbent"]) >= CANDIDATE_SEPARATION
                and best["rmse"] + err(v) < v["inc_model"])
        return 1 if wins else 0

    def distance_margin(lam: float) -> Rule:
        def rule(v: Capture) -> int:
            choice, score = 0, v["inc_model"]
            for i, c in enumerate(v["cands"]):
                s = c["rmse"] + err(v) + lam * dist(c["gains"], v["incumbent"])
                if c["tracks"] and s < score:
                    choice, score = i + 1, s
            return choice
        return rule

    def oracle(v: Capture) -> int:
        n = 1 + len(v["cands"])
        return int(np.nanargmin([np.nan if t is None else t for t in v["true"][:n]]))

    rules: dict[str, Rule] = {"incumbent always": lambda v: 0, "tuner always": lambda v: 1,
                              "current rule (margin = model error)": current}
    for lam in (1.0, 2.0, 4.0):
        rules[f"margin + {lam:g} deg per unit distance"] = distance_margin(lam)
    rules["best on the plant (ceiling)"] = oracle
    return rules


def _mean(values: list[float | None]) -> float:
    ok = [v for v in values if v is not None]
    return float(np.mean(ok)) if ok else float("nan")


def _spearman(cap: Capture, ref: str) -> float:
    """Median over the tunings with an incumbent of Spearman(model RMSE, plant RMSE)."""
    from scipy.stats import spearmanr

    rhos = []
    for k, v in cap.items():
        if k == "runs" or not k.endswith(ref) or "incumbent" not in v or "true" not in v:
            continue
        model = [v["inc_model"], *(c["rmse"] for c in v["cands"])]
        plant = v["true"][:len(model)]
        ok = [(m, t) for m, t in zip(model, plant, strict=True) if t is not None]
        rhos.append(spearmanr(*zip(*ok, strict=True)).correlation)
    return float(np.nanmedian(rhos)) if rhos else float("nan")


def report(paths: list[str]) -> None:
    """Print the rules' tuned / empirical per reference and the first sessions' ceiling."""
    caps = []
    for path in paths:
        with open(path) as f:
            caps.append(json.load(f))
    for ref in ("sine", "step"):
        emp = [r["rmse"] for c in caps for r in c["runs"]
               if r["gain_set"] == "empirical" and r["key"].endswith(ref)]
        first = [r["rmse"] for c in caps for r in c["runs"]
                 if r["gain_set"] == "tuned" and r["key"].endswith(ref)
                 and not (r["key"] in c and "incumbent" in c[r["key"]])]
        later = [v for c in caps for k, v in c.items()
                 if k != "runs" and k.endswith(ref) and "incumbent" in v and "true" in v]
        print(f"{ref}: {len(later)} tunings with an incumbent, {len(first)} without "
              f"(tuned / empirical over all runs, NC excluded as in study.json)")
        for name, rule in _rules().items():
            chosen = [v["true"][rule(v)] for v in later]
            ratio = _mean(first + chosen) / _mean(emp)
            nc = sum(t is None for t in chosen)
            print(f"  {name:42s} {ratio:.3f}   later sessions {_mean(chosen):.2f} deg, NC {nc}")
        print("  median Spearman of the models' RMSE against the plant's over a tuning's "
              "incumbent and candidates, per capture: "
              + ", ".join(f"{_spearman(c, ref):.2f}" for c in caps))
        ceiling = [v for c in caps for k, v in c.items()
                   if k != "runs" and k.endswith(ref) and v.get("first") and v.get("random")]
        if ceiling:
            emp1 = [r["rmse"] for c in caps for r in c["runs"] if r["gain_set"] == "empirical"
                    and r["key"].endswith(ref) and r["key"].split("|")[1] == "0"]
            n = [len(v["cands"]) for v in ceiling]
            tuned = [v["true"][0] for v in ceiling]
            cands = [min(t for t in v["true"][:k] if t is not None)
                     for v, k in zip(ceiling, n, strict=True)]
            rand = [min(t for t in v["true"][k:] if t is not None)
                    for v, k in zip(ceiling, n, strict=True)]
            e = _mean(emp1)
            print(f"  first sessions ({len(ceiling)}): empirical {e:.2f} deg; tuned "
                  f"{_mean(tuned) / e:.2f}; best of the tuner's candidates on the plant "
                  f"{_mean(cands) / e:.2f}; best of {len(ceiling[0]['random'])} random sets in "
                  f"SPEC 5's box on the plant {_mean(rand) / e:.2f}")


def main(argv: list[str]) -> int:
    """Command line: ``run`` or ``report`` (see the module notes)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("out")
    r.add_argument("--random-sets", type=int, default=0)
    p = sub.add_parser("report")
    p.add_argument("captures", nargs="+")
    study = argv[argv.index("--") + 1:] if "--" in argv else []
    args = parser.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    if args.command == "run":
        return run(args.out, args.random_sets, study)
    report(args.captures)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
