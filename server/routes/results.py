"""A protocol's Results: `phrilab analyze` of its sessions, for the console's Results page.

    GET /api/protocols/{id}/results                    -> ResultsPublic (state, the analysis)
    GET /api/protocols/{id}/results/figures/NAME.png   -> image/png
    GET /api/protocols/{id}/results/figures/NAME.svg   -> image/svg+xml
    GET /api/protocols/{id}/results/report             -> report.html as a download (text/html)

The first starts the analysis when the data changed since the last one (server.results); it
answers at once, with the previous analysis marked `stale` while the new one computes. The
figures and the report are those of the newest analysis (409 before there is one).

    curl -H "Authorization: Bearer $TOKEN" -OJ http://127.0.0.1:8000/api/protocols/3/results/report
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter
from fastapi.responses import HTMLResponse, Response

from server.deps import ResultsDep
from server.errors import NotFound
from server.results import report_filename
from server.schemas import Message, ResultsPublic

router = APIRouter(prefix="/protocols/{protocol_id}/results", tags=["results"])

MEDIA_TYPES = {"png": "image/png", "svg": "image/svg+xml"}
NOT_YET: dict[int | str, dict[str, Any]] = {
    409: {"model": Message, "description": "not computed yet"}
}
PRIVATE = {"Cache-Control": "private, no-cache"}


@router.get("", response_model=ResultsPublic, responses={404: {"model": Message}})
def read_results(protocol_id: int, results: ResultsDep) -> ResultsPublic:
    return results.status(protocol_id)


@router.get(
    "/figures/{name}.{fmt}",
    response_class=Response,
    responses={200: {"content": {t: {} for t in MEDIA_TYPES.values()}}, 404: {}, **NOT_YET},
)
def read_figure(
    protocol_id: int, name: str, fmt: Literal["png", "svg"], results: ResultsDep
) -> Response:
    analysis, _, _ = results.computed(protocol_id)
    figure = analysis.figures.get(name)
    if figure is None:
        have = ", ".join(analysis.figures) or "none"
        raise NotFound(f"the results of protocol {protocol_id} have no figure {name!r} ({have})")
    data = figure.png if fmt == "png" else figure.svg
    return Response(data, media_type=MEDIA_TYPES[fmt], headers=PRIVATE)


@router.get(
    "/report",
    response_class=HTMLResponse,
    responses={200: {"content": {"text/html": {}}}, **NOT_YET},
)
def download_report(protocol_id: int, results: ResultsDep) -> HTMLResponse:
    from analysis.report import report_html

    analysis, computed_at, name = results.computed(protocol_id)
    filename = report_filename(name, protocol_id, computed_at)
    return HTMLResponse(
        report_html(analysis),
        headers={**PRIVATE, "Content-Disposition": f'attachment; filename="{filename}"'},
    )
