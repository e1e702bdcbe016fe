"""The tuning page in chromium with the Bayesian optimiser's proposal (docs/bayes.md, "In the
platform"): the proposal and the model's best with their expected RMSE, the proposal
preselected and drawn in the plot, and "Use the picked gains" choosing it.

The tuning result is stored as the worker stores it (``modeling.with_proposal`` on a proposal
built in the test; no worker), on the server-only stack of the tuning page's browser test.
"""

from __future__ import annotations

import re

import pytest
from sqlalchemy.orm import sessionmaker

from backend.db import make_engine
from backend.models import TherapySession
from backend.services import modeling
from tests.browser.stack import Stack, launch_browser, login, new_page
from tests.browser.test_pages import _session_proposal
from tests.browser.test_tuning_browser import session_at_tuning, stack

__all__ = ["stack"]  # the module's server-only stack fixture

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")


def test_the_proposal_is_shown_preselected_drawn_and_chosen(stack: Stack) -> None:
    sid = session_at_tuning(stack, "BAY1")
    t = [round(0.05 * k, 2) for k in range(600)]
    gains = {"alpha1": 2.0, "alpha2": 3.0, "ks": 25.0, "beta": 4.0}
    iga = [{"gains": g, "cost": c, "rmse_deg": c, "tracks": True,
            "response": {"angle_deg": [25.0] * len(t), "pw_us": [150.0] * len(t)}}
           for g, c in ((gains, 2.1), ({**gains, "ks": 40.0}, 3.0))]
    cands, settings = modeling.with_proposal(
        iga, {"t_s": t, "ref_deg": [25.0] * len(t), "trajectory_dt_s": 0.05},
        _session_proposal(centred_on_own=True))
    engine = make_engine(stack.db_url)
    with sessionmaker(engine)() as db:
        s = db.get(TherapySession, sid)
        assert s is not None
        s.state = "tuning"
        tr = modeling.create_tuning_result(db, session=s, reference="sine", candidates=cands,
                                           settings=settings)
        db.commit()
        tuning_id, proposal_index = tr.id, settings["bayes"]["proposal_index"]
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/tuning$"))
        assert page.get_attribute("#recommendation-sine", "data-kind") == "proposal"
        page.click("#details-sine > summary")  # the optimiser's figures are folded
        prop = page.locator("#bayes-table-sine .bayes-proposal")
        assert prop.locator(".expected-rmse").inner_text() == "3.40"
        assert prop.locator(".rmse-interval").inner_text() == "2.10–5.60"
        assert prop.locator(".runs-near").inner_text() == "3"
        best = page.locator("#bayes-table-sine .bayes-model_best")
        assert best.locator(".expected-rmse").inner_text() == "4.70"
        assert page.is_checked(f"#pick-{tuning_id}-bayes")
        page.locator(f"#cand-plot-{tuning_id} .main-svg").first.wait_for(timeout=30_000)
        names = page.evaluate(f"document.getElementById('cand-plot-{tuning_id}')"
                              ".data.map(t => t.name)")
        assert "proposal" in names, names
        page.click("#use-gains")
        page.wait_for_url(re.compile(r".*/controlled$"))
        assert not page.js_errors, page.js_errors
        browser.close()
    with sessionmaker(engine)() as db:
        chosen = modeling.list_tuning_results(db, session_id=sid)[0]
        assert chosen.chosen_index == proposal_index
        assert chosen.chosen_gains == cands[proposal_index]["gains"]
    engine.dispose()
