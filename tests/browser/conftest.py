"""Browser tests: a real ``labd serve`` on the simulated plant, driven by headless Chromium.

The browser is Debian's ``chromium`` (``scripts/test`` installs it); Playwright only drives it
and never downloads one. Without ``/usr/bin/chromium`` these tests fail, they do not skip.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from browser_support import CHROMIUM, CHROMIUM_FLAGS, TOKEN, VIEWPORT, Daemon, Requests
from playwright.sync_api import (
    Browser,
    BrowserContext,
    Page,
    Playwright,
    expect,
    sync_playwright,
)

# A shared machine can be slow: waits allow 10 s (each test still has its own 30 s timeout).
expect.set_options(timeout=10_000)


@pytest.fixture(scope="module")  # not session: sync Playwright holds an event loop open
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    """A daemon shared by the tests that do not restart it; each test starts from IDLE."""
    root = tmp_path_factory.mktemp("labd")
    d = Daemon(root / "data")
    d.start()
    try:
        yield d
    finally:
        d.stop()
        d.http.close()


@pytest.fixture
def idle_daemon(daemon: Daemon) -> Daemon:
    daemon.to_idle()
    return daemon


@pytest.fixture(scope="module")  # not session: sync Playwright holds an event loop open
def playwright_driver() -> Iterator[Playwright]:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium (scripts/test does)")
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")  # not session: sync Playwright holds an event loop open
def browser(playwright_driver: Playwright) -> Iterator[Browser]:
    """Debian's chromium, headless, in a fresh temporary profile; a context per test."""
    b = playwright_driver.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                   args=CHROMIUM_FLAGS)
    yield b
    b.close()


@pytest.fixture
def requests() -> Requests:
    return Requests()


@pytest.fixture
def context(browser: Browser) -> Iterator[BrowserContext]:
    ctx = browser.new_context(viewport=VIEWPORT)  # type: ignore[arg-type]
    ctx.set_default_timeout(10_000)
    yield ctx
    ctx.close()


@pytest.fixture
def page(context: BrowserContext, requests: Requests) -> Iterator[Page]:
    """A page that records every request; any JavaScript error fails the test."""
    p = context.new_page()
    errors: list[str] = []
    p.on("request", lambda r: requests.urls.append(r.url))
    p.on("websocket", lambda ws: requests.urls.append(ws.url))
    p.on("pageerror", lambda exc: errors.append(str(exc)))
    yield p
    assert not errors, f"JavaScript errors on the page: {errors}"
    assert not requests.outside_localhost(), requests.outside_localhost()


@pytest.fixture
def authed(context: BrowserContext) -> None:
    """Give the tab the token up front (the 401 -> dialog path has its own test)."""
    context.add_init_script(f"sessionStorage.setItem('labd.token', {TOKEN!r});")
