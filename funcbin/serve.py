"""``funcbin serve``: the estimator as an HTTP JSON service for the robot cell (FastAPI).

The models load once. ``POST /estimate`` takes the bytes of one depth frame (PNG, TIFF
or .npy, as ``funcbin estimate --depth`` reads them) and answers the ranked candidates;
``GET /health`` answers when the models are loaded; ``/openapi.json`` and ``/docs``
describe the API. A frame funcbin refuses is a 400 with the CLI's one-line message, an
upload over the size limit a 413. Inference runs one request at a time (one lock), so
concurrent requests are safe and queue.
"""


import threading

from funcbin.errors import UserError


def make_app(estimator, camera: dict, max_bytes: int = 32 << 20, name: str = "funcbin"):
    """A FastAPI app around ``estimator`` (``funcbin.Estimator``) and the cell's ``camera``
    (``funcbin.frame.read_camera``)."""
    from fastapi import FastAPI, HTTPException, Query, Request
    from fastapi.responses import JSONResponse
    from starlette.concurrency import run_in_threadpool

    from funcbin import __version__
    from funcbin.frame import read_depth_bytes

    app = FastAPI(title=name, version=__version__,
                  description="Grasp point G and action point A from a depth frame (functional consistency).")
    lock = threading.Lock()

    @app.exception_handler(UserError)
    def _bad_frame(request, exc: UserError):
        return JSONResponse(status_code=400, content={"error": str(exc)})

    @app.get("/health")
    def health() -> dict:
        return {"status": "ok", "version": __version__, "objects_model": estimator.objects_predictor is not None,
                "camera": {"width": camera.get("width"), "height": camera.get("height")}}

    @app.post("/estimate")
    async def estimate(request: Request, top: int = Query(5, ge=1, le=100),
                       depth_encoding: str = Query("auto"), depth_scale: float = Query(0.001),
                       p_min: float | None = Query(None), p_max: float | None = Query(None)) -> dict:
        """Body: the depth file's bytes. 8-bit eq. 1 frames need depth_encoding=eq1, p_min, p_max."""
        size = int(request.headers.get("content-length") or 0)
        if size > max_bytes:
            raise HTTPException(413, f"upload of {size} bytes is over the limit of {max_bytes}")
        data = await request.body()
        if len(data) > max_bytes:
            raise HTTPException(413, f"upload of {len(data)} bytes is over the limit of {max_bytes}")
        rng = (p_min, p_max) if p_min is not None and p_max is not None else None

        def work():  # off the event loop: /health answers while a frame is estimated
            depth = read_depth_bytes(data, "upload", depth_encoding, depth_scale, rng)
            with lock:
                return estimator(depth, camera, top=top)

        return await run_in_threadpool(work)

    return app


def serve(model: str, camera: str | None, objects_model: str | None = None, config: str | None = None,
          host: str = "127.0.0.1", port: int = 8000, max_mb: float = 32.0, cell: str | None = None) -> None:
    import uvicorn

    from funcbin.api import Estimator
    from funcbin.cell import load_cell
    from funcbin.frame import read_camera

    c = load_cell(cell)
    if camera is None and (c is None or c.camera is None):
        raise UserError("serve: give --camera C, or --cell CELL whose file names the camera")
    est = Estimator.load(model, objects_model, config, cell=c)
    app = make_app(est, read_camera(camera) if camera else c.camera, int(max_mb * (1 << 20)))
    uvicorn.run(app, host=host, port=port, log_level="info")
