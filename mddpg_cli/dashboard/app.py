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
import threading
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
        self.places = {place(db.store.target): db for db in dbs}  # file path or URL -> db
        self.studies = {s.key: s for s in studies}
        self.poll_ms = poll_ms
        self.cache = Cache()
        self.strips: dict[tuple[str, int, str], bytes] = {}  # frames.png, by run
        self.finding = threading.Lock()
        self.find_study_databases()

    def find_study_databases(self) -> None:
        """Show each study's run databases that exist, among the databases (a database
        given by --db too is one database): those that the study's first `study run`
        creates after the dashboard started appear at the next load of a page."""
        with self.finding:
            for src in self.studies.values():
                for env in src.study.envs:
                    path = src.study.db_path(env)
                    if "://" not in path and not Path(path).exists():
                        continue
                    where = place(path)
                    if where in self.places:
                        src.stores.setdefault(path, self.places[where].store)
                        continue
                    store = src.store(path)
                    db = Database(str(len(self.dbs)), views.label_of(store), store)
                    self.dbs[db.key] = self.places[where] = db

    def db(self, key: str) -> Database:
        if key not in self.dbs:
            self.find_study_databases()
        if key not in self.dbs:
            raise NotFound(f"no database {key!r} here; the runs page lists the databases.")
        return self.dbs[key]

    def study(self, key: str) -> StudySource:
        if key not in self.studies:
            raise NotFound(f"no study {key!r} here; the runs page lists the studies.")
        return self.studies[key]

    def runs_version(self) -> str:
        self.find_study_databases()
        parts = [views.fingerprint(db.store) for db in list(self.dbs.values())]
        return views.hash_of(parts)

    def close(self) -> None:
        """Close every database, and let SQLite remove the `-wal` and `-shm` files that
        the read-only connections left beside an SQLite file (where nothing else has it
        open), so the folder is as the dashboard found it."""
        from mddpg_cli.database import remove_wal_companions, sqlite_file

        stores = [db.store for db in self.dbs.values()]
        stores += [s for src in self.studies.values() for s in src.stores.values()]
        for store in {id(s): s for s in stores}.values():
            store.engine.dispose()
            file = sqlite_file(store.url)
            if file is not None:
                remove_wal_companions(file)

    def warm(self) -> None:
        """Compute each study's and group's page once, so that the first visit is quick."""
        for src in self.studies.values():
            for clock in src.study.clocks:
                views.study_page(src, clock, self.cache)
        for db in self.dbs.values():
            for group in sorted({r.group_name for r in db.store.runs() if r.group_name}):
                views.group_page(db, group, "env_steps", self.cache)


def place(target: str) -> str:
    """Where a database is: its file's absolute path, or its URL."""
    return target if "://" in target else str(Path(target).resolve())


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


Data = tuple[str, Callable[[], Any]]  # a page's version, and how to compute its data


class Pages(Dashboard):
    """The dashboard's answers: each page's check (a 404 before the page renders) and its
    data, as (version, compute) so that an unchanged page is not computed."""

    def runs(self, request: Request) -> Data:
        version = self.runs_version()  # first: it shows a study database that appeared
        dbs, studies = list(self.dbs.values()), list(self.studies.values())
        return version, lambda: views.runs_page(dbs, studies)

    def run(self, request: Request) -> Data:
        db, run_id = self.check_run(request)
        version = views.fingerprint(db.store, run_id=run_id)
        return version, lambda: views.run_page(db, run_id)

    def group(self, request: Request) -> Data:
        clock = _clock(request)  # a bad request is one whatever the group
        db, name = self.check_group(request)
        version = views.group_version(db.store, name)
        return version, lambda: views.group_page(db, name, clock, self.cache)

    def study_data(self, request: Request) -> Data:
        src, clock = self.check_study(request), _clock(request)
        if clock not in (*src.study.clocks, "wall"):
            clocks = ", ".join((*src.study.clocks, "wall"))
            raise HTTPException(400, f"study {src.study.name} is shown on {clocks}, not {clock}.")
        return views.study_version(src), lambda: views.study_page(src, clock, self.cache)

    def tuning(self, request: Request) -> Data:
        data = views.tuning_page(self.check_study(request))
        return views.hash_of(data), lambda: data

    def check_run(self, request: Request) -> tuple[Database, int]:
        db, run_id = self.db(request.path_params["key"]), _run_id(request)
        views.find_run(db, run_id)
        return db, run_id

    def check_group(self, request: Request) -> tuple[Database, str]:
        db, name = self.db(request.path_params["key"]), _group_name(request)
        views.group_runs(db, name)
        return db, name

    def check_study(self, request: Request) -> StudySource:
        return self.study(request.path_params["key"])

    async def frames(self, request: Request) -> Response:
        db, run_id = self.check_run(request)
        png = await run_in_threadpool(_frames_png, self, db, run_id)
        return Response(png, media_type="image/png")


def _page(
    board: Pages, template: str, check: Callable[[Request], Any] | None = None
) -> Callable[[Request], Awaitable[Response]]:
    """A page: its template, rendered once `check` (if any) found what it shows."""
    templates = Jinja2Templates(directory=str(HERE / "templates"))

    async def render(request: Request) -> Response:
        if check is not None:
            await run_in_threadpool(check, request)
        context = {
            "params": {**request.path_params, **request.query_params},
            "poll_ms": board.poll_ms,
        }
        return templates.TemplateResponse(request, template, context)

    return render


def _api(compute: Callable[[Request], Data]) -> Callable[[Request], Awaitable[Response]]:
    """A page's data as JSON; `{"unchanged": true}` when the page has this version."""

    def work(request: Request) -> dict[str, Any]:
        version, data = compute(request)
        if request.query_params.get("since") == version:
            return {"version": version, "unchanged": True}
        return views.clean({"version": version, **data()})

    async def answer(request: Request) -> Response:
        return JSONResponse(await run_in_threadpool(work, request))

    return answer


async def _plotly(request: Request) -> Response:
    return FileResponse(plotly_js(), media_type="text/javascript")


async def _no_icon(request: Request) -> Response:
    return Response(status_code=204)


def create_app(
    dbs: list[Database], studies: list[StudySource], *, poll_ms: int = POLL_MS, warm: bool = True
) -> Starlette:
    """The app over read-only `dbs` and `studies`; `warm` computes the pages at start (in
    the background)."""
    board = Pages(dbs, studies, poll_ms)
    routes = [
        Route("/", _page(board, "runs.html")),
        Route("/db/{key}/run/{run_id:int}", _page(board, "run.html", board.check_run)),
        Route("/db/{key}/group", _page(board, "figure.html", board.check_group)),
        Route("/study/{key}", _page(board, "figure.html", board.check_study)),
        Route("/study/{key}/tuning", _page(board, "tuning.html", board.check_study)),
        Route("/db/{key}/run/{run_id:int}/frames.png", board.frames),
        Route("/api/runs", _api(board.runs)),
        Route("/api/db/{key}/run/{run_id:int}", _api(board.run)),
        Route("/api/db/{key}/group", _api(board.group)),
        Route("/api/study/{key}", _api(board.study_data)),
        Route("/api/study/{key}/tuning", _api(board.tuning)),
        Route("/static/plotly.min.js", _plotly),
        Route("/favicon.ico", _no_icon),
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
        board.close()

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
    if key not in board.strips:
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
        board.strips[key] = out.getvalue()
    return board.strips[key]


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
