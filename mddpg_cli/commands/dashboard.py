"""`mddpg dashboard`: the live, read-only web view of run databases and studies."""

from __future__ import annotations

import ipaddress
import socket
from pathlib import Path
from typing import Annotated

import typer

from mddpg_cli.commands.options import DEFAULT_DB
from mddpg_cli.errors import MddpgError

HELP = (
    "Serve a live web view of run databases and studies: every run, a run's curves "
    "(each agent's, sigma, distance), a group's or study's Figure 4 with its table as it "
    "stands, and the tuning trials. It only reads: the databases are opened read-only."
)


def dashboard(
    db: Annotated[
        list[str] | None,
        typer.Option(
            "--db",
            help="A run database to show: a file path (SQLite) or an SQLAlchemy URL; "
            f"repeatable. Default: {DEFAULT_DB}, unless --study is given.",
        ),
    ] = None,
    study: Annotated[
        list[Path] | None,
        typer.Option(
            "--study",
            help="A study file whose databases, methods, figures and tuning to show "
            "(repeatable), e.g. experiments/paper/paper.toml.",
        ),
    ] = None,
    host: Annotated[
        str,
        typer.Option(
            "--host",
            help="The address to listen on. Only this machine can connect to 127.0.0.1; "
            "any other address lets others read every run shown (there is no login).",
        ),
    ] = "127.0.0.1",
    port: Annotated[
        int,
        typer.Option("--port", min=0, max=65535, help="The port (0: any free one)."),
    ] = 8765,
    refresh: Annotated[
        float,
        typer.Option("--refresh", min=0.2, help="Seconds between an open page's checks for news."),
    ] = 2.0,
) -> None:
    """Serve the dashboard until Ctrl-C."""
    from mddpg_cli import study as study_module
    from mddpg_cli.dashboard.app import create_app, place
    from mddpg_cli.dashboard.views import Database, StudySource, label_of
    from mddpg_cli.store import Store

    loaded = [study_module.load(p) for p in study or []]
    targets = db if db else ([] if loaded else [DEFAULT_DB])
    stores: dict[str, Store] = {}
    for target in targets:  # a database given twice is shown once
        if place(target) not in stores:
            stores[place(target)] = Store(target, create=False, read_only=True)
    dbs = [Database(str(k), label_of(s), s) for k, s in enumerate(stores.values())]
    # A study's databases are shown with their runs too, once they exist (the app finds them).
    studies = [StudySource(str(k), s) for k, s in enumerate(loaded)]
    sock = _listen(host, port)
    if not _loopback(host):
        typer.secho(
            f"warning: listening on {host}: anyone who can reach this machine can read every "
            "run shown (there is no login); use --host 127.0.0.1 to keep it to this machine.",
            err=True,
            fg=typer.colors.YELLOW,
        )
    shown = ", ".join([*(d.label for d in dbs), *(str(p) for p in study or [])])
    bound = sock.getsockname()[1]
    typer.echo(f"dashboard of {shown} at http://{_url_host(host)}:{bound}/ (Ctrl-C stops it)")
    _serve(create_app(dbs, studies, poll_ms=int(refresh * 1000)), sock)


def _listen(host: str, port: int) -> socket.socket:
    """A listening socket on (host, port), or one clear line why not."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror:
        raise MddpgError(
            f"--host {host} is not an address of this machine; try 127.0.0.1."
        ) from None
    family, _, _, _, address = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        if exc.errno == 98:  # EADDRINUSE
            raise MddpgError(
                f"port {port} is in use; pick another with --port N (--port 0: any free one)."
            ) from None
        raise MddpgError(
            f"cannot listen on {host}:{port} ({exc.strerror}); try --host 127.0.0.1."
        ) from None
    sock.listen(64)
    return sock


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def _serve(app: object, sock: socket.socket) -> None:
    import uvicorn

    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on")  # type: ignore[arg-type]
    uvicorn.Server(config).run(sockets=[sock])
