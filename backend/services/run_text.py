"""A run's end in the clinician's words: what stopped it and what to do next.

One table for every page (step pages, history, report) and the browser (handed to the JS
through the page data). The causes are the bridge's ``stop_cause`` values
(docs/device-api.md), plus the backend's own ones (a run cancelled before it started, a
device that stopped answering).
"""

from __future__ import annotations

from typing import Any

STOP_CAUSES: dict[str, tuple[str, str]] = {
    "browser_stop": ("Stopped by the clinician (STOP button, Space or Escape).",
                     "Check on the patient; repeat the run when ready."),
    "patient_button": ("Stopped by the patient's stop button.",
                       "Ask the patient why (pain, discomfort, fear); lower the PW upper bound "
                       "or the current before repeating, or end the session."),
    "angle_missing": ("Stopped for safety: the goniometer gave no reading.",
                      "Check the goniometer's cable and fixation, then repeat."),
    "angle_frozen": ("Stopped for safety: the goniometer reading did not change for 1 s "
                     "(sensor stuck or disconnected).",
                     "Check the goniometer, then repeat."),
    "angle_out_of_range": ("Stopped for safety: the knee left the safe range of angles.",
                           "Check the leg position and the resting angle set at setup; lower "
                           "the PW upper bound before repeating."),
    "deadline_missed": ("Stopped for safety: the control loop stalled (no control update in "
                        "time: the stimulation could no longer follow the knee).",
                        "Close other programs on the bridge PC (or run it with real-time "
                        "scheduling), then repeat."),
    "link_lost": ("Stopped for safety: the bridge lost the connection to the server.",
                  "Check the network of the bridge PC; repeat once it is back."),
    "device_lost": ("The device stopped answering during the run (bridge lost or "
                    "restarted).",
                    "Check that the bridge is running and connected; the recorded samples "
                    "arrive when it is back. Repeat the run."),
    "tracking_lost": ("Ended: the knee stayed more than 5 deg from the reference for 5 s.",
                      "Consider other gains or a lower reference; repeat when ready."),
    "duration_limit": ("Ended at the planned duration before the test was over.",
                       "Repeat with a longer plan, or record the values by hand."),
    "bridge_error": ("Stopped: an error on the bridge (driver or stimulator).",
                     "Look at the bridge's log, check the stimulator, then repeat."),
    "electrode_error": ("Stopped: the stimulator reported an electrode error (an electrode "
                        "came off, dried out, or its lead is broken); it stopped the pulses "
                        "itself.",
                        "Check the electrodes' contact and gel and their leads, then repeat."),
    "stimulator_lost": ("Stopped: the bridge lost the stimulator (its USB cable came out, it "
                        "was switched off, or it stopped answering); the stimulator's own "
                        "watchdog ends the pulses within 1.5 s.",
                        "Check the stimulator's USB cable and power. The bridge reconnects "
                        "by itself once the stimulator is back; then repeat the run."),
    "stop_unconfirmed": ("Stopped, but the stimulator did not confirm the stop: the bridge "
                         "stopped talking to it so that its own watchdog ends the pulses "
                         "within 1.5 s.",
                         "Make sure the stimulator shows no stimulation before anything "
                         "else; check its cable. If it happens again, have the stimulator "
                         "checked before the next session."),
    "bridge_restart": ("Stopped: the bridge was restarted during the run.",
                       "Repeat the run."),
    "bridge_shutdown": ("Stopped: the bridge program was shut down during the run.",
                        "Start the bridge again, then repeat."),
    "plan_refused": ("Not started: the bridge refused the plan (limits outside its safety "
                     "rules).",
                     "Check the current, frequency and PW upper bound, then plan again."),
    "session_abandoned": ("Ended: the session was abandoned while this run was unfinished.",
                          "Nothing to do for this run; its stored samples are kept."),
    "superseded": ("Cancelled: another run of the session was planned in its place.",
                   "Nothing to do."),
}
"""stop cause -> (what happened, what to do next)."""


STALL_PHASES: dict[str, str] = {
    "sink": "handing the sample to the bridge's journal",
    "hook": "the bridge's per-sample hook (live view)",
    "bookkeeping": "the control loop's own bookkeeping",
    "sleep": "the wait for the next tick",
    "wake_up": "waking up for the next tick (the loop ran again only late after its sleep)",
    "reference": "computing the reference",
    "read": "reading the goniometer",
    "reading_age": "asking the goniometer how old its reading was",
}
"""A stall's phase (``timing.stall.phase`` of the bridge's report) in words."""


def stall_text(timing: dict[str, Any] | None) -> str | None:
    """Where the time went in a ``deadline_missed`` stop, from the bridge's ``timing.stall``
    (None when the report has none, e.g. an older bridge)."""
    stall = (timing or {}).get("stall")
    if not isinstance(stall, dict):
        return None
    try:
        phase = str(stall["phase"])
        after_pw = stall["sink_ms"] + stall["hook_ms"] + stall["bookkeeping_ms"]
        return (f"The PW was held {stall['held_ms']:.0f} ms (limit {stall['limit_ms']:.0f} ms), "
                f"most of it in {STALL_PHASES.get(phase, phase)} "
                f"({stall[phase + '_ms']:.1f} ms). The control tick woke "
                f"{stall['wake_late_ms']:.1f} ms after its deadline; the previous tick's work "
                f"after its PW took {after_pw:.1f} ms, this tick's goniometer read "
                f"{stall['read_ms']:.1f} ms.{_kernel_words(stall)}")
    except (KeyError, TypeError, ValueError):
        return None


MISSED_TICKS_MAX_FRACTION = 0.001
"""The share of a run's control ticks the bridge may miss (0.1 %); above it the run is marked."""


def timing_flag(timing: dict[str, Any] | None, n_samples: int) -> dict[str, Any] | None:
    """A run whose bridge missed more than :data:`MISSED_TICKS_MAX_FRACTION` of its ticks:
    ``missed_deadlines``, ``ticks``, ``fraction`` and the account in words (None otherwise).

    A missed tick held the previous PW one tick longer (the samples record what the
    stimulator held, so such a run stays training data, its metrics stand); the mark says
    the loop did not run at its rate, so that a run is not read as the controller's alone.
    """
    t = timing or {}
    missed = int(t.get("missed_deadlines") or 0)
    if n_samples <= 0 or missed / n_samples <= MISSED_TICKS_MAX_FRACTION:
        return None
    fraction = missed / n_samples
    words = (f"The control loop missed {missed} of {n_samples} ticks ({100 * fraction:.2f} %, "
             f"more than the {100 * MISSED_TICKS_MAX_FRACTION:.1f} % a run may miss): the PW "
             "was held longer than one tick there.")
    if t.get("tick_p99_ms") is not None and t.get("jitter_ms") is not None:
        words += (f" A tick's work took {float(t['tick_p99_ms']):.1f} ms at the 99th "
                  f"percentile and it woke up to {float(t['jitter_ms']):.1f} ms late.")
    detail = stall_text(t)
    if detail:
        words += " " + detail
    return {"missed_deadlines": missed, "ticks": n_samples, "fraction": fraction,
            "text": words + " Check what else runs on the bridge PC."}


def host_froze(stall: dict[str, Any] | None) -> bool:
    """Whether a stall's account shows the bridge's machine stopped by its hypervisor: the
    steal time counted around the stall covers most of the held PW (steal is counted over all
    virtual CPUs, in 10 ms steps; a machine running normally steals a few ms in that window).
    """
    if not stall or stall.get("steal_ms") is None:
        return False
    return bool(stall["steal_ms"] >= 0.8 * stall["held_ms"] - 20.0)


def _kernel_words(stall: dict[str, Any]) -> str:
    """What the bridge PC's kernel counted around the stall, when the bridge says it."""
    if stall.get("window_ms") is None:
        return ""
    words = (f" Meanwhile (a {stall['window_ms']:.0f} ms window) the bridge PC's hypervisor "
             f"held back {stall['steal_ms']:.0f} ms of its CPUs' time, the control loop waited "
             f"{stall['run_queue_wait_ms']:.0f} ms for a CPU and had {stall['major_faults']} "
             "page faults from disk.")
    if host_froze(stall):
        words += (" The bridge runs in a virtual machine that its host stopped for that long: "
                  "nothing on the bridge can prevent it; run the bridge on a PC of its own.")
    return words


def stop_text(cause: str | None,
              timing: dict[str, Any] | None = None) -> dict[str, str] | None:
    """The words of ``cause`` ({cause, what, next}, and ``detail`` where the bridge said more:
    a stall's account from ``timing``); an unknown cause is named as it is."""
    if not cause:
        return None
    what, nxt = STOP_CAUSES.get(cause, (f"Stopped ({cause.replace('_', ' ')}).",
                                        "Repeat the run when ready."))
    out = {"cause": cause, "what": what, "next": nxt}
    detail = stall_text(timing) if cause == "deadline_missed" else None
    if detail:
        out["detail"] = detail
    return out


def stop_causes_json() -> dict[str, Any]:
    """The table for the page data (the JS shows a cause pushed by the live stream)."""
    return {c: {"what": w, "next": n} for c, (w, n) in STOP_CAUSES.items()}
