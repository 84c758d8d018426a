"""`builders serve`: a small read-only local web app over the catalogs (needs the `serve` extra).

Pages: the catalogs with their `builders stats` (Table 1 columns, per-source counts, rejects by reason,
duplicates and evaluation overlap), an SQL box on the same sandboxed DuckDB connection as `builders query`
(results as a table, and as a paged thumbnail grid when they carry an `id`), an image page (the image, its
row, its provenance and, for video frames, the video's other kept frames on a time line), duplicate and
leakage pairs side by side, and evaluation results when `--results DIR` is given.

Thumbnails are made on request from the stored JPEG bytes (one `pread` at the row's offset in its shard,
libjpeg DCT-scaled decode, 160 px) and kept in a bounded LRU cache. Modules: `store` (catalogs, rows,
bytes, thumbnails), `app` (routes and pages), `results` (the results page), `explore`, `labels`, `similar`,
`templates/`, `static/`, and `cli` (the `builders` console script: `builders.cli` with `serve` added). The
package sits at the top of the stack, above `builders` and `evals`; nothing below imports it.
"""

from __future__ import annotations

from slotmim_core.extras import MissingExtra, require

EXTRA_MODULES = ("starlette", "uvicorn", "jinja2")


def missing_extra() -> str | None:
    """The one-line error when the `serve` extra is not installed, else None."""
    for module in EXTRA_MODULES:
        try:
            require(module, "builders serve", extra="serve")
        except MissingExtra as exc:
            return str(exc)
    return None


def allowed_hosts_for(host: str, port: int) -> list[str] | None:
    """Host headers accepted: the bound name and the loopback names (a DNS-rebinding page gets a 400).
    None (no check) when bound to all interfaces."""
    if host in ("0.0.0.0", "::", ""):
        return None
    return sorted({f"[{host}]" if ":" in host else host, "localhost", "127.0.0.1", "[::1]"})


def listen_socket(host: str, port: int):
    """A listening TCP socket (port 0: any free port). Created with proto=IPPROTO_TCP and TCP_NODELAY, which
    accepted connections inherit: asyncio only sets TCP_NODELAY itself on sockets whose proto is IPPROTO_TCP,
    and without it every keep-alive response after the first waits ~40 ms for a delayed ACK (Nagle)."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind((host, port))
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    return sock
