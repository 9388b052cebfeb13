"""The dashboard's web app (Starlette): HTML pages whose script polls JSON data.

Every page is a template (Jinja, autoescaped) and a script (static/dashboard.js) that
fetches `/api/...` every couple of seconds with the version it has; an unchanged page
answers `{"unchanged": true}` from one query of the runs table, so an open browser costs
a training machine almost nothing. The client sends no SQL: only run ids, group names
and a clock, each checked here. Anything unknown is a 404 with a message.
"""

from __future__ import annotations

import contextlib
import io
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.templating import Jinja2Templates

from mddpg_cli.dashboard import views
from mddpg_cli.dashboard.views import Cache, Database, NotFound, StudySource
from mddpg_cli.errors import MddpgError

POLL_MS = 2000  # how often an open page asks for news
HERE = resources.files("mddpg_cli.dashboard")
log = logging.getLogger("mddpg.dashboard")


def plotly_js() -> Path:
    """Plotly's JavaScript as the plotly package ships it (no CDN)."""
    import plotly

    path = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
    if not path.exists():
        raise MddpgError(
            f"the plotly package has no {path.name}; reinstall it (pip install plotly)."
        )
    return path


class Dashboard:
    """The databases and studies shown, and what has been computed from them."""

    def __init__(self, dbs: list[Database], studies: list[StudySource], poll_ms: int) -> None:
        self.dbs = {db.key: db for db in dbs}
        self.studies = {s.key: s for s in studies}
        self.poll_ms = poll_ms
        self.cache = Cache()
        self.frames: dict[tuple[str, int, str], bytes] = {}

    def db(self, key: str) -> Database:
        if key not in self.dbs:
            raise NotFound(f"no database {key!r} here; the runs page lists the databases.")
        return self.dbs[key]

    def study(self, key: str) -> StudySource:
        if key not in self.studies:
            raise NotFound(f"no study {key!r} here; the runs page lists the studies.")
        return self.studies[key]

    def runs_version(self) -> str:
        parts = [views.fingerprint(db.store) for db in self.dbs.values()]
        return views.hash_of(parts)

    def warm(self) -> None:
        """Compute each study's and group's page once, so that the first visit is quick."""
        for src in self.studies.values():
            for clock in src.study.clocks:
                views.study_page(src, clock, self.cache)
        for db in self.dbs.values():
            for group in sorted({r.group_name for r in db.store.runs() if r.group_name}):
                views.group_page(db, group, "env_steps", self.cache)


def _clock(request: Request) -> str:
    clock = request.query_params.get("x", "env_steps")
    if clock not in views.PAGE_CLOCKS:
        raise HTTPException(400, f"x must be one of {', '.join(views.PAGE_CLOCKS)}, not {clock!r}.")
    return clock


def _run_id(request: Request) -> int:
    return int(request.path_params["run_id"])  # the route takes digits only


def _group_name(request: Request) -> str:
    name = request.query_params.get("name")
    if not name:
        raise HTTPException(400, "give the group as ?name=GROUP; the runs page links each group.")
    return name


def create_app(
    dbs: list[Database], studies: list[StudySource], *, poll_ms: int = POLL_MS, warm: bool = True
) -> Starlette:
    """The app over read-only `dbs` and `studies`; `warm` computes the pages at start (in
    the background)."""
    board = Dashboard(dbs, studies, poll_ms)
    templates = Jinja2Templates(directory=str(HERE / "templates"))

    def page(
        template: str, check: Callable[[Request], Any] | None = None
    ) -> Callable[[Request], Awaitable[Response]]:
        async def render(request: Request) -> Response:
            if check is not None:
                await run_in_threadpool(check, request)
            context = {
                "params": {**request.path_params, **request.query_params},
                "poll_ms": board.poll_ms,
            }
            return templates.TemplateResponse(request, template, context)

        return render

    def api(
        compute: Callable[[Request], tuple[str, Callable[[], Any]]],
    ) -> Callable[[Request], Awaitable[Response]]:
        def work(request: Request) -> dict[str, Any]:
            version, data = compute(request)
            if request.query_params.get("since") == version:
                return {"version": version, "unchanged": True}
            return views.clean({"version": version, **data()})

        async def answer(request: Request) -> Response:
            return JSONResponse(await run_in_threadpool(work, request))

        return answer

    def runs(request: Request) -> tuple[str, Callable[[], Any]]:
        version = board.runs_version()
        return version, lambda: views.runs_page(
            list(board.dbs.values()), list(board.studies.values())
        )

    def run(request: Request) -> tuple[str, Callable[[], Any]]:
        db, run_id = board.db(request.path_params["key"]), _run_id(request)
        views.find_run(db, run_id)
        version = views.fingerprint(db.store, run_id=run_id)
        return version, lambda: views.run_page(db, run_id)

    def group(request: Request) -> tuple[str, Callable[[], Any]]:
        db, name, clock = (
            board.db(request.path_params["key"]),
            _group_name(request),
            _clock(request),
        )
        views.group_runs(db, name)
        version = views.group_version(db.store, name)
        return version, lambda: views.group_page(db, name, clock, board.cache)

    def study(request: Request) -> tuple[str, Callable[[], Any]]:
        src, clock = board.study(request.path_params["key"]), _clock(request)
        if clock not in (*src.study.clocks, "wall"):
            clocks = ", ".join((*src.study.clocks, "wall"))
            raise HTTPException(400, f"study {src.study.name} is shown on {clocks}, not {clock}.")
        version = views.study_version(src)
        return version, lambda: views.study_page(src, clock, board.cache)

    def tuning(request: Request) -> tuple[str, Callable[[], Any]]:
        src = board.study(request.path_params["key"])
        data = views.tuning_page(src)
        return views.hash_of(data), lambda: data

    def check_run(request: Request) -> None:
        views.find_run(board.db(request.path_params["key"]), _run_id(request))

    def check_group(request: Request) -> None:
        views.group_runs(board.db(request.path_params["key"]), _group_name(request))

    def check_study(request: Request) -> None:
        board.study(request.path_params["key"])

    async def frames(request: Request) -> Response:
        db, run_id = board.db(request.path_params["key"]), _run_id(request)
        png = await run_in_threadpool(_frames_png, board, db, run_id)
        return Response(png, media_type="image/png")

    async def plotly(request: Request) -> Response:
        return FileResponse(plotly_js(), media_type="text/javascript")

    routes = [
        Route("/", page("runs.html")),
        Route("/db/{key}/run/{run_id:int}", page("run.html", check_run)),
        Route("/db/{key}/group", page("figure.html", check_group)),
        Route("/study/{key}", page("figure.html", check_study)),
        Route("/study/{key}/tuning", page("tuning.html", check_study)),
        Route("/db/{key}/run/{run_id:int}/frames.png", frames),
        Route("/api/runs", api(runs)),
        Route("/api/db/{key}/run/{run_id:int}", api(run)),
        Route("/api/db/{key}/group", api(group)),
        Route("/api/study/{key}", api(study)),
        Route("/api/study/{key}/tuning", api(tuning)),
        Route("/static/plotly.min.js", plotly),
        Route("/favicon.ico", lambda _request: Response(status_code=204)),
        Mount("/static", StaticFiles(directory=str(HERE / "static")), name="static"),
    ]
    handlers = {
        NotFound: _not_found,
        HTTPException: _http_error,
        MddpgError: _user_error,
        Exception: _server_error,
    }

    @contextlib.asynccontextmanager
    async def lifespan(_app: Starlette) -> AsyncIterator[None]:
        if warm:
            _warm_in_background(board)
        yield

    app = Starlette(routes=routes, exception_handlers=handlers, lifespan=lifespan)  # type: ignore[arg-type]
    app.state.board = board
    return app


def _warm_in_background(board: Dashboard) -> None:
    import threading

    def warm() -> None:
        try:
            board.warm()
        except Exception as exc:  # a page that cannot be computed says so when visited
            log.warning("could not compute a page ahead: %s", exc)

    threading.Thread(target=warm, name="dashboard-warm", daemon=True).start()


def _frames_png(board: Dashboard, db: Database, run_id: int) -> bytes:
    """Stills of the run's final policy playing one episode (reset seed 0), rendered once."""
    from mddpg_cli import figures, playback

    key = (db.key, run_id, "final")
    if key not in board.frames:
        run = views.find_run(db, run_id)
        if not db.store.has_policy(run_id, "final"):
            raise NotFound(
                f"run {run_id} has no stored final policy yet (it stores one at its end)."
            )
        policy = db.store.policy(run_id, "final")
        length = playback.replay(policy, run.env_id, episodes=1, seed=0).lengths[0]
        played = playback.replay(
            policy, run.env_id, episodes=1, seed=0,
            stills=playback.still_steps(length, figures.FRAMES),
        )  # fmt: skip
        title = f"run {run_id}: {run.algo} on {run.env_id}, seed {run.seed}, final policy"
        fig = playback.strip_figure([(f"return {played.returns[0]:,.0f}", played.stills)], title)
        out = io.BytesIO()
        fig.savefig(out, format="png", dpi=90)
        board.frames[key] = out.getvalue()
    return board.frames[key]


def _message(request: Request, status: int, text: str) -> Response:
    if request.url.path.startswith("/api/") or "text/html" not in request.headers.get("accept", ""):
        return JSONResponse({"error": text}, status_code=status)
    from html import escape

    body = (
        "<!doctype html><title>mddpg dashboard</title>"
        f"<p>{escape(text)}</p><p><a href='/'>the runs page</a></p>"
    )
    return Response(body, status_code=status, media_type="text/html")


async def _not_found(request: Request, exc: Exception) -> Response:
    return _message(request, 404, str(exc))


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, HTTPException)
    text = (
        exc.detail if exc.status_code != 404 else f"no page {request.url.path}; the runs page is /."
    )
    return _message(request, exc.status_code, str(text))


async def _user_error(request: Request, exc: Exception) -> Response:
    return _message(request, 400, str(exc))


async def _server_error(request: Request, exc: Exception) -> Response:
    log.error("%s %s failed: %s: %s", request.method, request.url.path, type(exc).__name__, exc)
    return _message(request, 500, f"{type(exc).__name__}: {exc}")
