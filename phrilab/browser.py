"""Debian's Chromium, driven by Playwright: the one way tests and benchmarks open a browser.

Playwright's own browser download does not work on the station machines; the Debian package
(`chromium`, installed by scripts/system-deps.sh) is launched headless instead.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from controller.errors import InputError

CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking")


def chromium_path() -> str:
    """The Chromium binary; InputError naming the fix when it is not installed."""
    path = shutil.which("chromium")
    if path is None:
        raise InputError("Debian's chromium is not installed: run scripts/system-deps.sh")
    return path


def launch(playwright: Any) -> Any:
    """A headless Chromium browser from a running `sync_playwright()`."""
    return playwright.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))


@contextmanager
def chromium() -> Iterator[Any]:
    """Playwright and a Chromium browser for the block; both closed afterwards."""
    from playwright.sync_api import sync_playwright  # only where a browser runs

    with sync_playwright() as p:
        browser = launch(p)
        try:
            yield browser
        finally:
            browser.close()
