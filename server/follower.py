"""One reader kept on the controller's shared-memory stream across controller restarts.

    follower = StreamFollower(stream_name(data_dir))
    step = follower.poll(time.monotonic())     # once per tick
    if step.attached:                          # a new controller: a new clock, start over
        ...
    if follower.reader is not None:
        chunk = follower.reader.read()

A reader whose segment was closed, removed or replaced (a new controller took the name) is
dropped, after a last read if the caller asks for one, and the follower attaches to the
current segment, trying again every `retry_s` while there is none. The recorder and the live
view each follow the stream with one (docs/stream.md: readers never slow the controller).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from controller.stream import Start, StreamError, StreamReader

RETRY_S: Final = 0.5
"""How often to look for the controller's stream while there is none, s."""
ALIVE_TIMEOUT_S: Final = 0.5
"""A writer whose heartbeat is older than this counts as offline, s."""


@dataclass(frozen=True)
class FollowStep:
    """What one `poll` changed."""

    detached: bool = False
    """The reader was dropped: its segment went away."""
    attached: bool = False
    """A reader was attached to a (new) segment."""


class StreamFollower:
    """One StreamReader kept attached to the stream `name` across controller restarts.

    start: where a new reader's cursors begin ("oldest": what the ring still holds).
    accept: asked about each segment before attaching to it; a refused one is closed and
    looked at again after retry_s (the recorder refuses a dead controller's segment). None
    attaches to any segment. `online` is an attached reader whose writer is alive.
    """

    def __init__(
        self,
        name: str,
        *,
        retry_s: float = RETRY_S,
        alive_timeout_s: float = ALIVE_TIMEOUT_S,
        start: Start = "oldest",
        accept: Callable[[StreamReader], bool] | None = None,
    ) -> None:
        self.name = name
        self.retry_s = retry_s
        self.alive_timeout_s = alive_timeout_s
        self.start = start
        self.accept = accept
        self.reader: StreamReader | None = None
        self.attaches = 0
        self.reason = "not attached yet"
        """Why there is no reader, or why it is offline (for people)."""
        self.error: StreamError | None = None
        """What the last failed attach raised (None once attached)."""
        self._next_try = 0.0

    def poll(
        self, now: float, *, last_read: Callable[[StreamReader], None] | None = None
    ) -> FollowStep:
        """Drop a reader whose segment went away (after `last_read` of it), then attach if
        there is no reader and it is time to try. `now`: time.monotonic(), s."""
        detached = False
        reader = self.reader
        if reader is not None and reader.replaced:
            if last_read is not None:
                last_read(reader)  # what the old controller wrote last
            self.detach("the controller stopped or restarted")
            self._next_try = now
            detached = True
        attached = self.reader is None and now >= self._next_try and self._attach(now)
        return FollowStep(detached=detached, attached=attached)

    def _attach(self, now: float) -> bool:
        try:
            reader = StreamReader(self.name, start=self.start)
        except StreamError as exc:
            self.error = exc
            self.reason = str(exc)
            self._next_try = now + self.retry_s
            return False
        if self.accept is not None and not self.accept(reader):
            reader.close()
            self.error = None
            self.reason = "the controller's stream has no live writer"
            self._next_try = now + self.retry_s
            return False
        self.reader = reader
        self.error = None
        self.attaches += 1
        return True

    def detach(self, reason: str) -> bool:
        """Close the reader (a read failed, or the caller is done); whether there was one."""
        reader, self.reader = self.reader, None
        if reader is None:
            return False
        reader.close()
        self.reason = reason
        return True

    @property
    def online(self) -> bool:
        r = self.reader
        if r is None:
            return False
        if r.writer_alive(self.alive_timeout_s):
            return True
        self.reason = f"no heartbeat from the controller for {r.heartbeat_age_s():.1f} s"
        return False

    def close(self) -> None:
        self.detach("closed")
