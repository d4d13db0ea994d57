"""The operator's actions as events: each state change adds one in its own transaction, so
the events table tells who did what when (`kind = operator`)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from server.models import Event, EventKind

TEXT_MAX = 500
"""Longest event text stored, characters."""


def operator_event(
    s: Session,
    text: str,
    *,
    session_id: int | None = None,
    trial_id: int | None = None,
    details: dict[str, Any] | None = None,
) -> None:
    """Add an `operator` event to the transaction `s`."""
    s.add(
        Event(
            session_id=session_id,
            trial_id=trial_id,
            kind=EventKind.OPERATOR,
            text=text[:TEXT_MAX],
            details=details,
        )
    )
