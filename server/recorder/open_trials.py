"""The trials the recorder records now: shared by the API threads (open, discard, abandon),
the reader thread (routes their records, finishes them) and the writer thread (recovery)."""

from __future__ import annotations

import threading
from collections.abc import Iterable


class OpenTrials:
    """Open trial ids, their sessions, and the recovered trials not yet confirmed.

    Every change holds one lock; `ids` is an immutable snapshot the reader reads without it.
    A recovered trial (found armed or running at start-up) stays open until the controller's
    status shows whether it still runs it.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ids: frozenset[int] = frozenset()
        self._session_of: dict[int, int | None] = {}
        self._unconfirmed: set[int] = set()
        self._running_seen: set[int] = set()

    @property
    def ids(self) -> frozenset[int]:
        return self._ids

    def __contains__(self, trial_id: int) -> bool:
        return trial_id in self._ids

    def __bool__(self) -> bool:
        return bool(self._ids)

    def open(self, trial_id: int, session_id: int | None) -> None:
        """Record the records carrying this trial id from now on."""
        with self._lock:
            self._session_of[trial_id] = session_id
            self._ids = self._ids | {trial_id}
            self._running_seen.discard(trial_id)

    def recovered(self, rows: Iterable[tuple[int, int | None]]) -> None:
        """(trial id, session id) of trials left unfinished by an earlier server."""
        with self._lock:
            for trial_id, session_id in rows:
                self._session_of[trial_id] = session_id
                self._unconfirmed.add(trial_id)
            self._ids = frozenset(self._session_of)

    def discard(self, trial_id: int) -> None:
        """Nothing of this trial will come (its arm failed)."""
        with self._lock:
            self._ids = self._ids - {trial_id}

    def close(self, trial_id: int) -> None:
        """The trial is finished, or about to be: record no more of it."""
        with self._lock:
            self._ids = self._ids - {trial_id}
            self._unconfirmed.discard(trial_id)

    def close_all(self) -> list[int]:
        """Every open trial (the controller died), sorted; none is open afterwards."""
        with self._lock:
            gone = sorted(self._ids)
            self._ids = frozenset()
            self._unconfirmed.clear()
        return gone

    def session_of(self, trial_id: int) -> int | None:
        return self._session_of.get(trial_id)

    def first_running(self, trial_id: int) -> bool:
        """True the first time this opening of the trial is seen running."""
        with self._lock:
            if trial_id in self._running_seen:
                return False
            self._running_seen.add(trial_id)
            return True

    def unconfirmed(self) -> list[int]:
        """Recovered trials the controller has not been asked about yet, sorted."""
        with self._lock:
            return sorted(self._unconfirmed)

    def confirmed(self) -> None:
        """The controller's status was checked against every recovered trial."""
        with self._lock:
            self._unconfirmed.clear()
