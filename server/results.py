"""A protocol's Results (the console's Results page): `phrilab analyze` on the station's own
database, computed in a background thread and kept until the data change.

    results = StudyResults(station.sessions, busy=lambda: trial_running())
    results.status(3)          # ResultsPublic; starts the analysis when the data changed
    results.computed(3)        # the newest StudyAnalysis (figures, report_html)

The analysis is `analysis.analyze.analyze_source` on `DatabaseSource.from_session`, the same
function and source as `phrilab analyze DB --protocol ID`; nothing is aggregated here. It is
cached per protocol under a fingerprint of what it reads (`data_revision`: the protocol's
sessions, trials and labels), which a cheap query recomputes on every status request; when
the fingerprint changes (a trial finished, a label saved, a trial marked invalid, a session
completed), the next status request starts a new analysis and the old one is shown,
marked stale, until it is done.

The analysis costs seconds of CPU and holds the GIL for much of it, so it runs in one thread
at a time, at the lowest CPU priority, and never while a trial runs on the station: it waits
for `busy()` to be false, and a trial armed meanwhile interrupts it (between trials of the
analysis; it starts again when the trial ends).
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Final

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.errors import InputError
from server.errors import Conflict, NotFound
from server.models import Label, Participant, Protocol, StudySession, Trial
from server.priority import background_cpu
from server.schemas import (
    AnalysisPublic,
    AnovaPublic,
    ComputingPublic,
    ConditionSummaryPublic,
    ExcludedPublic,
    FigurePublic,
    MetricPublic,
    PairwisePublic,
    ResultsPublic,
    ResultsState,
    SessionProgressPublic,
)

if TYPE_CHECKING:
    from analysis.analyze import StudyAnalysis

log = logging.getLogger("phrilab.server")

MAX_PROTOCOLS: Final = 8
"""Analyses kept in memory (a few MB each, their figures): the most recently asked for."""
WAIT_TRIAL: Final = "a trial is running on the station: the analysis starts when it ends"


def data_revision(db: Session, protocol_id: int) -> tuple[str, int]:
    """(fingerprint, number of sessions) of what the analysis of a protocol reads: its
    name, its sessions (status, order, participant), their trials (status, validity, samples
    once finished, notes, model) and the trials' labels. A trial being recorded changes it
    only when its status does (its samples grow until then)."""
    protocol = db.get(Protocol, protocol_id)
    sessions = db.execute(
        select(
            StudySession.id,
            StudySession.status,
            StudySession.condition_order,
            StudySession.software_version_id,
            Participant.code,
        )
        .join(Participant)
        .where(StudySession.protocol_id == protocol_id)
        .order_by(StudySession.id)
    ).all()
    trials = db.execute(
        select(
            Trial.id,
            Trial.session_id,
            Trial.slot,
            Trial.attempt,
            Trial.status,
            Trial.invalid,
            Trial.invalid_reason,
            Trial.n_samples,
            Trial.n_gaps,
            Trial.model_sha256,
            Trial.notes,
        )
        .join(StudySession)
        .where(StudySession.protocol_id == protocol_id)
        .order_by(Trial.id)
    ).all()
    labels = db.execute(
        select(
            Label.id, Label.trial_id, Label.subtask, Label.source, Label.onset_seq, Label.onset_t_s
        )  # fmt: skip
        .join(Trial)
        .join(StudySession)
        .where(StudySession.protocol_id == protocol_id)
        .order_by(Label.id)
    ).all()
    rows: list[Any] = [protocol.name if protocol is not None else None]
    rows += [list(s) for s in sessions]
    for t in trials:
        row = list(t)
        if not t.status.finished:
            row[7] = None  # n_samples: still growing
        rows.append(row)
    rows += [list(label) for label in labels]
    text = json.dumps(rows, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16], len(sessions)


def report_filename(protocol_name: str, protocol_id: int, computed_at: datetime) -> str:
    """phrilab-results-NAME-20250101T120000Z.html (NAME in letters, digits, `.`, `_`, `-`)."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", protocol_name).strip("-.") or f"protocol-{protocol_id}"
    return f"phrilab-results-{slug}-{computed_at.strftime('%Y%m%dT%H%M%SZ')}.html"


def analysis_public(a: StudyAnalysis, protocol_id: int) -> AnalysisPublic:
    """The API's view of a StudyAnalysis (its numbers as they are; figures by URL)."""
    from analysis.analyze import PAPER_METRICS, SIGNIFICANCE_P
    from analysis.metrics import METRIC_KEYS, METRIC_MEANINGS, METRIC_UNITS
    from analysis.report import display_scale

    paper = dict(PAPER_METRICS)
    keys = [k for k, _ in PAPER_METRICS] + [k for k in METRIC_KEYS if k not in paper]
    metrics = []
    for key in keys:
        scale, unit = display_scale(key)
        metrics.append(
            MetricPublic(
                key=key,
                label=paper.get(key, key),
                unit=METRIC_UNITS.get(key, ""),
                display_unit=unit,
                display_scale=scale,
                meaning=METRIC_MEANINGS.get(key, ""),
                paper=key in paper,
            )
        )
    base = f"/api/protocols/{protocol_id}/results/figures"
    return AnalysisPublic(
        created_utc=a.created_utc,
        software_version=a.software_version,
        data_software_versions=list(a.context.software_versions),
        order_policy=a.context.order_policy,
        seed=a.context.seed,
        conditions=list(a.conditions),
        reference=a.reference,
        significance_p=SIGNIFICANCE_P,
        metrics=metrics,
        n_attempts=len(a.rows),
        n_valid=sum(bool(r["valid"]) for r in a.rows),
        sessions=[SessionProgressPublic.model_validate(p) for p in a.progress],
        n_sessions_completed=sum(p.get("status") == "completed" for p in a.progress),
        order_balance=a.order_balance,
        condition_summary=[ConditionSummaryPublic.model_validate(r) for r in a.condition_summary],
        anova=[AnovaPublic.model_validate(r) for r in a.anova],
        pairwise=[
            PairwisePublic.model_validate({**r, "significant": bool(r["significant"])})
            for r in a.pairwise
        ],
        anova_participants=list(a.anova_participants),
        dropped=a.dropped,
        notes=list(a.notes),
        excluded=[ExcludedPublic.model_validate(e) for e in a.excluded],
        figures=[
            FigurePublic(
                name=f.name,
                title=f.title,
                caption=f.caption,
                png_url=f"{base}/{f.name}.png",
                svg_url=f"{base}/{f.name}.svg",
            )
            for f in a.figures.values()
        ],
        document=a.document,
    )


class _Interrupted(Exception):
    """A trial was armed (or the server stops) while the analysis ran."""


@dataclass
class _Run:
    revision: str
    started_at: datetime = field(default_factory=lambda: datetime.now(UTC))
    done: int = 0
    total: int = 0


@dataclass
class _Entry:
    protocol_id: int
    name: str = ""
    revision: str = ""
    analysis: StudyAnalysis | None = None
    public: AnalysisPublic | None = None
    analysis_revision: str | None = None
    computed_at: datetime | None = None
    compute_s: float | None = None
    run: _Run | None = None
    error: str | None = None
    error_revision: str | None = None
    waiting: str | None = None


class StudyResults:
    """The Results of every protocol asked for: status, the cached analysis, its updates."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        busy: Callable[[], bool] = lambda: False,
        max_protocols: int = MAX_PROTOCOLS,
    ) -> None:
        self.sessions = sessions
        self.busy = busy
        """True while the analysis must not run (a trial runs on the station)."""
        self.max_protocols = max_protocols
        self._lock = threading.Lock()
        self._entries: OrderedDict[int, _Entry] = OrderedDict()
        self._computing: int | None = None  # the protocol whose analysis runs now
        self._closed = False

    def status(self, protocol_id: int) -> ResultsPublic:
        """The protocol's Results now; starts an analysis when the data changed (and none
        runs, and no trial does). NotFound for an unknown protocol."""
        with self.sessions() as db:
            protocol = db.get(Protocol, protocol_id)
            if protocol is None:
                raise NotFound(f"no protocol with id {protocol_id}")
            revision, n_sessions = data_revision(db, protocol_id)
        with self._lock:
            entry = self._entry(protocol_id)
            entry.name, entry.revision = protocol.name, revision
            if n_sessions:
                self._maybe_start(entry)
            return self._public(entry, n_sessions)

    def computed(self, protocol_id: int) -> tuple[StudyAnalysis, datetime, str]:
        """(analysis, when it was computed, protocol name) of the newest analysis of the
        protocol, possibly of older data; Conflict when there is none yet."""
        with self._lock:
            entry = self._entries.get(protocol_id)
            if entry is None or entry.analysis is None or entry.computed_at is None:
                raise Conflict(
                    f"the results of protocol {protocol_id} are not computed yet: open its "
                    f"Results page (GET /api/protocols/{protocol_id}/results) and wait for them"
                )
            return entry.analysis, entry.computed_at, entry.name

    def close(self) -> None:
        """No new analysis; one running stops at its next trial."""
        self._closed = True

    # ------------------------------------------------------------------ internals

    def _entry(self, protocol_id: int) -> _Entry:
        entry = self._entries.get(protocol_id)
        if entry is None:
            entry = self._entries[protocol_id] = _Entry(protocol_id)
        self._entries.move_to_end(protocol_id)
        for old in list(self._entries.values())[: -self.max_protocols]:
            if old.run is None:
                del self._entries[old.protocol_id]
        return entry

    def _maybe_start(self, entry: _Entry) -> None:
        entry.waiting = None
        done = (entry.analysis_revision, entry.error_revision)
        if entry.run is not None or entry.revision in done:
            return
        if self._closed:
            entry.waiting = "the server is stopping"
        elif self.busy():
            entry.waiting = WAIT_TRIAL
        elif self._computing is not None:
            entry.waiting = f"the results of protocol {self._computing} are computing first"
        else:
            entry.run = _Run(entry.revision)
            self._computing = entry.protocol_id
            threading.Thread(
                target=self._compute,
                args=(entry, entry.run),
                name=f"results-{entry.protocol_id}",
                daemon=True,  # the server's exit never waits for an analysis
            ).start()

    def _compute(self, entry: _Entry, run: _Run) -> None:
        from analysis.analyze import analyze_source
        from analysis.studysource import DatabaseSource

        background_cpu()
        start = time.monotonic()
        revision = run.revision
        analysis: StudyAnalysis | None = None
        public: AnalysisPublic | None = None
        error: str | None = None
        try:
            with self.sessions() as db:
                # Read before the data: a change while it runs is seen by the next status.
                revision, _ = data_revision(db, entry.protocol_id)
                run.revision = revision
                source = DatabaseSource.from_session(db, protocol=entry.protocol_id)
                run.total = source.n_trials
                analysis = analyze_source(
                    source, figures=True, progress=lambda i, n: self._progress(run, i, n)
                )
            public = analysis_public(analysis, entry.protocol_id)
        except _Interrupted:
            with self._lock:
                entry.run, self._computing = None, None
                entry.waiting = WAIT_TRIAL
            return
        except InputError as exc:
            error = str(exc)
        except Exception as exc:  # the page must say so, and the server go on
            log.exception("the analysis of protocol %s failed", entry.protocol_id)
            error = f"the analysis failed ({type(exc).__name__}: {exc}); see the server log"
        with self._lock:
            entry.run, self._computing = None, None
            if error is not None or analysis is None:
                entry.error, entry.error_revision = error, revision
                return
            entry.analysis, entry.public, entry.analysis_revision = analysis, public, revision
            entry.computed_at = datetime.now(UTC)
            entry.compute_s = time.monotonic() - start
            entry.error = entry.error_revision = None

    def _progress(self, run: _Run, done: int, total: int) -> None:
        run.done, run.total = done, total
        if self._closed or self.busy():
            raise _Interrupted

    def _public(self, entry: _Entry, n_sessions: int) -> ResultsPublic:
        run = entry.run
        if n_sessions == 0:
            state, detail = ResultsState.EMPTY, "no session of this protocol yet"
        elif run is not None:
            state = ResultsState.COMPUTING
            if not run.total:
                detail = "computing: reading the trials"
            elif run.done >= run.total:
                detail = f"computing: {run.total} trials evaluated, drawing the figures"
            else:
                detail = f"computing: {run.done} of {run.total} trials evaluated"
        elif entry.analysis_revision == entry.revision:
            state, detail = ResultsState.READY, "up to date"
        elif entry.error_revision == entry.revision:
            state, detail = ResultsState.FAILED, entry.error or "the analysis failed"
        else:
            state, detail = ResultsState.WAITING, entry.waiting or "the data changed"
        shown = entry.public if n_sessions else None
        return ResultsPublic(
            protocol_id=entry.protocol_id,
            protocol_name=entry.name,
            state=state,
            detail=detail,
            revision=entry.revision,
            computed_revision=entry.analysis_revision if shown else None,
            stale=shown is not None and entry.analysis_revision != entry.revision,
            computed_at=entry.computed_at if shown else None,
            compute_s=entry.compute_s if shown else None,
            computing=(
                ComputingPublic(started_at=run.started_at, done=run.done, total=run.total)
                if run is not None
                else None
            ),
            error=entry.error if state is ResultsState.FAILED else None,
            analysis=shown,
        )
