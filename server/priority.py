"""CPU priorities of the server's threads: real-time for those on the prompt's path (the
recorder's reader, the event loop that sends the prompt), the lowest for long computations
(the Results page's analysis)."""

from __future__ import annotations

import os
import threading
from typing import Final

PROMPT_PRIORITY: Final = 20
"""SCHED_FIFO priority of the threads on the prompt's path (below the controller's 40)."""
BACKGROUND_NICE: Final = 19
"""Nice value of a thread doing long computations: it runs when nothing else wants the CPU."""


def prefer_cpu(priority: int = PROMPT_PRIORITY) -> str:
    """Give the calling thread a real-time FIFO priority, if the OS allows it (root or
    CAP_SYS_NICE); what was granted. For threads that wake, work briefly and sleep: a prompt
    update must not wait behind other processes' work on a busy station."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"normal ({exc.__class__.__name__})"
    return f"SCHED_FIFO {priority}"


def background_cpu(nice: int = BACKGROUND_NICE) -> str:
    """Give the calling thread the normal policy at the lowest priority: for long
    computations, which otherwise inherit the real-time policy of the thread that started
    them. Lowering a priority needs no privilege; what was granted."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        # Linux keeps a nice value per thread: this changes the calling thread only.
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (OSError, AttributeError) as exc:
        return f"unchanged ({exc.__class__.__name__})"
    return f"SCHED_OTHER nice {nice}"
