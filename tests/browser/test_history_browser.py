"""The history page in chromium opens at the patient's progress (issue 30).

A demo patient with three past sessions (stored by the demo's seed: real recordings of the
in-silico pipeline): the progress chart is drawn at the top with the sessions' dates, the
per-session detail is folded, and once opened the stacked "gains tried" panels each have
their own session axis under them (issue 30: the first panel's ticks overlapped the second,
the others had none). Screenshots go where the other browser tests put theirs.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.orm import sessionmaker

from backend.db import make_engine
from backend.services import demo_seed
from tests.browser.stack import Shots, Stack, launch_browser, login, new_page, running_stack

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The server only, with the demo's patient H1 (three sessions, simulated by the demo's
    pipeline) stored in clinic A."""
    for st in running_stack(tmp_path_factory, "history-stack"):
        patient = demo_seed.DEMO_PATIENTS[0]  # H1: three healthy sessions
        histories = demo_seed.simulate_histories([patient], workers=1)
        engine = make_engine(st.db_url)
        with sessionmaker(engine)() as db:
            acc = demo_seed.DemoAccounts(  # the stack's clinic A, its users and its chair
                clinic_id=st.ids["clinic_a"], admin_id=st.ids["admin"],
                clinician_id=st.ids["clinician"], device_id=st.ids["device"],
                device_token=st.tokens["device"])
            seed = demo_seed.seed_patients(db, accounts_=acc, histories=histories,
                                           patients=[patient])
            db.commit()
            st.ids["history_patient"] = seed.patient_ids[patient.code]
        engine.dispose()
        yield st


def axis_boxes(page: Any, plot: str) -> list[dict[str, float]]:
    """Per panel of a plot, top to bottom: the panel's top and bottom (its plot area) and the
    bottom and number of its x axis' tick labels."""
    return page.evaluate("""(sel) => {
        const el = document.querySelector(sel);
        const top = el.querySelector('.main-svg').getBoundingClientRect().top;
        const full = el._fullLayout;
        const panels = Object.keys(full).filter((k) => /^yaxis\\d*$/.test(k))
            .map((k) => ({area_top: top + full[k]._offset,
                          area_bottom: top + full[k]._offset + full[k]._length}))
            .sort((a, b) => a.area_top - b.area_top);
        const axes = [...el.querySelectorAll('g.xaxislayer-above')].map((g) => {
            const r = g.getBoundingClientRect();
            return {top: r.top, bottom: r.bottom, n: g.querySelectorAll('text').length};
        }).sort((a, b) => a.top - b.top);
        return axes.map((a, i) => ({...a, ...panels[i]}));
    }""", plot)


def test_the_history_opens_at_the_progress_and_each_gain_panel_has_its_axis(
        stack: Stack, shots_root: Path) -> None:
    shots = Shots(shots_root, "history")
    pid = stack.ids["history_patient"]
    with playwright_api.sync_playwright() as pw:
        browser = launch_browser(pw)
        page = new_page(browser)
        login(page, stack, "admin")
        page.goto(f"{stack.url}/patients/{pid}/history")
        page.wait_for_selector("#progress-chart .main-svg")
        # each session's tick has two lines: its number and its date
        ticks = page.locator("#progress-chart g.xaxislayer-above text tspan.line"
                             ).all_text_contents()
        assert ticks[0::2] == ["S1", "S2", "S3"], ticks
        assert all(re.fullmatch(r"\d{4}-\d\d-\d\d", d) for d in ticks[1::2]), ticks
        legend = page.text_content("#progress-chart .legend") or ""
        for name in ("rho_min", "rho_max", "PW bound", "RMSE sine", "RMSE step", "current",
                     "comfort"):
            assert name in legend, legend
        assert page.is_hidden("#table-sine") and page.is_hidden("#tried-sine")
        shots(page, "history_opens_at_progress", full_page=False)
        shots(page, "history_folded")
        page.click("#detail-learning > summary")
        page.wait_for_selector("#tried-sine .main-svg")
        page.wait_for_timeout(500)
        boxes = axis_boxes(page, "#tried-sine")
        assert len(boxes) == 4, boxes  # one session axis per gain panel
        for b in boxes:  # each with its ticks, right under its own panel
            assert b["n"] >= 1 and b["top"] >= b["area_bottom"] - 1, boxes
        for upper, lower in itertools.pairwise(boxes):  # and above the next panel
            assert upper["bottom"] <= lower["area_top"], boxes
        page.locator("#tried-sine").scroll_into_view_if_needed()
        shots(page, "gains_tried", full_page=False)
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        assert not page.js_errors, page.js_errors
        browser.close()
