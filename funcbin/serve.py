"""``funcbin serve``: the estimator as an HTTP JSON service for the robot cell (FastAPI).

The models load once. ``POST /estimate`` takes the bytes of one depth frame (PNG, TIFF
or .npy, as ``funcbin estimate --depth`` reads them) and answers the ranked candidates;
``GET /health`` answers when the models are loaded; ``/openapi.json`` and ``/docs``
describe the API. A frame funcbin refuses is a 400 with the CLI's one-line message.

What a client on the network can make the server spend is bounded:

- the body is read as it streams (also without a Content-Length) and refused with 413 as
  soon as it passes ``max_bytes``;
- a frame's header is read before it is decoded: more pixels than the camera's (4096 x
  4096 when the camera file gives no size) is a 400, so a small compressed "bomb" never
  reaches the decoder;
- at most ``max_decodes`` frames are decoded and estimated at once (one inference at a
  time), the others wait; past ``MAX_CONNECTIONS`` connections uvicorn answers 503;
- a request's headers and body must arrive within ``read_timeout_s`` of its first byte
  (``TimedH11``), so half-sent requests cannot hold connections;
- with a token (``--token`` or ``FUNCBIN_SERVE_TOKEN``) ``/estimate`` wants
  ``Authorization: Bearer <token>`` (401 otherwise); ``/health`` stays open and says so.
"""

import logging
import math
import os
import threading

from funcbin.errors import UserError

log = logging.getLogger(__name__)

MAX_CONNECTIONS = 32  # open connections and requests; peak memory <= this x --max-upload-mb
MAX_UPLOAD_MB = 1024.0
TOKEN_ENV = "FUNCBIN_SERVE_TOKEN"
_CLOSE = {"Connection": "close"}  # a refused body's unread rest must not be read as a request


def make_app(estimator, camera: dict, max_bytes: int = 32 << 20, name: str = "funcbin",
             token: str | None = None, max_decodes: int = 2):
    """A FastAPI app around ``estimator`` (``funcbin.Estimator``) and the cell's ``camera``
    (``funcbin.frame.read_camera``); ``token``: the shared secret /estimate wants, or None."""
    import asyncio
    import hmac

    from fastapi import FastAPI, HTTPException, Query, Request
    from fastapi.responses import JSONResponse
    from starlette.concurrency import run_in_threadpool

    from funcbin import __version__
    from funcbin.frame import MAX_FRAME_PX, read_depth_bytes

    app = FastAPI(title=name, version=__version__,
                  description="Grasp point G and action point A from a depth frame "
                  "(functional consistency).")
    lock = threading.Lock()
    slots = asyncio.Semaphore(max_decodes)  # decoding and estimating; the rest wait here
    w, h = camera.get("width"), camera.get("height")
    max_px = w * h if w and h else MAX_FRAME_PX

    @app.exception_handler(UserError)
    def _bad_frame(request, exc: UserError):
        return JSONResponse(status_code=400, content={"error": str(exc)})

    @app.get("/health")
    def health() -> dict:
        return {"status": "ok", "version": __version__,
                "objects_model": estimator.objects_predictor is not None,
                "camera": {"width": w, "height": h},
                "auth": "Authorization: Bearer <token> on /estimate" if token else "none"}

    def check_token(request: Request) -> None:
        scheme, _, got = request.headers.get("authorization", "").partition(" ")
        if token and not (scheme.lower() == "bearer"
                          and hmac.compare_digest(got.strip().encode("latin-1"), token.encode())):
            raise HTTPException(401, "give the service's token: Authorization: Bearer <token>",
                                headers={**_CLOSE, "WWW-Authenticate": "Bearer"})

    @app.post("/estimate")
    async def estimate(request: Request, top: int = Query(5, ge=1, le=100),
                       depth_encoding: str = Query("auto"), depth_scale: float = Query(0.001),
                       p_min: float | None = Query(None),
                       p_max: float | None = Query(None)) -> dict:
        """Body: the depth file's bytes. 8-bit eq. 1 frames need depth_encoding=eq1, p_min,
        p_max."""
        check_token(request)
        data = await _read_body(request, max_bytes)
        rng = (p_min, p_max) if p_min is not None and p_max is not None else None

        def work():  # off the event loop: /health answers while a frame is estimated
            depth = read_depth_bytes(data, "upload", depth_encoding, depth_scale, rng,
                                     max_px=max_px)
            with lock:
                return estimator(depth, camera, top=top)

        async with slots:
            return await run_in_threadpool(work)

    return app


async def _read_body(request, max_bytes: int) -> bytes:
    """The body as it streams, refused (413) as soon as it passes ``max_bytes``: a chunked
    upload declares no length, so the limit holds on what arrives, not on what is announced."""
    import contextlib

    from fastapi import HTTPException
    from starlette.requests import ClientDisconnect

    size = request.headers.get("content-length")
    if size is not None and size.isdigit() and int(size) > max_bytes:
        raise HTTPException(413, f"upload of {size} bytes is over the limit of {max_bytes}",
                            headers=_CLOSE)
    chunks, total = [], 0
    try:
        async with contextlib.aclosing(request.stream()) as stream:
            async for chunk in stream:
                total += len(chunk)
                if total > max_bytes:
                    raise HTTPException(413, f"upload over the limit of {max_bytes} bytes",
                                        headers=_CLOSE)
                chunks.append(chunk)
    except ClientDisconnect:  # the client went, or the read deadline closed its connection
        raise HTTPException(408, "the upload ended before its last byte", headers=_CLOSE) from None
    return b"".join(chunks)


def timed_protocol(read_timeout_s: float):
    """uvicorn's h11 protocol with a read deadline: a request's headers and body must arrive
    within ``read_timeout_s`` of its first byte (of the connection, for the first request), or
    the connection is closed. uvicorn's own ``timeout_keep_alive`` only covers the idle time
    between requests, and h11 has no timeout at all."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class TimedH11(H11Protocol):
        _deadline = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._deadline = self.loop.call_later(read_timeout_s, self._expire)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            self._rearm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._rearm()

        def connection_lost(self, exc) -> None:
            self._cancel()
            super().connection_lost(exc)

        def _receiving(self) -> bool:
            state = self.conn.their_state
            buffered = bool(self.conn.trailing_data[0])  # part of a request not parsed yet
            return state is h11.SEND_BODY or (state in (h11.IDLE, h11.DONE) and buffered)

        def _rearm(self) -> None:  # the clock runs from a request's first byte to its last
            if not self._receiving():
                self._cancel()
            elif self._deadline is None:
                self._deadline = self.loop.call_later(read_timeout_s, self._expire)

        def _cancel(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def _expire(self) -> None:
            self._deadline = None
            waiting = self.conn.their_state is h11.IDLE or self._receiving()
            if waiting and not self.transport.is_closing():
                log.info("%s: request not complete after %g s; connection closed", self.client,
                         read_timeout_s)
                self.transport.close()

    return TimedH11


def server_config(app, host: str, port: int, read_timeout_s: float = 10.0, log_level: str = "info"):
    """The ``uvicorn.Config`` ``funcbin serve`` runs ``app`` with (read deadline, connection
    bound)."""
    import uvicorn

    return uvicorn.Config(app, host=host, port=port, http=timed_protocol(read_timeout_s), ws="none",
                          limit_concurrency=MAX_CONNECTIONS, log_level=log_level)


def check_options(port, max_mb, read_timeout_s, token) -> str | None:
    """``serve``'s options, checked before anything loads; returns the token in force
    (``token``, else ``$FUNCBIN_SERVE_TOKEN``, else None)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise UserError(f"--port {port}: give a TCP port from 1 to 65535")
    if not (isinstance(max_mb, int | float) and math.isfinite(max_mb)
            and 0 < max_mb <= MAX_UPLOAD_MB):
        raise UserError(f"--max-upload-mb {max_mb}: give the largest frame in MiB, above 0 and at "
                        f"most {MAX_UPLOAD_MB:g}")
    if not (isinstance(read_timeout_s, int | float) and math.isfinite(read_timeout_s)
            and 0 < read_timeout_s <= 3600):
        raise UserError(f"--read-timeout-s {read_timeout_s}: give seconds above 0 and at most 3600")
    src = "--token"
    if token is None:
        token, src = os.environ.get(TOKEN_ENV) or None, f"${TOKEN_ENV}"
    if token is not None and not (len(token) >= 8 and all("!" <= c <= "~" for c in token)):
        raise UserError(f"{src}: a token is at least 8 visible ASCII characters, no spaces "
                        "(e.g. the output of `openssl rand -hex 16`)")
    return token


def _check_listen(host: str, port: int) -> None:
    """Refuse a host or port the server could not bind, before the models load."""
    import socket

    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
            s.bind(addr)
    except OSError as e:
        raise UserError(f"--host {host} --port {port}: cannot listen there ({e.strerror or e}); "
                        "choose another port or interface") from None


def serve(model: str, camera: str | None, objects_model: str | None = None,
          config: str | None = None, host: str = "127.0.0.1", port: int = 8000,
          max_mb: float = 32.0, cell: str | None = None, token: str | None = None,
          read_timeout_s: float = 10.0) -> None:
    """Check the options, the cell and the camera, then load the models and serve."""
    import uvicorn

    from funcbin.api import Estimator
    from funcbin.cell import load_cell
    from funcbin.frame import read_camera

    token = check_options(port, max_mb, read_timeout_s, token)
    c = load_cell(cell)
    if camera is None and (c is None or c.camera is None):
        raise UserError("serve: give --camera C, or --cell CELL whose file names the camera")
    cam = read_camera(camera) if camera else c.camera
    _check_listen(host, port)
    if token is None and host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s without a token: anyone who reaches it can ask for estimates "
                    "(--token or $%s)", host, TOKEN_ENV)
    est = Estimator.load(model, objects_model, config, cell=c)
    app = make_app(est, cam, max(1, int(max_mb * (1 << 20))), token=token)
    uvicorn.Server(server_config(app, host, port, read_timeout_s)).run()
