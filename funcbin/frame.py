"""A real camera frame: depth as the camera wrote it, and the intrinsics its calibration gave.

Depth files (one channel): 16-bit PNG/TIFF in millimetres (or ``scale_m`` metres a unit),
32-bit float TIFF or ``.npy`` in metres, or the paper's 8-bit eq. 1 encoding with its
range declared. Anything that could be read two ways is refused with the fix.

Camera files (YAML or JSON): ROS ``camera_info`` (the calibrator's ``camera_matrix`` /
``image_width`` or a CameraInfo message's ``k`` / ``width``), OpenCV FileStorage
(``cv::FileStorage`` YAML or JSON with ``camera_matrix``), or plain ``fx, fy, cx, cy,
width, height``; optionally ``T_world_cam`` (4 x 4, metres). ROS and OpenCV put pixel
centres at integer coordinates; funcbin's K puts them at +0.5 (``funcbin.depth``), so
``cx``, ``cy`` are shifted by half a pixel on reading.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from funcbin.errors import UserError

MAX_METRES = 20.0  # a float depth whose median is beyond this is millimetres, not metres
ENCODINGS = ("auto", "eq1")
MAX_SIDE_PX = 16384  # a camera file's width or height
MAX_FRAME_PX = 4096 * 4096  # a camera's (and a frame's) pixels; depth cameras give far fewer


def read_depth(path, encoding: str = "auto", scale_m: float = 0.001,
               u8_range_m: tuple[float, float] | None = None) -> np.ndarray:
    """A depth file -> (H, W) float32 metres, 0 = no measurement."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: depth file not found")
    if path.suffix.lower() == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise UserError(f"{path}: not a readable .npy array ({e})") from None
    else:
        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise UserError(f"{path}: not an image OpenCV can read; give a 16-bit PNG/TIFF, a float TIFF or .npy")
    return depth_from_array(arr, str(path), encoding, scale_m, u8_range_m)


def read_depth_bytes(data: bytes, what: str = "upload", encoding: str = "auto", scale_m: float = 0.001,
                     u8_range_m: tuple[float, float] | None = None,
                     max_px: int = MAX_FRAME_PX) -> np.ndarray:
    """The bytes of a depth file (PNG, TIFF or .npy, told by their signature) -> metres.

    The size its header declares is checked before anything is decoded: more than ``max_px``
    pixels (or 8 bytes a pixel) is refused, so a small compressed file cannot make the
    decoder allocate a huge image."""
    import io

    import cv2

    h, w, px_bytes = declared_size(data, what)
    if h * w > max_px or h * w * px_bytes > 8 * max_px:
        raise UserError(f"{what}: its header declares {w} x {h} px of {px_bytes} bytes, over the "
                        f"limit of {max_px:,} px (the camera's width x height); send the camera's "
                        "depth frame")
    if data[:6] == b"\x93NUMPY":
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError) as e:
            raise UserError(f"{what}: not a readable .npy array ({e})") from None
    else:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise UserError(f"{what}: not a PNG, TIFF or .npy depth file OpenCV can decode")
    return depth_from_array(arr, what, encoding, scale_m, u8_range_m)


_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # IHDR colour type -> channels OpenCV decodes


def declared_size(data: bytes, what: str = "upload") -> tuple[int, int, int]:
    """``(height, width, bytes a pixel)`` that a PNG's IHDR, a TIFF's first IFD or a .npy
    header declares, read without decoding. Anything else is a ``UserError``."""
    import struct

    if data[:6] == b"\x93NUMPY":
        return _npy_size(data, what)
    if data[:4] in (b"II+\0", b"MM\0+"):
        raise UserError(f"{what}: a BigTIFF; save the depth frame as a classic TIFF or a 16-bit "
                        "PNG")
    try:
        if data[:8] == b"\x89PNG\r\n\x1a\n":
            if data[12:16] != b"IHDR":
                raise struct.error
            w, h, bits, colour = struct.unpack_from(">IIBB", data, 16)
            if colour not in _PNG_CHANNELS or bits not in (1, 2, 4, 8, 16):
                raise struct.error
            return h, w, _PNG_CHANNELS[colour] * (2 if bits == 16 else 1)
        if data[:4] in (b"II*\0", b"MM\0*"):
            return _tiff_size(data, what, "<" if data[:2] == b"II" else ">")
    except struct.error:
        raise UserError(f"{what}: a PNG or TIFF whose header is cut short or broken") from None
    raise UserError(f"{what}: not a PNG, TIFF or .npy depth file")


def _tiff_size(data: bytes, what: str, order: str) -> tuple[int, int, int]:
    import struct

    def num(fmt: str, at: int) -> int:
        return struct.unpack_from(order + fmt, data, at)[0]

    ifd, tags = num("I", 4), {}
    for i in range(num("H", ifd)):
        at = ifd + 2 + 12 * i
        tag, kind, count = num("H", at), num("H", at + 2), num("I", at + 4)
        if tag in (256, 257, 258, 277, 322, 323):  # width, length, bits, samples, tile w, tile l
            size = {3: 2, 4: 4}.get(kind)
            if size is None or count < 1:
                raise struct.error
            value_at = at + 8 if size * count <= 4 else num("I", at + 8)  # inline or an offset
            tags[tag] = num("H" if size == 2 else "I", value_at)
    if 256 not in tags or 257 not in tags:
        raise struct.error
    w, h, samples, bits = tags[256], tags[257], tags.get(277, 1), tags.get(258, 1)
    if not (1 <= samples <= 4 and 1 <= bits <= 64):
        raise UserError(f"{what}: a TIFF of {samples} samples of {bits} bits; a depth frame has "
                        "one sample of 16 or 32 bits")
    if tags.get(322, 0) * tags.get(323, 0) > max(w * h, 256 * 256):
        raise UserError(f"{what}: a TIFF whose tiles are larger than its image; save it in strips")
    return h, w, samples * -(-bits // 8)


def _npy_size(data: bytes, what: str) -> tuple[int, int, int]:
    import io

    fmt = np.lib.format
    f = io.BytesIO(data)
    try:
        version = fmt.read_magic(f)
        read = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(version)
        if read is None:
            raise ValueError(f"format version {version} (save with numpy.save)")
        shape, _, dtype = read(f)
    except (ValueError, OSError, SyntaxError) as e:
        raise UserError(f"{what}: not a readable .npy array ({str(e)[:120]})") from None
    if dtype.kind not in "biuf" or dtype.itemsize > 8:
        raise UserError(f"{what}: pixel type {dtype} is no depth encoding funcbin reads")
    if len(shape) not in (2, 3) or (len(shape) == 3 and not 1 <= shape[2] <= 4):
        raise UserError(f"{what}: an array of shape {shape}; a depth frame is (H, W)")
    return shape[0], shape[1], dtype.itemsize * (shape[2] if len(shape) == 3 else 1)


def depth_from_array(arr: np.ndarray, what: str, encoding: str = "auto", scale_m: float = 0.001,
                     u8_range_m: tuple[float, float] | None = None) -> np.ndarray:
    """A depth image as stored (its dtype tells the unit) -> (H, W) float32 metres."""
    from funcbin.depth import decode_u8

    if encoding not in ENCODINGS:
        raise UserError(f"depth encoding {encoding!r}: choose {' or '.join(ENCODINGS)}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise UserError(f"{what}: {arr.shape[2] if arr.ndim == 3 else arr.ndim} channels; a depth frame has "
                        "one (the camera's 16-bit depth, not a colour or colourised picture)")
    if arr.dtype == np.uint8:
        if encoding != "eq1" or u8_range_m is None:
            raise UserError(f"{what}: 8-bit depth is ambiguous; declare the paper's eq. 1 encoding "
                            "(--depth-encoding eq1 --depth-range PMIN PMAX, 0 = none, 255 = far) or give "
                            "the camera's 16-bit depth")
        lo, hi = u8_range_m
        if not 0 < lo < hi:
            raise UserError(f"depth range {lo} {hi}: need 0 < PMIN < PMAX (metres)")
        d = decode_u8(arr, lo, hi).astype(np.float32)
    elif encoding == "eq1":
        raise UserError(f"{what}: the eq1 encoding is for 8-bit images; this one is {arr.dtype}")
    elif arr.dtype in (np.uint16, np.int32, np.int64, np.uint32):
        if not 0 < scale_m <= 0.01:
            raise UserError(f"depth scale {scale_m}: metres per unit, e.g. 0.001 (mm) or 0.0001")
        d = arr.astype(np.float32) * np.float32(scale_m)
    elif np.issubdtype(arr.dtype, np.floating):
        d = np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        valid = d[d > 0]
        if valid.size and float(np.median(valid)) > MAX_METRES:
            raise UserError(f"{what}: float depths of median {float(np.median(valid)):.0f} look like "
                            "millimetres; float depth is metres (divide by 1000) or save 16-bit millimetres")
    else:
        raise UserError(f"{what}: pixel type {arr.dtype} is no depth encoding funcbin reads")
    d[~(d > 0)] = 0.0
    if not (d > 0).any():
        raise UserError(f"{what}: no pixel has a depth measurement; check the camera's output")
    return d


def _shown(v) -> str:
    return repr(v[:40]) if isinstance(v, str) else str(v)[:40]


def _matrix(v, path, key: str, n: int) -> np.ndarray:
    """An n x n matrix: nested lists, n*n numbers, or OpenCV's ``{rows, cols, data}``."""
    want = f"{n * n} numbers (a {n} x {n} matrix)"
    if isinstance(v, dict):
        if any(v.get(k, n) != n for k in ("rows", "cols")):
            raise UserError(f"{path}: {key}: rows {v.get('rows')}, cols {v.get('cols')}; a {n} x "
                            f"{n} matrix has rows: {n}, cols: {n}")
        v = v.get("data")
    try:
        numbers = v is not None and not isinstance(v, str | bool)
        a = np.asarray(v, dtype=np.float64) if numbers else None
    except (ValueError, TypeError):  # ragged rows, words among the numbers
        a = None
    if a is None or a.size != n * n or (a.ndim == 2 and a.shape != (n, n)) or a.ndim > 2:
        got = f"{a.size} numbers" if a is not None else f"{_shown(v)}"
        raise UserError(f"{path}: {key} must hold {want}, got {got}")
    if not np.isfinite(a).all():
        raise UserError(f"{path}: {key}: holds NaN or infinity; give the calibration's finite "
                        "numbers")
    return a.reshape(n, n)


def _number(data: dict, path, key: str) -> float:
    v = data[key]
    try:
        x = float(v) if not isinstance(v, bool) else float("nan")
    except (ValueError, TypeError):
        x = float("nan")
    if not np.isfinite(x):
        raise UserError(f"{path}: {key}: {_shown(v)} is not a finite number")
    return x


def _pixels(data: dict, path, keys: tuple[str, str]) -> int | None:
    key = next((k for k in keys if data.get(k) is not None), None)
    if key is None:
        return None
    v = data[key]
    ok = isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)
    if not (ok and float(v).is_integer() and 1 <= v <= MAX_SIDE_PX):
        raise UserError(f"{path}: {key}: {_shown(v)} is not a whole number of pixels from 1 "
                        f"to {MAX_SIDE_PX}")
    return int(v)


def _fs_value(node, path, key: str):
    """A FileStorage node -> a list, a number or a string (None when absent)."""
    import cv2

    if node.empty() or node.isNone():
        return None
    if node.isMap():
        try:
            m = node.mat()
        except (cv2.error, SystemError):
            m = None
        if m is None:
            raise UserError(f"{path}: {key}: not a readable opencv-matrix (rows x cols must match "
                            "the count of data, and data hold numbers only)")
        return m.tolist()
    if node.isSeq():
        return [_fs_value(node.at(i), path, key) for i in range(node.size())]
    if node.isString():
        return node.string()
    return int(node.real()) if node.isInt() else node.real()


def _load_filestorage(path: Path) -> dict:
    import re

    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # a parse error surfaces as SystemError from cv2.error
        msg = str(e.__cause__ or e).strip()
        at = re.search(r"\((\d+)\): (.*?)'?$", msg)  # '...file.yaml(9): Missing , between...'
        why = f"line {at[1]}: {at[2]}" if at else msg.splitlines()[-1]
        raise UserError(f"{path}: not a readable OpenCV FileStorage file ({why.strip()[:120]}); "
                        "check the file is complete") from None
    try:
        out = {}
        for key in ("camera_matrix", "K", "image_width", "image_height", "T_world_cam"):
            v = _fs_value(fs.getNode(key), path, key)
            if v is not None:
                out[key] = v
        return out
    finally:
        fs.release()


def _load_mapping(path: Path) -> dict:
    text = path.read_text(encoding="utf-8", errors="replace")
    if text.lstrip().startswith("%YAML") or '"opencv-matrix"' in text:
        return _load_filestorage(path)
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as e:
            raise UserError(f"{path}: not valid JSON ({str(e)[:120]})") from None
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except (yaml.YAMLError, RecursionError) as e:
            raise UserError(f"{path}: not valid YAML ({str(e).splitlines()[0][:120]})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: a camera file is a mapping of keys")
    return data


def read_camera(path) -> dict:
    """A camera file -> ``{"K" (3, 3) funcbin convention, "width", "height", "T_world_cam"
    (4, 4) or None}``."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: camera file not found")
    return camera_from_mapping(_load_mapping(path), path)


def camera_from_mapping(data: dict, path) -> dict:
    """``read_camera``'s result from an already-read mapping; ``path`` names it in errors.
    Each bad value is a ``UserError`` naming ``path`` and the key."""
    if "camera_matrix" in data or "K" in data or "k" in data:
        key = next(k for k in ("camera_matrix", "K", "k") if k in data)
        K = _matrix(data[key], path, key, 3)
    elif all(k in data for k in ("fx", "fy", "cx", "cy")):
        key = "fx, fy"
        fx, fy, cx, cy = (_number(data, path, k) for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], float)
    else:
        raise UserError(f"{path}: no intrinsics; give camera_matrix (ROS/OpenCV calibration), k "
                        "(CameraInfo) or fx, fy, cx, cy")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise UserError(f"{path}: {key}: fx and fy must be positive numbers")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6):
        raise UserError(f"{path}: {key}: the last row of a camera matrix is 0 0 1, not "
                        f"{K[2].tolist()}")
    K = K.copy()
    K[0, 2] += 0.5  # OpenCV/ROS pixel centres at integers -> funcbin's at +0.5
    K[1, 2] += 0.5
    w = _pixels(data, path, ("image_width", "width"))
    h = _pixels(data, path, ("image_height", "height"))
    if (w is None) != (h is None):
        raise UserError(f"{path}: {'height' if h is None else 'width'}: missing; give both the "
                        "width and the height, or neither")
    if w is not None and w * h > MAX_FRAME_PX:
        raise UserError(f"{path}: width, height: {w} x {h} is over {MAX_FRAME_PX:,} pixels; give "
                        "the depth camera's own size")
    T = data.get("T_world_cam")
    if T is not None:
        T = _matrix(T, path, "T_world_cam", 4)
        R = T[:3, :3]
        if not (np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(R.T @ R, np.eye(3), atol=1e-2)
                and np.linalg.det(R) > 0):
            raise UserError(f"{path}: T_world_cam must be a 4 x 4 rigid transform (a rotation, a "
                            "translation in metres, last row 0 0 0 1)")
    return {"K": K, "width": w, "height": h, "T_world_cam": T}


def check_frame(depth_m: np.ndarray, camera: dict, what: str = "depth") -> None:
    """A frame whose size disagrees with its camera's is refused (wrong file or camera)."""
    want = (camera.get("height"), camera.get("width"))
    if None not in want and depth_m.shape != tuple(want):
        raise UserError(f"{what}: {depth_m.shape[1]} x {depth_m.shape[0]} px, but the camera file says "
                        f"{want[1]} x {want[0]}; give the camera's own intrinsics (or its size)")
