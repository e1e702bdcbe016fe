"""In chromium against the real server: the redirect after login stays on this origin whatever
``next`` says, and the pages (and /docs) run under the CSP without a violation."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import pytest

from tests.browser.stack import PASSWORD, Stack, launch_browser, running_stack

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")

OFF_SITE_NEXT = ["/%5Cexample.invalid/x", "/%09/example.invalid/x", "//example.invalid/x",
                 "/\\example.invalid/x", "https://example.invalid/x", "%2F%2Fexample.invalid",
                 "/%0A/example.invalid/x", "javascript:alert(1)", "/%5C%5Cexample.invalid"]


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The server alone (no bridge or worker is needed here)."""
    yield from running_stack(tmp_path_factory, "security-stack")


@pytest.fixture(scope="module")
def browser(stack: Stack) -> Iterator[Any]:
    with playwright_api.sync_playwright() as p:
        b = launch_browser(p)
        yield b
        b.close()


def _page(browser: Any) -> tuple[Any, Any, list[str], list[str]]:
    ctx = browser.new_context()
    page = ctx.new_page()
    hosts: list[str] = []
    violations: list[str] = []
    page.on("request", lambda r: hosts.append(urlsplit(r.url).hostname or r.url))
    page.on("console", lambda m: violations.append(m.text)
            if "Content Security Policy" in m.text else None)
    return ctx, page, hosts, violations


def _log_in(page: Any, stack: Stack, query: str) -> None:
    page.goto(f"{stack.url}/login?next={query}")
    page.get_by_label("User name").fill("clin_a")
    page.get_by_label("Password").fill(PASSWORD)
    page.keyboard.press("Enter")


@pytest.mark.parametrize("query", OFF_SITE_NEXT)
def test_login_never_sends_the_browser_off_site(stack: Stack, browser: Any, query: str) -> None:
    ctx, page, hosts, _ = _page(browser)
    try:
        _log_in(page, stack, query)
        page.wait_for_url(re.compile(r"^http://127\.0\.0\.1:\d+/patients$"), timeout=15_000)
        assert set(hosts) == {"127.0.0.1"}, hosts
    finally:
        ctx.close()


def test_login_goes_to_a_page_of_this_origin(stack: Stack, browser: Any) -> None:
    ctx, page, _, _ = _page(browser)
    try:
        _log_in(page, stack, "/patients/new")
        page.wait_for_url(f"{stack.url}/patients/new", timeout=15_000)
        assert page.url == f"{stack.url}/patients/new"
    finally:
        ctx.close()


def test_pages_and_docs_run_under_the_csp(stack: Stack, browser: Any) -> None:
    ctx, page, hosts, violations = _page(browser)
    try:
        _log_in(page, stack, "/patients")
        page.wait_for_url(f"{stack.url}/patients", timeout=15_000)
        page.goto(f"{stack.url}/patients/new")
        page.get_by_label(re.compile("^Code")).fill("S1")
        page.get_by_role("button", name=re.compile("Create", re.I)).click()
        page.wait_for_url(re.compile(r".*/patients/\d+$"), timeout=15_000)
        page.goto(page.url + "/history")
        page.wait_for_load_state("networkidle")
        page.goto(f"{stack.url}/docs")
        page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
        assert "NMES-RISE" in page.inner_text(".swagger-ui .info .title")
        assert not violations, violations
        assert set(hosts) == {"127.0.0.1"}, hosts  # no CDN
    finally:
        ctx.close()


def test_a_wrong_password_says_so(stack: Stack, browser: Any) -> None:
    """Issue 30: it read "You are not logged in (or the session expired)"."""
    ctx, page, _, _ = _page(browser)
    try:
        page.goto(f"{stack.url}/login")
        page.get_by_label("User name").fill("clin_a")
        page.get_by_label("Password").fill("not-the-password")
        page.keyboard.press("Enter")
        page.wait_for_selector("#flash:not([hidden])", timeout=15_000)
        text = page.inner_text("#flash")
        assert "Wrong user name or password" in text and "not logged in" not in text, text
        assert page.url.endswith("/login")
    finally:
        ctx.close()
