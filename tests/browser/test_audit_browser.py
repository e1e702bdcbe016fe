"""The audit log in chromium: a page at a time, filtered, the filter kept while paging, and a
bad filter value answered in words (issue 13: it was one 10,000 px page)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.browser.stack import (
    Shots,
    Stack,
    api_client,
    launch_browser,
    login,
    new_page,
    running_stack,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The server only (no bridge, no worker)."""
    yield from running_stack(tmp_path_factory, "audit-stack")


def test_the_audit_log_pages_and_filters(stack: Stack, shots_root: Path) -> None:
    shots = Shots(shots_root, "audit")
    c = api_client(stack, "clin_a")
    pid = c.post("/api/v1/patients", json={"code": "AUD1", "condition": "healthy"}).json()["id"]
    for _ in range(130):  # 130 reads of the patient by clin_a, besides logins and the create
        c.get(f"/api/v1/patients/{pid}").raise_for_status()
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser, width=1024, height=768)
        login(page, stack, "admin")
        page.goto(f"{stack.url}/admin/audit")
        rows = page.locator("#audit-table tbody tr")
        shots(page, "audit_newest")
        assert rows.count() == 50  # one page, not the whole log
        height = page.evaluate("document.documentElement.scrollHeight")
        assert height < 5000, height
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        assert page.locator("nav.pager a.older").count() == 2  # above and below the table
        assert page.locator("nav.pager a.newer").count() == 0  # the newest page

        page.fill("#a-actor", "CLIN_A")
        page.fill("#a-action", "read")
        page.fill("#a-patient", str(pid))
        page.fill("#a-limit", "40")
        page.click("#audit-filter button[type=submit]")
        page.wait_for_url(re.compile(r".*actor=CLIN_A.*"))
        shots(page, "audit_filtered")
        assert rows.count() == 40
        first_ids = [int(x) for x in page.locator("#audit-table tbody tr td:first-child")
                     .all_inner_texts()]
        assert first_ids == sorted(first_ids, reverse=True)
        for text in page.locator("#audit-table tbody tr td:nth-child(4)").all_inner_texts():
            assert text == "read"
        for text in page.locator("#audit-table tbody tr td:nth-child(6)").all_inner_texts():
            assert text == str(pid)

        seen = list(first_ids)
        while page.locator("nav.pager a.older").count():  # page to the oldest: 130 = 40*3 + 10
            page.locator("nav.pager a.older").first.click()
            page.wait_for_load_state()
            assert page.input_value("#a-action") == "read"  # the filter is kept
            seen += [int(x) for x in page.locator("#audit-table tbody tr td:first-child")
                     .all_inner_texts()]
        assert len(seen) == len(set(seen)) == 130
        assert page.locator("nav.pager a.newer").count() == 2
        page.locator("nav.pager a.newer").first.click()
        page.wait_for_load_state()
        assert rows.count() == 40
        page.locator("nav.pager a.newest").first.click()
        page.wait_for_load_state()
        assert [int(x) for x in page.locator("#audit-table tbody tr td:first-child")
                .all_inner_texts()] == first_ids

        # a bad value typed into the URL: 422 in words, naming it
        resp = page.goto(f"{stack.url}/admin/audit?since=2026-02-30")
        assert resp is not None and resp.status == 422
        assert "query.since" in page.inner_text("body")
        resp = page.goto(f"{stack.url}/admin/audit?since=2026-05-02&until=2026-05-01")
        assert resp is not None and resp.status == 422
        assert "the date range is empty" in page.inner_text("body")
        assert not page.js_errors, page.js_errors
        browser.close()
