"""The operator's commands to the controller outside a trial (estop, reset, tare), each
logged as an `operator` event of the station's active session, and the controller's exits
logged as faults."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from server.journal import TEXT_MAX, operator_event
from server.messages import ControllerExited, ServerMessage
from server.models import Event, EventKind
from server.supervisor import ControllerLink, ControllerRefused, ControllerUnavailable


class ControllerCommands:
    """active_session: the station's running or paused session (its events get them)."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        link: ControllerLink,
        *,
        active_session: Callable[[], int | None],
        notify: Callable[[ServerMessage], None] = lambda message: None,
    ) -> None:
        self.sessions = sessions
        self.link = link
        self.active_session = active_session
        self.notify = notify

    def run(self, command: str, **fields: Any) -> dict[str, Any]:
        """Send the command; its outcome is logged whether it worked or not. Raises
        ControllerUnavailable or ControllerRefused."""
        outcome = "failed"
        try:
            result = self.link.request(command, **fields)
            outcome = "ok"
        except (ControllerUnavailable, ControllerRefused) as exc:
            outcome = str(exc)
            raise
        finally:
            with self.sessions.begin() as s:
                operator_event(
                    s,
                    command,
                    session_id=self.active_session(),
                    details={**fields, "outcome": outcome},
                )
        return result

    def controller_exited(self, reason: str) -> None:
        """The supervised process exited: a fault event, and the console is told."""
        with self.sessions.begin() as s:
            s.add(
                Event(
                    session_id=self.active_session(), kind=EventKind.FAULT, text=reason[:TEXT_MAX]
                )
            )
        self.notify(ControllerExited(reason=reason))
