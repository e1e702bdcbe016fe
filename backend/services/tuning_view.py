"""The tuning page's read model: candidates the clinician can believe, and the model's health.

- **Tracks on the model** is judged on each candidate's stored simulated response, the way the
  clinic judges a real run (SPEC 6; :func:`nmes.metrics.model_tracking`, the one home of the
  rule, which the session pipeline's recommendation uses too): after the reference's
  transient (``TRANSIENT_S``), the simulated knee is within the 5 deg band at least
  :data:`IN_BAND_FRACTION` of the time, and its TEC covers the whole run (tracking is never
  lost for 5 s). "Came within 5 deg once" (the
  tuner's own ``tracks`` flag) is not enough: a flat 22 deg answer to the 10-40 deg sine
  touches the band twice per period.
- Non-tracking candidates show "does not track" instead of the tuner's penalised cost (a cost
  of 1000 + J is a ranking device, not degrees).
- Near-duplicates are merged: candidates whose gains differ by less than
  :data:`nmes.tuning.CANDIDATE_SEPARATION` of the paper's tuned-gain ranges on every gain
  are one choice (the IGA returns candidates that far apart where it can);
  at most :data:`MAX_SHOWN` distinct candidates are shown (best first).
- Per-candidate uncertainty (``cost_std``, ``spread_deg``, ``uncertain``: the ensemble's
  disagreement) is shown where the tuner stored it.
- The Bayesian optimiser's proposal (a candidate of ``source`` "bayes", after the IGA's) is not
  one of the ranked candidates: :func:`proposal_view` shows it beside the model's best, each
  with its expected RMSE, 90 % interval and how many of the patient's runs it rests on, and
  says which one is preselected (:func:`recommendation`, docs/bayes.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from backend.models import ModelVersion, TuningRecord
from backend.services.modeling import PROPOSAL_SOURCE
from nmes import paper
from nmes.bayes import SafetySettings
from nmes.metrics import IN_BAND_FRACTION  # noqa: F401 (the pages read it here)
from nmes.metrics import model_tracking as model_tracking_of
from nmes.paper import EMPIRICAL_GAINS, GAIN_NAMES
from nmes.simulation import NON_TRACKING_COST
from nmes.tuning import is_separate

MAX_SHOWN = 5
SAFETY = SafetySettings()


def model_tracking(candidate: dict[str, Any], settings: dict[str, Any],
                   reference: str) -> dict[str, Any]:
    """How a candidate's simulated response follows the reference, after the transient.

    Returns ``tracks`` (None when no response is stored), ``in_band_fraction``,
    ``model_tec_s`` and ``model_rmse_deg`` (after the transient).
    """
    resp = candidate.get("response") or {}
    # the one judgement of "tracks on the model" (nmes.metrics.model_tracking)
    return model_tracking_of(settings.get("t_s"), settings.get("ref_deg"),
                             resp.get("angle_deg"), reference).to_dict()


def _as_genes(gains: dict[str, float]) -> list[float]:
    return [float(gains[k]) for k in GAIN_NAMES]


def candidate_views(tr: TuningRecord, picked: int | None = None) -> list[dict[str, Any]]:
    """The distinct candidates of a tuning result, best first, as the page shows them.

    Each keeps its ``index`` in ``tr.candidates`` (what the choose endpoint takes) and says
    how many near-duplicates it stands for (``merged``). The preselected one (``picked``,
    default the chosen one) is always on the page.
    """
    keep = tr.chosen_index if picked is None else picked
    shown: list[dict[str, Any]] = []
    for i, c in enumerate(tr.candidates):
        if c.get("source") == PROPOSAL_SOURCE:  # shown apart (proposal_view)
            continue
        gains = c.get("gains") or {}
        twin = next((v for v in shown
                     if not is_separate(_as_genes(gains), [_as_genes(v["gains"])])), None)
        if twin is not None:
            twin["merged"] += 1
            continue
        if len(shown) >= MAX_SHOWN:
            continue
        cost = c.get("cost")
        view = {**c, "index": i, "merged": 0, "incumbent": _is_incumbent(tr, gains),
                **model_tracking(c, tr.settings, tr.reference)}
        if view["tracks"] is None:  # no stored response: the tuner's own flag
            view["tracks"] = bool(c.get("tracks", cost is not None and cost < NON_TRACKING_COST))
        view["shown_cost"] = cost if view["tracks"] and cost is not None \
            and cost < NON_TRACKING_COST else None
        shown.append(view)
    if keep is not None and 0 <= keep < len(tr.candidates) \
            and all(v["index"] != keep for v in shown) \
            and tr.candidates[keep].get("source") != PROPOSAL_SOURCE:
        c = tr.candidates[keep]  # the preselected one is always on the page
        shown.append({**c, "index": keep, "merged": 0, "shown_cost": None,
                      "incumbent": _is_incumbent(tr, c.get("gains") or {}),
                      **model_tracking(c, tr.settings, tr.reference)})
    return shown


def _is_incumbent(tr: TuningRecord, gains: dict[str, float]) -> bool:
    note = tr.settings.get("incumbent") or {}
    inc = note.get("gains") or {}
    return all(k in inc and k in gains for k in GAIN_NAMES) and \
        _as_genes(inc) == _as_genes(gains)


def incumbent_view(tr: TuningRecord) -> dict[str, Any] | None:
    """What the tuner compared with the patient's best safe run of the reference
    (:func:`nmes.tuning.keep_incumbent`), or None when there was none: its ``gains``,
    ``recorded_rmse_deg``, ``model_rmse_deg``, ``margin_deg`` (the models' error on it),
    ``tuner_best_model_rmse_deg`` and ``kept`` (it is the first candidate)."""
    note = tr.settings.get("incumbent")
    return dict(note) if isinstance(note, dict) and note.get("gains") else None


INCUMBENT_METRIC = ("the lowest RMSE among this patient's {reference} runs that stayed within "
                    "5 deg of the reference at least {in_band:.0f} % of the time and were at "
                    "the PW bound at most {saturation:.0f} % of it")
"""How "the best run so far" is chosen, in words (:func:`nmes.trust.best_safe_run` with
:class:`nmes.bayes.SafetySettings`' defaults)."""


def empirical_set_of(gains: dict[str, Any]) -> int | None:
    """The number (1-5) of the paper's empirical gain set equal to ``gains``, or None."""
    if not all(k in gains for k in GAIN_NAMES):
        return None
    genes = tuple(_as_genes(gains))
    return next((i + 1 for i, g in enumerate(EMPIRICAL_GAINS)
                 if all(abs(a - b) <= 1e-9 for a, b in zip(g, genes, strict=True))), None)


def recommendation(tr: TuningRecord, *, session_number: int,
                   today: tuple[float, float] | None = None) -> dict[str, Any]:
    """The candidate the page preselects for this reference, and why, in a clinician's words.

    The order of authority: the clinician's own choice; the science core's recommendation
    (``settings["recommendation"]``, :mod:`nmes.pipeline`), or the Bayesian layer's default;
    else the ranking's first (the incumbent when the tuner kept it). A pick that is one of the
    paper's empirical sets says so, and says when it is today's empirical set (the science
    core's fallback in a first session whose models do not vouch for their pick).

    Returns ``index``, ``kind`` (chosen | model | incumbent | fallback | proposal),
    ``reason``, ``empirical_set`` (1-5 or None), ``gains``, ``tuned_for`` ({pw0_us,
    pw_upper_us} or None) and ``stale`` (tuned for another PW0 or bound than ``today``).
    """
    settings = tr.settings or {}
    n = len(tr.candidates)
    inc = incumbent_view(tr)
    rec = settings.get("recommendation") if isinstance(settings.get("recommendation"),
                                                       dict) else None
    bayes_default = (settings.get("bayes") or {}).get("default_index")
    if tr.chosen_index is not None:
        index, kind, reason = tr.chosen_index, "chosen", "chosen by the clinician"
    elif rec and isinstance(rec.get("index"), int) and 0 <= rec["index"] < n:
        index, kind, reason = rec["index"], str(rec.get("kind") or "model"), str(
            rec.get("reason") or "")
    elif isinstance(bayes_default, int) and 0 <= bayes_default < n:
        index, kind = bayes_default, "proposal"
        reason = str((settings.get("bayes") or {}).get("default_reason") or "")
    else:
        index = 0
        kept = bool(inc and inc.get("kept"))
        kind = "incumbent" if kept else "model"
        reason = _first_reason(tr, inc, kept)
    today_set = empirical_set_of(paper.gains_dict(paper.empirical_gains(session_number)))
    gains = (tr.candidates[index].get("gains") if 0 <= index < n else None) or {}
    es = empirical_set_of(gains)
    if es is not None and es == today_set:
        reason += (f" (these are the paper's empirical set {es}, today's empirical set: the "
                   "session's tuned and empirical runs compare the same gains)")
    elif es is not None:
        reason += f" (these are the paper's empirical set {es})"
    pw0, upper = settings.get("pw0_us"), settings.get("pw_upper_us")
    tuned_for = ({"pw0_us": float(pw0), "pw_upper_us": float(upper)}
                 if pw0 is not None and upper is not None else None)
    stale = bool(today and tuned_for and (tuned_for["pw0_us"], tuned_for["pw_upper_us"])
                 != (float(today[0]), float(today[1])))
    return {"index": index, "kind": kind, "reason": reason.strip(), "empirical_set": es,
            "gains": gains, "tuned_for": tuned_for, "stale": stale}


def _first_reason(tr: TuningRecord, inc: dict[str, Any] | None, kept: bool) -> str:
    metric = INCUMBENT_METRIC.format(reference=tr.reference, in_band=100 * SAFETY.in_band_min,
                                     saturation=100 * SAFETY.saturation_max)
    if inc and kept:
        return (f"best run so far ({float(inc['recorded_rmse_deg']):.2f} deg recorded; "
                f"{metric}): the models do not predict a clear gain over it")
    first = tr.candidates[0] if tr.candidates else {}
    track = model_tracking(first, tr.settings or {}, tr.reference)
    if track["tracks"] is False:
        return ("the model's best guess: on the patient's model no candidate keeps the knee "
                "within 5 deg of the reference")
    rmse = track["model_rmse_deg"]
    return ("tuned gains: the models' best" + (f", predicted {rmse:.1f} deg after the transient"
                                             if rmse is not None else ""))


def proposal_view(tr: TuningRecord, picked: int) -> dict[str, Any] | None:
    """The optimiser's proposal and the model's best, as the GPs judge them, or None.

    Returns ``status`` ("proposed" | "no_safe_run"), ``rows`` (the proposal, when there is
    one, then the model's best: ``label``, ``index``, ``gains``, ``expected_rmse_deg``,
    ``rmse_interval_deg``, ``model_rmse_deg``, ``p_nc``, ``p_saturation``, ``runs_near``,
    ``safe``, ``preselected``: the row of ``picked``, the page's preselection), the runs it
    rests on (``own_runs``, ``own_ignored``,
    ``population_runs``, ``population_patients``) and ``default_reason``.
    """
    b = tr.settings.get("bayes")
    if not b:
        return None
    rows: list[dict[str, Any]] = []
    prop, best = b.get("proposal"), b.get("model_best")
    i_prop = b.get("proposal_index")
    if prop and isinstance(i_prop, int) and i_prop < len(tr.candidates):
        c = tr.candidates[i_prop]
        p_max = float((prop.get("settings") or {}).get("p_unsafe_max", 0.0))
        safe = (prop.get("p_nc") is not None and prop.get("p_saturation") is not None
                and prop["p_nc"] <= p_max and prop["p_saturation"] <= p_max)
        # the simulated response's tracking first: the GPs' numbers (the ensemble's
        # prediction over the whole run as model_rmse_deg) are what the row shows
        rows.append({**model_tracking(c, tr.settings, tr.reference),
                     "label": "Proposal (Bayesian optimiser)", "key": "proposal",
                     "index": i_prop, "source": prop.get("source"), "safe": safe,
                     **{k: prop.get(k) for k in ("gains", "expected_rmse_deg",
                                                 "rmse_interval_deg", "model_rmse_deg",
                                                 "p_nc", "p_saturation", "runs_near")},
                     "response": c.get("response")})
    i_best = int(b.get("model_best_index") or 0)
    if best and i_best < len(tr.candidates):
        first_is_run = _is_incumbent(tr, tr.candidates[i_best].get("gains") or {})
        rows.append({"label": ("Best run so far (rank #1)" if first_is_run
                               else "Model's best (IGA, rank #1)"), "key": "model_best",
                     "index": i_best, "source": "iga",
                     **{k: best.get(k) for k in ("gains", "expected_rmse_deg",
                                                 "rmse_interval_deg", "model_rmse_deg",
                                                 "p_nc", "p_saturation", "runs_near",
                                                 "safe")}})
    for r in rows:
        r["preselected"] = r["index"] == picked
    return {"status": b.get("status"), "rows": rows, "default_reason": b.get("default_reason"),
            "default_index_is_proposal": b.get("default_index") is not None
            and b.get("default_index") == b.get("proposal_index"),
            **{k: b.get(k) for k in ("own_runs", "own_ignored", "population_runs",
                                     "population_patients", "session_index")}}


def model_warnings(models: Sequence[ModelVersion]) -> list[str]:
    """Why the newest of ``models`` (oldest first) may not deserve trust: worse than the
    previous version, than persistence, or than the mean (free-run R² below 0). Versions are
    compared on their own held-out data, so a worse figure is a warning, not a proof."""
    if not models:
        return []
    newest = models[-1]
    m = newest.metrics or {}
    fr, pe = m.get("free_run") or {}, m.get("persistence") or {}
    out = []
    r2, rmse, pers = fr.get("r2"), fr.get("rmse_deg"), pe.get("rmse_deg")
    if r2 is not None and r2 < 0:
        out.append(f"Model v{newest.version} predicts the knee worse than its mean angle "
                   f"(free-run R² {r2:.3f} < 0).")
    if rmse is not None and pers is not None and rmse > pers:
        out.append(f"Model v{newest.version}'s free-run RMSE ({rmse:.2f} deg) is above "
                   f"persistence ({pers:.2f} deg: repeating the last measured angle).")
    if len(models) > 1:
        prev = (models[-2].metrics or {}).get("free_run") or {}
        if rmse is not None and prev.get("rmse_deg") is not None and rmse > prev["rmse_deg"]:
            out.append(f"Model v{newest.version} is worse than v{models[-2].version} "
                       f"(free-run RMSE {rmse:.2f} vs {prev['rmse_deg']:.2f} deg).")
    if out:
        out.append("Gains tuned on it are a guess: prefer the empirical gains, or compare "
                   "both references with empirical runs.")
    return out
