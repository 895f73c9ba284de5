"""The status page in a real headless browser: Debian's Chromium driven by Playwright."""

from __future__ import annotations

import os
import time

import pytest

from service_helpers import Server, spec_yaml

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture
def page():
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian's chromium is not installed (scripts/setup.sh installs it)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        try:
            yield browser.new_page()
        finally:
            browser.close()


def test_status_page_progress_and_contact_sheet(tmp_path, page):
    srv = Server(tmp_path / "root").start()
    try:
        c = srv.client()
        jid = c.submit(spec_yaml({"dataset": {"scenes": 10}}), name="browser.yaml")    # 30 frames
        page.goto(srv.url + "/?refresh=150")   # poll fast enough to see a short job advance
        page.wait_for_selector("#login", state="visible", timeout=20000)    # no token yet: the form
        assert page.locator("#jobs").is_hidden()
        page.fill("#token", "not-the-token")
        page.click("#save")
        page.wait_for_function("document.getElementById('msg').textContent.includes('refused')", timeout=20000)
        time.sleep(0.6)                     # four polling periods later the message still stands
        assert "refused" in page.inner_text("#msg") and page.locator("#login").is_visible()
        page.fill("#token", srv.token)
        page.click("#save")
        row = f'tr[data-job="{jid}"]'
        page.wait_for_selector(row, timeout=20000)
        assert page.evaluate("sessionStorage.getItem('synth_token')") == srv.token
        assert page.inner_text(f"{row} td.spec") == "browser.yaml"
        # progress advances while the job runs
        seen = []
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            state = page.get_attribute(row, "data-state")
            value = page.evaluate(f"document.querySelector('{row} progress').value")
            if state == "running" and (not seen or value != seen[-1]):
                seen.append(value)
            if state == "done":
                break
            time.sleep(0.2)
        assert len(seen) >= 3 and seen == sorted(seen) and 0 < seen[1] < 30, seen
        assert page.evaluate(f"document.querySelector('{row} progress').max") == 30
        # done: 30/30 and the contact sheet appears (a decoded image of the right size)
        page.wait_for_function(f"document.querySelector('{row} progress').value === 30", timeout=30000)
        page.wait_for_function(f"() => {{ const i = document.querySelector('{row} img.sheet');"
                               " return !!i && i.complete && i.naturalWidth > 0; }", timeout=60000)
        assert page.evaluate(f"document.querySelector('{row} img.sheet').naturalWidth") == 960
        assert "30 / 30" in page.inner_text(f"{row} td.progress")
        # a reload keeps the token (session storage): no login form
        page.reload()
        page.wait_for_selector(row, timeout=20000)
        assert page.locator("#login").is_hidden()
    finally:
        srv.stop()
