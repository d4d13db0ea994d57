"""A real-time priority for the server's threads on the prompt's path (the recorder's reader,
the event loop that sends the prompt)."""

from __future__ import annotations

import os
from typing import Final

PROMPT_PRIORITY: Final = 20
"""SCHED_FIFO priority of the threads on the prompt's path (below the controller's 40)."""


def prefer_cpu(priority: int = PROMPT_PRIORITY) -> str:
    """Give the calling thread a real-time FIFO priority, if the OS allows it (root or
    CAP_SYS_NICE); what was granted. For threads that wake, work briefly and sleep: a prompt
    update must not wait behind other processes' work on a busy station."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"normal ({exc.__class__.__name__})"
    return f"SCHED_FIFO {priority}"
