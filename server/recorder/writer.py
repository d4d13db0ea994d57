"""The recorder's writer thread: applies the work queue in order and stores samples in
chunks about every `flush_s` (a finish, a sync and the stop store at once)."""

from __future__ import annotations

import logging
import queue
import time

from server.recorder.recovery import Recovery
from server.recorder.store import TrialStore
from server.recorder.work import (
    DiscardTrial,
    FinishTrial,
    MarkRunning,
    OpenTrial,
    Records,
    Stop,
    StoreEvent,
    Sync,
    WorkItem,
)

log = logging.getLogger("phrilab.server.recorder")


class Writer:
    """Everything the writer thread owns: the store (open trials' states, pending rows),
    the recovery it runs first, and the flush timer. Other threads only `put` work."""

    def __init__(self, store: TrialStore, recovery: Recovery, flush_s: float) -> None:
        self.store = store
        self.recovery = recovery
        self.flush_s = flush_s
        self.queue: queue.Queue[WorkItem] = queue.Queue()
        self.last_flush_ms = 0.0

    def put(self, item: WorkItem) -> None:
        """Any thread."""
        self.queue.put(item)

    def run(self) -> None:
        """The thread: recovery, then the queue until Stop and everything before it is done."""
        try:
            self.recovery.run()
        except Exception as exc:
            log.exception("recorder recovery")
            self.store.errors.note(f"recovery: {exc!r}")
        next_flush = time.monotonic() + self.flush_s
        stopping = False
        while True:
            item: WorkItem | None
            try:
                if stopping:
                    item = self.queue.get_nowait()
                else:
                    item = self.queue.get(timeout=max(0.0, next_flush - time.monotonic()))
            except queue.Empty:
                item = None
            try:
                urgent = item is not None and self.apply(item)
                stopping = stopping or isinstance(item, Stop)
                if urgent or time.monotonic() >= next_flush or (stopping and item is None):
                    self.flush()
                    next_flush = time.monotonic() + self.flush_s
                if isinstance(item, Sync):
                    item.done.set()
            except Exception as exc:  # the writer must outlive any bug
                self.failed(item, exc)
            if stopping and item is None:
                return

    def apply(self, item: WorkItem) -> bool:
        """Apply one item; True if everything pending should be stored now. Raises with the
        item still appliable (what it would have stored stays pending)."""
        store = self.store
        if isinstance(item, Records):
            store.state(item.trial_id).pending.append(item.records)
        elif isinstance(item, StoreEvent):
            store.events.append(item.row)
        elif isinstance(item, OpenTrial):
            store.state(item.trial_id, item.session_id)
        elif isinstance(item, DiscardTrial):
            store.forget(item.trial_id)
        elif isinstance(item, MarkRunning):
            store.mark_running(item.trial_id)
        elif isinstance(item, FinishTrial):
            store.flush_trial(item.trial_id, fill_tail=item.from_log)
            store.finalize(item.trial_id, item.status, item.reason)
            return True
        return isinstance(item, Sync)

    def failed(self, item: WorkItem | None, exc: Exception) -> None:
        """Applying `item`, or the flush after it, raised: noted, and the thread goes on (the
        item could be applied again). A sync waiting on it is released."""
        log.exception("recorder writer")
        self.store.errors.note(f"writer: {exc!r}")
        if isinstance(item, Sync):
            item.done.set()

    def flush(self) -> None:
        started = time.perf_counter()
        self.store.flush()
        self.last_flush_ms = (time.perf_counter() - started) * 1e3
