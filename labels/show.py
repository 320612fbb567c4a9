"""A PNG of a part coloured by function, from a few viewpoints (matplotlib, Agg).

Holes (vertex-less action regions) are drawn as their rim circle and centre (the
action point) in the action colour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from funcbin.labels import taxonomy

VIEWS = (("top", 90.0, -90.0), ("front", 0.0, -90.0), ("side", 0.0, 0.0), ("oblique", 35.0, -60.0))


def _shade(part) -> np.ndarray:
    """(F, 4) RGBA face colours: the function colour times a simple light term."""
    from funcbin.labels.geometry import face_normals_areas

    faces = np.asarray(part.mesh.faces)
    normals, _ = face_normals_areas(part.mesh.vertices, faces)
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)
    k = 0.45 + 0.55 * np.abs(normals @ light)
    lut = np.zeros((max(taxonomy.BY_ID) + 1, 3))
    lut[0] = (0.5, 0.5, 0.5)
    for f in taxonomy.FUNCTIONS:
        lut[f.id] = np.array(f.color) / 255.0
    rgb = lut[part.face_function] * k[:, None]
    return np.concatenate([np.clip(rgb, 0, 1), np.ones((len(faces), 1))], axis=1)


def render_part_png(part, out: str | Path, size_px: int = 400) -> Path:
    """Write ``out`` (PNG): one panel per view in VIEWS, with a legend. Returns ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from funcbin.io import atomic_write

    v = np.asarray(part.mesh.vertices, dtype=np.float64) * 1000.0  # mm reads better
    tris = v[np.asarray(part.mesh.faces)]
    colors = _shade(part)
    lo, hi = v.min(axis=0), v.max(axis=0)
    mid, half = (lo + hi) / 2, float((hi - lo).max()) / 2 * 1.05
    dpi = 100
    fig = plt.figure(figsize=(len(VIEWS) * size_px / dpi, (size_px + 60) / dpi), dpi=dpi)
    action_rgb = np.array(taxonomy.BY_NAME["action"].color) / 255.0
    for i, (title, elev, azim) in enumerate(VIEWS):
        ax = fig.add_subplot(1, len(VIEWS), i + 1, projection="3d")
        ax.add_collection3d(Poly3DCollection(tris, facecolors=colors, edgecolors=(0, 0, 0, 0.08), linewidths=0.2))
        for r in part.holes:
            h = r.hole
            e1 = np.cross(h.axis, [1.0, 0, 0] if abs(h.axis[0]) < 0.9 else [0, 1.0, 0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(h.axis, e1)
            t = np.linspace(0, 2 * np.pi, 65)
            top = h.centre + h.axis * h.depth_m / 2
            rim = (top[None, :] + h.diameter_m / 2 * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)) * 1000
            ax.plot(rim[:, 0], rim[:, 1], rim[:, 2], color=action_rgb, lw=1.5, ls="--")
            c = h.centre * 1000
            ax.scatter([c[0]], [c[1]], [c[2]], color=action_rgb, s=25, depthshade=False)
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(title, fontsize=9)
        ax.set_axis_off()
    handles = [Patch(color=np.array(f.color) / 255.0, label=f.name) for f in taxonomy.FUNCTIONS if f.name in taxonomy.FAMILIES[part.family].functions]
    if part.holes:
        handles.append(Line2D([], [], color=action_rgb, ls="--", marker="o", label="hole: rim, action point"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=9, frameon=False)
    fig.suptitle(f"{part.name} ({part.family}); mm, part frame", fontsize=10)
    fig.subplots_adjust(left=0, right=1, top=0.88, bottom=0.1, wspace=0)
    out = Path(out)
    try:
        atomic_write(out, lambda p: fig.savefig(p, format="png", dpi=dpi, metadata={"Software": None}))
    finally:
        plt.close(fig)
    return out
