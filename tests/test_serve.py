"""``funcbin serve`` under hostile clients: a real uvicorn server on localhost (a subprocess,
so its memory is its own) around a stand-in estimator. The service's answers on real
frames are tested in test_objects_model.py; these tests are about what a client can make
the server spend: memory (bombs, endless uploads), connections (slow clients), access."""

import json
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import zlib

import numpy as np
import pytest

pytest.importorskip("fastapi")
uvicorn = pytest.importorskip("uvicorn")

TOKEN = "test-token-0123456789"
W, H = 640, 480
LIMIT = 1 << 20  # the test server's --max-upload-mb 1
TIMEOUT_S = 2.0  # the test server's --read-timeout-s

SERVER = """
import sys
import numpy as np
import uvicorn
from funcbin.serve import make_app, server_config

class Estimator:  # stands in for funcbin.Estimator: answers the decoded frame's shape
    objects_predictor = None
    def __call__(self, depth, camera, top=None):
        return {"candidates": [{"shape": list(depth.shape)}], "reason": None}

port, w, h, limit, token, timeout_s = sys.argv[1:]
K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
cam = {"K": K, "width": int(w), "height": int(h), "T_world_cam": None}
app = make_app(Estimator(), cam, max_bytes=int(limit), token=token)
config = server_config(app, "127.0.0.1", int(port), float(timeout_s), log_level="warning")
uvicorn.Server(config).run()
"""


class FakeEstimator:
    objects_predictor = None

    def __call__(self, depth, camera, top=None):
        return {"candidates": [{"shape": list(depth.shape)}], "reason": None}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_up(url: str, alive=lambda: True) -> None:
    deadline = time.time() + 60
    while time.time() < deadline and alive():
        try:
            with urllib.request.urlopen(url + "/health", timeout=2):
                return
        except OSError:
            time.sleep(0.1)
    raise AssertionError("the server did not start")


@pytest.fixture(scope="module")
def server():
    """(url, pid) of a running ``funcbin serve`` app: 640 x 480 camera, 1 MiB uploads, a 2 s
    read deadline, a token."""
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVER, *map(str, (port, W, H, LIMIT, TOKEN, TIMEOUT_S))]
    )
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_up(url, lambda: proc.poll() is None)
        yield url, proc.pid
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _post(url: str, data: bytes, token: str | None = TOKEN, timeout: float = 30):
    headers = {"Content-Type": "application/octet-stream"}
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url + "/estimate", data=data, method="POST", headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _frame_png(w: int = W, h: int = H) -> bytes:
    import cv2

    return cv2.imencode(".png", np.full((h, w), 700, np.uint16))[1].tobytes()


def _png_bomb(w: int, h: int) -> bytes:
    """A valid 16-bit grey PNG of w x h zeros: small on the wire, w * h * 2 bytes decoded."""
    z = zlib.compressobj(9)
    row = b"\0" * (1 + 2 * w)  # filter byte + the row
    idat = b"".join(z.compress(row) for _ in range(h)) + z.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _vm_hwm_bytes(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")


def test_the_token_is_required_on_estimate_and_health_says_so(server):
    url, _ = server
    with urllib.request.urlopen(url + "/health", timeout=10) as r:
        assert "Bearer" in json.loads(r.read())["auth"]
    png = _frame_png()
    for token in (None, "", "wrong-token-0123456789", TOKEN[:-1], TOKEN + "x"):
        status, body = _post(url, png, token)
        assert status == 401 and "Authorization: Bearer" in body["detail"], token
    status, body = _post(url, png)
    assert status == 200 and body["candidates"][0]["shape"] == [H, W]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/<pid>/status")
def test_a_png_bomb_is_refused_from_its_header_without_the_server_growing(server):
    url, pid = server
    bomb = _png_bomb(12000, 12000)  # 288 MB of pixels decoded
    assert len(bomb) < LIMIT  # within the upload limit: only the header check stands in the way
    # a camera-sized frame first, so the peak already holds what a normal request needs
    assert _post(url, _frame_png())[0] == 200
    before = _vm_hwm_bytes(pid)
    status, body = _post(url, bomb)
    grown = _vm_hwm_bytes(pid) - before
    # Twice the camera frame as the server holds it (float32 metres, 640 x 480 x 4 B = 1.2 MB):
    # refusing costs the ~300 KB body and a copy of it; decoding the bomb would cost 288 MB.
    assert grown < 2 * W * H * 4, grown
    assert status == 400 and "declares 12000 x 12000 px" in body["error"]


def _raw(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    return s


def _head(path: str = "/estimate", extra: str = "") -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}\r\n"
        f"Content-Type: application/octet-stream\r\n{extra}\r\n"
    ).encode()


def _status_of(s: socket.socket) -> bytes:
    got = b""
    while b"\r\n" not in got:
        part = s.recv(4096)
        if not part:
            break
        got += part
    return got.split(b"\r\n")[0]


def test_a_chunked_upload_over_the_limit_is_refused_before_its_end(server):
    url, _ = server
    port = int(url.rsplit(":", 1)[1])
    with _raw(port) as s:
        s.sendall(_head(extra="Transfer-Encoding: chunked\r\n"))
        piece = b"\0" * (64 << 10)
        for _ in range(LIMIT // len(piece) + 1):  # one piece past the limit, and no last chunk
            s.sendall(b"%x\r\n%s\r\n" % (len(piece), piece))
        # the answer comes although the body never ends (no 0-length chunk was sent)
        assert _status_of(s) == b"HTTP/1.1 413 Request Entity Too Large"


def _closed_after(s: socket.socket, t0: float) -> float:
    """Seconds from t0 until the server closes s (reading whatever it answers first)."""
    s.settimeout(10)
    try:
        while s.recv(4096):
            pass
    except ConnectionResetError:
        pass
    return time.monotonic() - t0


def test_slow_clients_are_dropped_after_the_read_timeout_while_others_are_served(server):
    url, _ = server
    port = int(url.rsplit(":", 1)[1])
    t0 = time.monotonic()
    silent = _raw(port)  # connects and says nothing
    half_head = _raw(port)
    half_head.sendall(_head()[:40])
    half_body = _raw(port)
    half_body.sendall(_head(extra="Content-Length: 100000\r\n") + b"\0" * 1000)
    # a keep-alive client: one whole request, then half of the next one's headers
    kept = _raw(port)
    body = _frame_png()
    kept.sendall(_head(extra=f"Content-Length: {len(body)}\r\n") + body)
    assert _status_of(kept) == b"HTTP/1.1 200 OK"
    time.sleep(0.2)
    t_kept = time.monotonic()
    kept.sendall(_head()[:30])
    # meanwhile the service answers a normal client
    status, res = _post(url, body)
    assert status == 200 and res["candidates"][0]["shape"] == [H, W]
    assert time.monotonic() - t0 < TIMEOUT_S, (
        "the normal request was not served while the others stalled"
    )
    for s, start in ((silent, t0), (half_head, t0), (half_body, t0), (kept, t_kept)):
        with s:
            waited = _closed_after(s, start)
        assert 0.8 * TIMEOUT_S <= waited < TIMEOUT_S + 3, waited


def test_decodes_are_bounded_however_many_frames_arrive_at_once(monkeypatch):
    from concurrent.futures import ThreadPoolExecutor

    import funcbin.frame
    from funcbin.serve import make_app, server_config

    real, active, peak, guard = funcbin.frame.read_depth_bytes, [0], [0], threading.Lock()

    def counted(*a, **k):
        with guard:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        try:
            time.sleep(0.2)
            return real(*a, **k)
        finally:
            with guard:
                active[0] -= 1

    monkeypatch.setattr(funcbin.frame, "read_depth_bytes", counted)
    cam = {"K": np.eye(3), "width": W, "height": H, "T_world_cam": None}
    port = _free_port()
    srv = uvicorn.Server(
        server_config(
            make_app(FakeEstimator(), cam, max_decodes=2), "127.0.0.1", port, log_level="warning"
        )
    )
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_up(url)
        png = _frame_png()
        with ThreadPoolExecutor(8) as ex:
            answers = list(ex.map(lambda _: _post(url, png, None), range(8)))
    finally:
        srv.should_exit = True
        t.join(timeout=10)
    assert [a[0] for a in answers] == [200] * 8
    assert peak[0] == 2  # never more than the bound, and the bound is used


def test_frame_headers_are_read_before_decoding_in_every_format():
    import io

    from funcbin.errors import UserError
    from funcbin.frame import declared_size, read_depth_bytes

    assert declared_size(_frame_png(64, 48)) == (48, 64, 2)

    def tiff(order: str, w: int, h: int, bits: int = 16, samples: int = 1) -> bytes:
        e = "<" if order == "II" else ">"
        tags = [
            (256, 4, w),
            (257, 4, h),
            (258, 3, bits),
            (259, 3, 1),
            (262, 3, 1),
            (273, 4, 8 + 2 + 9 * 12 + 4),
            (277, 3, samples),
            (278, 4, h),
            (279, 4, min(w * h * bits // 8, 2**32 - 1)),
        ]
        ifd = (
            struct.pack(e + "H", len(tags))
            + b"".join(
                struct.pack(e + "HHI", t, k, 1)
                + (struct.pack(e + "HH", v, 0) if k == 3 else struct.pack(e + "I", v))
                for t, k, v in tags
            )
            + b"\0\0\0\0"
        )
        head = (b"II*\0" if order == "II" else b"MM\0*") + struct.pack(e + "I", 8)
        pixels = np.full((h, w), 700, np.dtype(e + "u2")).tobytes() if w * h < 1e6 else b""
        return head + ifd + pixels

    for order in ("II", "MM"):  # both byte orders decode, and read the same
        d = read_depth_bytes(tiff(order, 64, 48), max_px=64 * 48)
        assert d.shape == (48, 64) and np.allclose(d, 0.7), order
        with pytest.raises(UserError, match="declares 100000 x 100000 px"):
            read_depth_bytes(tiff(order, 100000, 100000), max_px=W * H)
        with pytest.raises(UserError, match="7 samples"):
            declared_size(tiff(order, 64, 48, samples=7))
    with pytest.raises(UserError, match="BigTIFF"):
        declared_size(b"II+\0" + b"\0" * 12)
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f4", "fortran_order": False, "shape": (50000, 50000)}
    )
    with pytest.raises(UserError, match="declares 50000 x 50000 px"):
        read_depth_bytes(buf.getvalue(), max_px=W * H)  # 10 GB declared in an 128-byte upload
    buf = io.BytesIO()
    np.save(buf, np.full((48, 64), 0.7, np.float32))
    assert read_depth_bytes(buf.getvalue(), max_px=64 * 48).shape == (48, 64)
    for bad, why in (
        (b"\xff\xd8\xff\xe0JFIF", "not a PNG, TIFF or .npy"),
        (b"\x89PNG\r\n\x1a\n", "cut short"),
        (b"MM\0*\0\0\0\x08\0", "cut short"),
        (b"", "not a PNG, TIFF or .npy"),
    ):
        with pytest.raises(UserError, match=why):
            read_depth_bytes(bad)


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--port", "-1"], "--port -1"),
        (["--port", "99999"], "--port 99999"),
        (["--port", "0"], "--port 0"),
        (["--max-upload-mb", "nan"], "--max-upload-mb nan"),
        (["--max-upload-mb", "inf"], "--max-upload-mb inf"),
        (["--max-upload-mb", "-1"], "--max-upload-mb -1"),
        (["--max-upload-mb", "0"], "--max-upload-mb 0"),
        (["--max-upload-mb", "1e9"], "--max-upload-mb 1000000000"),
        (["--read-timeout-s", "0"], "--read-timeout-s 0"),
        (["--read-timeout-s", "nan"], "--read-timeout-s nan"),
        (["--token", "short"], "--token: a token is at least 8"),
        (["--token", "has a space in it"], "--token: a token is at least 8"),
        (["--host", "no-such-host.invalid"], "--host no-such-host.invalid"),
        (["--camera", "nowhere.yaml"], "nowhere.yaml: camera file not found"),
    ],
)
def test_bad_serve_options_are_one_line_exit_2_before_the_model_loads(
    tmp_path, monkeypatch, capsys, args, msg
):
    from funcbin.api import Estimator
    from funcbin.cli import main

    def no_load(*a, **k):
        raise AssertionError("the model was loaded before the options were checked")

    monkeypatch.setattr(Estimator, "load", no_load)
    monkeypatch.delenv("FUNCBIN_SERVE_TOKEN", raising=False)
    cam = tmp_path / "cam.yaml"
    cam.write_text("fx: 600\nfy: 600\ncx: 319.5\ncy: 239.5\nwidth: 640\nheight: 480\n")
    argv = [
        "serve",
        "--model",
        str(tmp_path / "model.pt"),
        "--camera",
        str(cam),
        "--port",
        str(_free_port()),
    ]
    assert main(argv + args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err, err


def test_a_bad_token_in_the_environment_or_a_taken_port_is_refused_before_the_model_loads(
    tmp_path, monkeypatch, capsys
):
    from funcbin.api import Estimator
    from funcbin.cli import main

    monkeypatch.setattr(Estimator, "load", lambda *a, **k: pytest.fail("the model was loaded"))
    cam = tmp_path / "cam.yaml"
    cam.write_text("fx: 600\nfy: 600\ncx: 319.5\ncy: 239.5\n")
    argv = ["serve", "--model", str(tmp_path / "model.pt"), "--camera", str(cam)]
    monkeypatch.setenv("FUNCBIN_SERVE_TOKEN", "x y")
    assert main(argv + ["--port", str(_free_port())]) == 2
    assert "$FUNCBIN_SERVE_TOKEN: a token is at least 8" in capsys.readouterr().err
    monkeypatch.delenv("FUNCBIN_SERVE_TOKEN")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(argv + ["--port", str(port)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--port {port}: cannot listen there" in err, err
