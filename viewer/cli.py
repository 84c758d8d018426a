"""The `builders` console script: the builder's command line with `serve` composed on top.

The viewer sits above the builder and the evaluations in the package stack (DESIGN.md), so `builders.cli`
cannot register `serve` itself without importing upward. This module takes the builder's typer app, copies it
(the builder's own `app` object is left as it is) and adds `serve` where it has always been listed in
`builders --help`, right after `query`. `pyproject.toml` points the `builders` script at :func:`main`.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from builders import cli as builders_cli
from builders.cli import default_out
from builders.output import console, fail
from viewer import allowed_hosts_for, listen_socket, missing_extra


def serve(
    out: Optional[Path] = typer.Option(None, help="Output root holding the builds [env SLOTMIM_CATALOGS]"),
    host: str = typer.Option("127.0.0.1", help="Address to bind (default: this machine only)"),
    port: int = typer.Option(8765, min=0, max=65535, help="Port (0 picks a free one)"),
    results: Optional[Path] = typer.Option(None, help="A folder of slotmim-eval results to show (JSONs, PNGs)"),
    encoder: Optional[list[str]] = typer.Option(
        None, "--encoder", help="Encoder spec for 'images like this one' (as slotmim-eval takes, e.g. "
                                "timm:vit_small_patch16_224 or slotmim:RUN); repeat for several"),
):
    """A read-only local web app: catalogs and stats, an explorer (facets, charts), an SQL box with thumbnail
    grids, image pages, pairs, similar images."""
    if (msg := missing_extra()) is not None:
        fail(msg)
    out = out or default_out()
    if not out.is_dir():
        fail(f"--out {out}: not a folder; build a catalog first (builders build demo) or pass --out DIR")
    if results is not None and not results.is_dir():
        fail(f"--results {results}: not a folder; pass the folder slotmim-eval wrote results into")
    import uvicorn

    from viewer.app import create_app  # the serve extra (starlette, jinja2), checked by missing_extra()

    for spec in encoder or []:
        if not isinstance(spec, str) or ":" not in spec or spec.startswith(":") or spec.endswith(":"):
            fail(f"--encoder {spec!r}: expected KIND:REST, e.g. timm:vit_small_patch16_224 or slotmim:runs/x "
                 "(slotmim-eval encoders lists the kinds)")
    app_ = create_app(out, results, allowed_hosts=allowed_hosts_for(host, port), encoders=encoder or [],
                      on_warning=lambda m: console.print(f"[yellow]warning:[/] {escape(m)}", highlight=False,
                                                         soft_wrap=True))
    try:
        sock = listen_socket(host, port)
    except OSError as exc:
        fail(f"cannot listen on {host}:{port} ({exc.strerror or exc}); pick another --port")
    bound = sock.getsockname()[1]
    shown = f"[{host}]" if ":" in host else host
    n = len(app_.state.app.store.names)
    console.print(f"serving {n} catalog{'s' if n != 1 else ''} from {escape(str(out))} at http://{shown}:{bound}/ "
                  "(Ctrl-C stops)", highlight=False, soft_wrap=True)
    server = uvicorn.Server(uvicorn.Config(app_, log_level="warning", access_log=False))
    server.run(sockets=[sock])


def compose(base: typer.Typer) -> typer.Typer:
    """A copy of ``base`` (the builder's app) with `serve` registered after `query` (at the end if there is no
    `query`); ``base`` itself is not changed."""
    app = copy.copy(base)
    app.registered_commands = list(base.registered_commands)
    before = [c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands]
    at = before.index("query") + 1 if "query" in before else len(before)
    app.command()(serve)  # appended to the copy's own list, then moved into place
    app.registered_commands.insert(at, app.registered_commands.pop())
    return app


app = compose(builders_cli.app)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
