"""The pages: / (the operator console) and /prompt (the participant's prompt page), from the
app's ui directory (`app.state.ui_dir`; /ui/* serves its files)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, HTMLResponse, Response

router = APIRouter(include_in_schema=False)

NO_CACHE = {"Cache-Control": "no-cache"}
NO_CONSOLE = """<!doctype html><meta charset="utf-8"><title>phrilab</title>
<body style="font:18px system-ui;margin:3em;max-width:40em">
<h1>phrilab station</h1>
<p>The operator console's files (<code>ui/index.html</code>) are missing from this
installation: reinstall phrilab from its repository.</p>
<p><a href="/docs">API docs</a> (send <code>Authorization: Bearer TOKEN</code>) ·
<a href="/prompt">participant prompt</a></p></body>"""


def _ui_dir(request: Request) -> Path:
    return Path(request.app.state.ui_dir)


@router.get("/")
def console(request: Request) -> Response:
    index = _ui_dir(request) / "index.html"
    if index.is_file():
        return FileResponse(index, headers=NO_CACHE)
    return HTMLResponse(NO_CONSOLE, headers=NO_CACHE)


@router.get("/prompt")
def prompt_page(request: Request) -> Response:
    page = _ui_dir(request) / "prompt.html"
    if not page.is_file():
        return HTMLResponse("<h1>prompt page missing (ui/prompt.html)</h1>", status_code=500)
    return FileResponse(page, headers=NO_CACHE)
