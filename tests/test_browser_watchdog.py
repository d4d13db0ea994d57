"""The browser tests' way out of a page that never answers (phrilab.browser.kill_browsers,
used by the conftest watchdog): a page spinning in JavaScript holds Playwright's evaluate,
which has no timeout, until its Chromium is killed."""

from __future__ import annotations

import shutil
import threading
import time

import pytest

from phrilab.browser import chromium, kill_browsers

pytestmark = pytest.mark.browser


def test_killing_the_browser_ends_a_call_to_a_spinning_page() -> None:
    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed (scripts/system-deps.sh)")
    from playwright.sync_api import Error

    killed: list[int] = []
    with chromium() as browser:
        page = browser.new_page()
        timer = threading.Timer(2.0, lambda: killed.append(kill_browsers()))
        timer.start()
        started = time.monotonic()
        with pytest.raises(Error, match="closed"):
            page.evaluate("() => { for (;;) {} }")
        timer.join()
    assert killed and killed[0] >= 1  # the browser process at least
    assert time.monotonic() - started >= 2.0  # it was the kill, not the call, that ended it
    assert kill_browsers() == 0  # nothing of ours is left
