"""Model-input encoding in torch ops: the one source of truth for what the network sees.

``encode`` is TorchScript-compatible (``torch.jit.script(encode)``), so infer/ embeds
the very same function in its exported model. ``"depth3"`` equals
``funcbin.depth.encode_u8(depth_m, p_min_m, p_max_m) / 255`` in each of 3 channels
(paper eq. 1, 0 = no measurement); ``"normals"`` keeps that depth in channel 0 and puts
the surface normal's x and y, mapped from [-1, 1] to [0, 1], in channels 1 and 2.
"""

from __future__ import annotations

import torch
from torch import Tensor

CHANNELS = ("depth3", "normals")


def encode_u8(depth_m: Tensor, p_min_m: float, p_max_m: float) -> Tensor:
    """Depth (H, W) metres -> (H, W) float32 holding the integers 0..255 of eq. 1.

    0 = no measurement (0, negative, NaN or inf); valid depths are rounded half to
    even (as ``np.rint``) and clipped to 1..255, exactly as ``funcbin.depth.encode_u8``.
    """
    d = depth_m.to(torch.float64)
    valid = torch.isfinite(d) & (d > 0)
    v = torch.round((d - p_min_m) / (p_max_m - p_min_m) * 255.0)
    v = torch.clamp(v, 1.0, 255.0)
    return torch.where(valid, v, torch.zeros_like(v)).to(torch.float32)


def normals_xy(depth_m: Tensor, focal_px: float = 0.0) -> Tensor:
    """Surface normals' (x, y) in the camera frame from depth alone, (2, H, W) in [-1, 1].

    Without intrinsics the focal length is taken as the image width in pixels (a
    ~53 deg horizontal field of view, near a 640 x 480 structured-light sensor), so
    dz/dx = dz/du * f / z. ``focal_px`` > 0 gives f: a crop window of a frame must pass
    the whole frame's width, or its normals would differ from the frame's own. Pixels
    whose central difference touches a missing measurement get the normal facing the
    camera, (0, 0).
    """
    d = depth_m.to(torch.float32)
    h = d.shape[0]
    w = d.shape[1]
    valid = (torch.isfinite(d) & (d > 0)).to(torch.float32)
    z = torch.where(valid > 0, d, torch.zeros_like(d))
    zp = torch.nn.functional.pad(z[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    vp = torch.nn.functional.pad(valid[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    dzdu = (zp[1 : h + 1, 2 : w + 2] - zp[1 : h + 1, 0:w]) * 0.5
    dzdv = (zp[2 : h + 2, 1 : w + 1] - zp[0:h, 1 : w + 1]) * 0.5
    ok = valid * vp[1 : h + 1, 2 : w + 2] * vp[1 : h + 1, 0:w] * vp[2 : h + 2, 1 : w + 1] * vp[0:h, 1 : w + 1]
    f = float(w) if focal_px <= 0 else focal_px
    safe_z = torch.where(ok > 0, z, torch.ones_like(z))
    gx = dzdu * f / safe_z
    gy = dzdv * f / safe_z
    norm = torch.sqrt(gx * gx + gy * gy + 1.0)
    nx = torch.where(ok > 0, -gx / norm, torch.zeros_like(gx))
    ny = torch.where(ok > 0, -gy / norm, torch.zeros_like(gy))
    return torch.stack([nx, ny], dim=0)


def encode(
    depth_m: Tensor, p_min_m: float, p_max_m: float, channels: str = "depth3", focal_px: float = 0.0
) -> Tensor:
    """Depth (H, W) float metres -> network input (3, H, W) float32 in [0, 1].

    ``channels``: ``"depth3"`` (eq. 1 depth in all three channels) or ``"normals"``
    (depth, normal x, normal y). Raises ValueError for any other value.
    """
    x = encode_u8(depth_m, p_min_m, p_max_m) / 255.0
    if channels == "depth3":
        return torch.stack([x, x, x], dim=0)
    if channels == "normals":
        n = normals_xy(depth_m, focal_px) * 0.5 + 0.5
        return torch.cat([x[None], n], dim=0)
    raise ValueError("channels must be 'depth3' or 'normals'")
