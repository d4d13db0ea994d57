"""The recorder's newest error, noted by either of its threads (shown in its stats)."""

from __future__ import annotations

import logging

log = logging.getLogger("phrilab.server.recorder")


class LastError:
    """The newest error text; each new text is logged once (a repeat is not)."""

    def __init__(self) -> None:
        self.text: str | None = None

    def note(self, text: str) -> None:
        if text != self.text:
            log.error("%s", text)
        self.text = text
