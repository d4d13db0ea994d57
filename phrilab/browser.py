"""Debian's Chromium, driven by Playwright: the one way tests and benchmarks open a browser.

Playwright's own browser download does not work on the station machines; the Debian package
(`chromium`, installed by scripts/system-deps.sh) is launched headless instead.
"""

from __future__ import annotations

import os
import shutil
import signal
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


def _owner_flag(pid: int) -> str:
    # Chromium ignores switches it does not know: this one only marks who launched it.
    return f"--phrilab-owner={pid}"


def launch(playwright: Any) -> Any:
    """A headless Chromium browser from a running `sync_playwright()`, marked as this
    process's (kill_browsers finds it)."""
    return playwright.chromium.launch(
        executable_path=chromium_path(), args=[*CHROMIUM_ARGS, _owner_flag(os.getpid())]
    )


def kill_browsers() -> int:
    """SIGKILL every Chromium this process launched; returns how many were killed.

    The way out of a page that never answers: Playwright's evaluate has no timeout, and its
    event loop swallows the SIGALRM pytest-timeout relies on, so only the browser's death
    ends the call (with TargetClosedError). Linux only (/proc)."""
    flag = _owner_flag(os.getpid()).encode()
    killed = 0
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except OSError:
            continue  # gone, or not ours to read
        if flag in argv:
            try:
                os.kill(int(entry.name), signal.SIGKILL)
                killed += 1
            except ProcessLookupError:
                pass
    return killed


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
