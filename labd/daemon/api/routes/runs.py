"""The recorded runs: start and stop one, list them, one run, one of its files."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.responses import FileResponse

from labd.daemon.api.routes._common import PortDep, TokenDep, ask
from labd.daemon.channel import ControlPort, RunStart, RunStartRequest, RunStopRequest
from labd.runs import RunNotFound

RUN_PAGE_DEFAULT = 50
RUN_PAGE_MAX = 500

router = APIRouter(tags=["runs"])


@router.post("/api/runs", status_code=201)
async def start_run(body: RunStart, request: Request, link: PortDep, _: TokenDep) -> Any:
    """Start recording (one run at a time)."""
    return await ask(link, RunStartRequest(args=body), request)


@router.post("/api/runs/current/stop")
async def stop_run(request: Request, link: PortDep, _: TokenDep) -> Any:
    """Stop the recording in progress; its figure is drawn in the background."""
    run = await ask(link, RunStopRequest(), request)
    folders = request.app.state.run_folders
    with contextlib.suppress(RunNotFound):  # a deleted run folder has no figures
        request.app.state.figures.submit(await asyncio.to_thread(folders.run_dir, run["id"]))
    return run


@router.get("/api/runs")
async def list_runs(
    request: Request,
    response: Response,
    limit: Annotated[int, Query(ge=1, le=RUN_PAGE_MAX)] = RUN_PAGE_DEFAULT,
    before: Annotated[str | None, Query(max_length=40)] = None,
) -> Any:
    """Recorded runs, newest first, a page at a time (``before``: a run id)."""
    index = request.app.state.index
    runs_dir: Path = request.app.state.run_folders.runs_dir

    def page() -> tuple[list[dict[str, Any]], bool]:
        index.refresh()
        entries, more = index.page(limit, before)
        return _with_figures(runs_dir, entries), more

    try:
        entries, more = await asyncio.to_thread(page)
    except KeyError as exc:
        raise HTTPException(404, detail=f"no run {before!r} to list before") from exc
    response.headers["X-Total-Count"] = str(len(index))
    if more and entries:
        response.headers["Link"] = (f'</api/runs?limit={limit}&before={entries[-1]["id"]}>;'
                                    ' rel="next"')
    return entries


@router.get("/api/runs/{run_id}")
async def get_run(run_id: str, request: Request, link: PortDep) -> Any:
    """One run and its files."""
    try:
        info = await asyncio.to_thread(request.app.state.run_folders.get_run, run_id)
    except (RunNotFound, ValueError) as exc:
        raise HTTPException(404, detail=f"no run {run_id!r}") from exc
    result: dict[str, Any] = info.to_json()
    if run_id == _recording_id(link):
        live = (link.status or {}).get("recording") or {}
        result.update(status="recording", rows_written=live.get("rows_written"),
                      rows_dropped=live.get("rows_dropped"), ended_at=None)
    return result


@router.get("/api/runs/{run_id}/files/{name:path}")
async def get_run_file(run_id: str, name: str, request: Request) -> FileResponse:
    """A file of a run (CSV, JSON, JSONL, PNG)."""
    folders = request.app.state.run_folders

    def find() -> Path | None:
        folder = Path(folders.run_dir(run_id)).resolve()
        try:
            path = (folder / name).resolve()
            return path if folder in path.parents and path.is_file() else None
        except (OSError, ValueError):  # a name the file system refuses: too long, NUL
            return None

    try:
        path = await asyncio.to_thread(find)
    except (RunNotFound, ValueError) as exc:
        raise HTTPException(404, detail=f"no run {run_id!r}") from exc
    if path is None:
        raise HTTPException(404, detail=f"run {run_id!r} has no file {name!r}")
    return FileResponse(path)


def _recording_id(link: ControlPort) -> str | None:
    status = link.status or {}
    recording = status.get("recording")
    return recording.get("id") if isinstance(recording, dict) else None


def _with_figures(runs_dir: Path, entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Index entries with the run's figure among its files once it has been drawn."""
    out = []
    for entry in entries:
        entry = dict(entry)
        files = list(entry.get("files") or [])
        if "figures/panels.png" not in files and (
                runs_dir / entry["id"] / "figures" / "panels.png").is_file():
            files.append("figures/panels.png")
        entry["files"] = sorted(files)
        out.append(entry)
    return out
