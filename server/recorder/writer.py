"""The recorder's writer thread: applies the work queue in order and stores samples in
chunks about every `flush_s` (a finish, a sync and the stop store at once).

An item whose application failed (the database refused a write: disk full, read-only, locked,
gone) is kept and applied again after RETRY_S (doubling up to RETRY_MAX_S) until it
succeeds, so a trial the controller finished is finished in the database as soon as storage
is back, with the controller's own outcome. `storage()` tells whether writes are failing now.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import deque
from datetime import UTC, datetime
from typing import Any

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

RETRY_S = 0.2
"""First wait before a failed item is applied again, s (then doubled)."""
RETRY_MAX_S = 2.0
"""Longest wait between two attempts, s."""
RETRIED = (OpenTrial, MarkRunning, FinishTrial)
"""Items whose effect is lost unless applied again (records and events stay pending in the
store by themselves)."""


class Writer:
    """Everything the writer thread owns: the store (open trials' states, pending rows),
    the recovery it runs first, the items to apply again, and the flush timer. Other threads
    only `put` work and read `storage()`."""

    def __init__(self, store: TrialStore, recovery: Recovery, flush_s: float) -> None:
        self.store = store
        self.recovery = recovery
        self.flush_s = flush_s
        self.queue: queue.Queue[WorkItem] = queue.Queue()
        self.last_flush_ms = 0.0
        self.retry: deque[WorkItem] = deque()
        """Failed items, oldest first: applied again before anything newer."""
        self.retry_s = RETRY_S
        self.retry_at = 0.0
        self.failures = 0
        """Failed attempts since the last success."""
        self.down_since: datetime | None = None
        self.down_error: str | None = None
        self._give_up_at: float | None = None

    def put(self, item: WorkItem) -> None:
        """Any thread."""
        self.queue.put(item)

    def storage(self) -> dict[str, Any]:
        """Whether the database takes the recorder's writes (any thread): `ok`, since when it
        does not, the error, and what waits to be written."""
        store = self.store
        waiting = sum(sum(len(p) for p in s.pending) for s in list(store.trials.values()))
        since = self.down_since
        return {
            "ok": since is None,
            "since": since.isoformat() if since is not None else None,
            "error": self.down_error,
            "failures": self.failures,
            "waiting_records": waiting,
            "waiting_events": len(store.events),
            "waiting_items": len(self.retry),
        }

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
            now = time.monotonic()
            if self.retry and now >= self.retry_at:
                item = self.retry.popleft()
            else:
                wake = next_flush if not self.retry else min(next_flush, self.retry_at)
                try:
                    if stopping:
                        item = self.queue.get_nowait()
                    else:
                        item = self.queue.get(timeout=max(0.0, wake - now))
                except queue.Empty:
                    item = None
            try:
                urgent = item is not None and self.apply(item)
                stopping = stopping or isinstance(item, Stop)
                if urgent or time.monotonic() >= next_flush or (stopping and item is None):
                    self.flush()
                    next_flush = time.monotonic() + self.flush_s
                    self.succeeded()
                elif isinstance(item, RETRIED):
                    self.succeeded()
                if isinstance(item, Sync):
                    item.done.set()
            except Exception as exc:  # the writer must outlive any bug
                self.failed(item, exc)
                next_flush = max(next_flush, self.retry_at)  # not again at every item
            if stopping and item is None:
                if self.retry and not self._last_chance():
                    continue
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
        """Applying `item`, or the flush after it, raised: noted, storage marked down, and an
        item whose effect would be lost is kept to be applied again (before anything newer).
        A sync waiting on it is released."""
        if self.failures == 0:
            log.exception("recorder writer")
        self.failures += 1
        self.store.errors.note(f"writer: {exc!r}")
        if self.down_since is None:
            self.down_since = datetime.now(UTC)
        self.down_error = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        if isinstance(item, RETRIED):
            self.retry.appendleft(item)
        self.retry_at = time.monotonic() + self.retry_s
        self.retry_s = min(RETRY_MAX_S, self.retry_s * 2)
        if isinstance(item, Sync):
            item.done.set()

    def succeeded(self) -> None:
        """A write went through: storage is up again once nothing waits any more."""
        self.retry_s = RETRY_S
        if self.retry or any(s.pending for s in self.store.trials.values()) or self.store.events:
            return
        if self.down_since is not None:
            log.warning("recorder: storage is back; everything waiting was written")
        self.failures = 0
        self.down_since = None
        self.down_error = None

    def _last_chance(self) -> bool:
        """Stopping with items still failing: wait for their next attempt unless the stop has
        waited RETRY_MAX_S already (True: give up, what is left is logged)."""
        if self._give_up_at is None:
            self._give_up_at = time.monotonic() + RETRY_MAX_S
        if time.monotonic() < self._give_up_at:
            time.sleep(max(0.0, min(self.retry_at, self._give_up_at) - time.monotonic()))
            return False
        log.error("recorder stopped with %d items not written: %s", len(self.retry), self.retry)
        return True

    def flush(self) -> None:
        started = time.perf_counter()
        self.store.flush()
        self.last_flush_ms = (time.perf_counter() - started) * 1e3
