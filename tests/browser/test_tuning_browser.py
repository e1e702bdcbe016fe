"""The tuning page in chromium: 'tracks on the model' judged after the transient (a flat answer
does not track), non-tracking candidates shown as such instead of their penalised cost,
near-duplicates merged, at most 5 candidates in the plot (issue 13, Outcome 5 and 10).

The session is brought to the tuning step through the API and the backend's services (no
worker: the tuning result is stored as the worker stores it, ``modeling.create_tuning_result``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator

import pytest
from sqlalchemy.orm import sessionmaker

from backend.db import make_engine
from backend.models import TherapySession
from backend.services import modeling
from tests.browser.stack import Stack, api_client, launch_browser, login, new_page, running_stack

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The server only."""
    yield from running_stack(tmp_path_factory, "tuning-stack")


def session_at_tuning(stack: Stack, code: str) -> int:
    """A new healthy patient's first session, brought to rho through the API (id)."""
    c = api_client(stack, "clin_a")
    pid = c.post("/api/v1/patients", json={"code": code, "condition": "healthy"}).json()["id"]
    sid = int(c.post(f"/api/v1/patients/{pid}/sessions", json={}).json()["id"])
    c.post(f"/api/v1/sessions/{sid}/setup", json={
        "current_ma": 80, "resting_angle_deg": 0, "device_id": stack.ids["device"]}
    ).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/motor-point", json={"description": "spot"}).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/rho", json={"rho_min_us": 120, "rho_max_us": 190}
           ).raise_for_status()
    return sid


def tuning_session(stack: Stack) -> int:
    sid = session_at_tuning(stack, "TUN1")
    t = [round(0.1 * k, 1) for k in range(300)]
    ref = [25.0 - 15.0 * math.cos(2 * math.pi * x / 10.0) for x in t]  # 10-40 deg sine
    gains = {"alpha1": 2.0, "alpha2": 3.0, "ks": 25.0, "beta": 4.0}

    def cand(g: dict[str, float], cost: float, angle: list[float]) -> dict[str, object]:
        return {"gains": g, "cost": cost, "rmse_deg": 3.0, "tracks": True,
                "response": {"angle_deg": angle, "pw_us": [150.0] * len(t)}}

    engine = make_engine(stack.db_url)
    with sessionmaker(engine)() as db:
        s = db.get(TherapySession, sid)
        assert s is not None
        s.state = "tuning"  # as after the identification run
        modeling.create_tuning_result(db, session=s, reference="sine", candidates=[
            cand(gains, 2.1, [r + 1.0 for r in ref]),                   # follows the sine
            cand({**gains, "ks": 25.5}, 2.2, [r + 1.2 for r in ref]),   # a near-duplicate
            cand({**gains, "ks": 60.0}, 10.9, [22.0] * len(t)),         # flat 22 deg
            {**cand({**gains, "beta": 1.0}, 1002.96, [0.0] * len(t)), "tracks": False},
            *(cand({**gains, "alpha1": 2.0 + k}, 3.0 + k, [r + 1.5 for r in ref])
              for k in range(1, 5)),                                    # four more that track
        ], settings={"t_s": t, "ref_deg": ref})
        db.commit()
    engine.dispose()
    return sid


def test_the_candidates_are_judged_as_a_run_would_be(stack: Stack) -> None:
    sid = tuning_session(stack)
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/tuning$"))
        page.click("#details-sine > summary")  # the candidates are folded under the recommendation
        table = page.locator("#cand-table-sine tbody tr")
        assert table.count() == 5  # 8 candidates, the near-duplicate merged, at most 5 shown
        rows = [table.nth(i).inner_text() for i in range(table.count())]
        assert "(+1)" in rows[0]
        text = page.inner_text("#cand-table-sine")
        # in the tuner's order: the flat answer (#2) and the penalised one (#3) do not track,
        # whatever their cost says; neither cost is shown
        assert ["does not track" in r for r in rows] == [False, True, True, False, False], rows
        assert "1002.96" not in text and "10.90" not in text
        plot = page.locator("[id^=cand-plot-] .main-svg").first
        plot.wait_for(timeout=30_000)
        names = page.evaluate(
            "[...document.querySelectorAll('[id^=cand-plot-]')][0].data.map(t => t.name)")
        assert len([n for n in names if n and "reference" not in n.lower()]) <= 5, names
        assert not page.js_errors, page.js_errors
        browser.close()
