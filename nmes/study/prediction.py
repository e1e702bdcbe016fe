"""Does the model predict the closed loop? The study's check of each tuning (issue 17).

Before each real tuned run, gain sets drawn uniformly in the tuning's box are scored by the
tuner on the session's model (its cost: what it ranks candidates by) and run on copies of the
plant in the state of the real run (the real session is unchanged), scored there by SPEC 5's J
(RMSE + transient RMSE, with the non-tracking penalty): what the tuner should minimise. The
Spearman correlation of the two rankings says whether the tuner orders gain sets as the plant
does, whatever the model's absolute error.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from nmes.control import RiseController
from nmes.metrics import spearman_corr
from nmes.plant import Plant
from nmes.protocols import ControlledRun, execute
from nmes.simulation import closed_loop_cost, transient_s_of
from nmes.tuning import GAIN_NAMES, GainBox

FloatArray = npt.NDArray[np.float64]

RANKING_SETS = 30
"""Gain sets per tuning in the ranking check (issue 17 asks for at least 30)."""


@dataclass
class RankingCheck:
    """The model's and the plant's J of gain sets drawn in the box, and their rank agreement.

    Attributes
    ----------
    reference : "sine" or "step".
    gains : (n, 4) gain sets (alpha1, alpha2, ks, beta).
    model_cost : the tuner's cost of each on the model; plant_cost : J of each on a copy of
        the plant.
    spearman : rank correlation of the two (NaN when one side is constant): does the tuner
        order gain sets as the plant does.
    model_rmse_deg : the members' mean simulated RMSE of each (NaN where a member diverged);
        plant_rmse_deg : the RMSE of each on its copy of the plant.
    spearman_rmse : rank correlation of those two RMSEs: does the model predict the closed
        loop, apart from what the tuner adds to its cost (the members' spread, the PW
        variation, the non-tracking rule).
    """

    reference: str
    gains: FloatArray
    model_cost: FloatArray
    plant_cost: FloatArray
    spearman: float
    model_rmse_deg: FloatArray
    plant_rmse_deg: FloatArray
    spearman_rmse: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (every gain set with both costs)."""
        def num(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {"n": int(self.gains.shape[0]), "spearman": num(self.spearman),
                "spearman_rmse": num(self.spearman_rmse),
                "sets": [{"gains": dict(zip(GAIN_NAMES, map(float, g), strict=True)),
                          "model_cost": num(m), "plant_cost": num(p),
                          "model_rmse_deg": num(mr), "plant_rmse_deg": num(pr)}
                         for g, m, p, mr, pr in zip(self.gains, self.model_cost,
                                                    self.plant_cost, self.model_rmse_deg,
                                                    self.plant_rmse_deg, strict=True)]}


ModelView = Callable[[FloatArray], tuple[FloatArray, FloatArray]]
"""What the session's model says of gain sets (n, 4): (the tuner's cost, the simulated RMSE
in deg), each (n,)."""


def ranking_check(model_view: ModelView, plant: Plant, *,
                  reference: str, condition: str, rho_min_us: float, pw_upper_us: float,
                  box: GainBox, seed: int | list[int],
                  n_sets: int = RANKING_SETS, duration_s: float | None = None) -> RankingCheck:
    """Rank ``n_sets`` gain sets drawn in ``box`` on the model and on copies of ``plant``.

    ``model_view(gains (n, 4)) -> (cost, rmse_deg)`` is the tuner's cost on the model and
    the model's simulated RMSE (e.g. ``nmes.tuning.simulate_gains(...)``'s ``cost`` and
    ``mean_of("rmse_deg")``). ``plant`` is not touched: every gain set runs
    on its own ``copy.deepcopy(plant)``, the state of the plant just before the real run.
    ``seed`` seeds the draw of the gain sets.
    """
    if n_sets < 2:
        raise ValueError(f"a ranking needs at least 2 gain sets, got {n_sets}")
    gains = box.sample(np.random.default_rng(seed), n_sets)
    transient_s = transient_s_of(reference)
    cost, rmse = model_view(gains)
    predicted = np.asarray(cost, dtype=np.float64)
    model_rmse = np.asarray(rmse, dtype=np.float64)
    plant_cost = np.empty(n_sets)
    plant_rmse = np.empty(n_sets)
    for i, g in enumerate(gains):
        controller = RiseController(*g, pw0_us=rho_min_us, pw_upper_us=pw_upper_us)
        rec = execute(ControlledRun(controller, reference, condition, duration_s),
                      copy.deepcopy(plant))
        breakdown = closed_loop_cost(rec.t_s, rec.ref_deg, rec.angle_deg, transient_s)
        plant_cost[i] = breakdown.cost[0]
        plant_rmse[i] = breakdown.rmse_deg[0]
    return RankingCheck(reference, gains, predicted, plant_cost,
                        spearman_corr(predicted, plant_cost), model_rmse, plant_rmse,
                        _finite_spearman(model_rmse, plant_rmse))


def _finite_spearman(x: FloatArray, y: FloatArray) -> float:
    """Spearman over the pairs where both are finite (a diverged member has no RMSE)."""
    ok = np.isfinite(x) & np.isfinite(y)
    return spearman_corr(x[ok], y[ok]) if ok.sum() >= 2 else float("nan")


def trajectory_rmse_deg(simulated_deg: FloatArray, recorded_deg: FloatArray) -> float:
    """RMSE between the model's closed-loop simulation and the recorded run (deg); NaN if the
    simulation diverged or the two have different lengths."""
    if simulated_deg.shape != recorded_deg.shape or not np.all(np.isfinite(simulated_deg)):
        return float("nan")
    return float(np.sqrt(np.mean((simulated_deg - recorded_deg) ** 2)))
