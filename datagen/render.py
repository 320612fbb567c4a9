"""Exact label rendering of a settled pile by ray casting with Embree (via embreex).

One ray per pixel through (u + 0.5, v + 0.5) (CONTRACTS.md conventions). Each hit gives
a triangle (``primID``) and a geometry (``geomID``); the part instance, the function
category and the region are one array lookup on the triangle index, so the label maps
are exact from the mesh labels (``Part.face_region``), not inferred from colours.

Ray directions are ``((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1)`` in the camera
frame, not normalised, so Embree's ray parameter ``tfar`` *is* the depth along the
camera axis.

The Embree scene holds every part of one pose set (one geometry, faces concatenated)
plus the bin boxes; it is built once per pose set and reused for every camera view
rendered from it. Silhouettes (the pixels a part would cover if nothing occluded it)
are cast against a second, fixed scene of the part in its own frame, only for the
pixels of the part's image bounding box that another surface in front might hide.
"""

from __future__ import annotations

import logging

import numpy as np

from labels import taxonomy

log = logging.getLogger(__name__)

_MISS = 1e30  # embree leaves tfar at ~1e37 where nothing is hit
_HOLE_EPS_M = 1e-6


def _box_mesh(centre: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices and (12, 3) outward-wound faces of an axis-aligned box."""
    signs = np.array(
        [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
        dtype=np.float64,
    )
    verts = np.asarray(centre, dtype=np.float64) + signs * np.asarray(half, dtype=np.float64)
    faces = np.array(
        [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
         [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
        dtype=np.int32,
    )
    return verts, faces


def camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H * W, 3) float64 camera-frame ray directions with z = 1, row-major pixels."""
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = (np.arange(width, dtype=np.float64) + 0.5 - cx) / fx
    v = (np.arange(height, dtype=np.float64) + 0.5 - cy) / fy
    d = np.empty((height, width, 3), dtype=np.float64)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d.reshape(-1, 3)


def _bbox_of_points(uv: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Pixel bbox (u0, v0, u1, v1), end-exclusive, holding continuous points ``uv`` (N, 2)."""
    u0 = max(int(np.floor(uv[:, 0].min())) - 1, 0)
    v0 = max(int(np.floor(uv[:, 1].min())) - 1, 0)
    u1 = min(int(np.ceil(uv[:, 0].max())) + 1, width)
    v1 = min(int(np.ceil(uv[:, 1].max())) + 1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


class Renderer:
    """Renders depth and exact label maps of piles of one part type in a bin.

    part : labels.Part (mesh in metres, part frame)
    bin_boxes : list of ``(centre (3,), half_extents (3,))`` world-frame boxes (metres);
        they render as instance 0 with no function or region.
    """

    def __init__(self, part, bin_boxes):
        import embreex.rtcore_scene as rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._rtcore_scene = rtcore_scene
        self._TriangleMesh = TriangleMesh
        self.part = part
        self.vertices = np.asarray(part.mesh.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(np.asarray(part.mesh.faces, dtype=np.int32))
        self.n_faces = len(self.faces)
        face_region = np.asarray(part.face_region, dtype=np.int64)
        if len(face_region) != self.n_faces:
            raise ValueError(f"part {part.name}: face_region has {len(face_region)} entries for {self.n_faces} faces")
        region_cat = np.zeros(len(part.regions), dtype=np.uint8)
        for r in part.regions:
            region_cat[r.id] = taxonomy.category_id(part.family, r.function, r.region_class)
        self.face_category = region_cat[face_region]
        self.face_region1 = (face_region + 1).astype(np.uint8)
        # hole action regions: (region, centre, axis, radius, half depth), part frame
        self.holes = [
            r for r in part.regions if r.function == "action" and r.hole is not None
        ]
        bv, bf = [], []
        for i, (c, h) in enumerate(bin_boxes):
            v, f = _box_mesh(c, h)
            bv.append(v)
            bf.append(f + 8 * i)
        self.bin_vertices = np.concatenate(bv) if bv else np.zeros((0, 3))
        self.bin_faces = np.concatenate(bf).astype(np.int32) if bf else np.zeros((0, 3), np.int32)
        # fixed scene of the part in its own frame, for silhouettes
        self._part_scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._part_scene, vertices=self.vertices.astype(np.float32), indices=self.faces)
        self._scene = None
        self._scene_key = None
        self._ids = np.zeros(0, dtype=np.uint16)
        self._poses: dict[int, np.ndarray] = {}
        self._rays_key = None
        self._rays = None

    # -- scene -----------------------------------------------------------------
    def set_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Build the Embree scene for ``poses`` {part id k >= 1: (4, 4) T_world_part}.

        A no-op when the poses equal the last ones, so several views of one pile share it.
        """
        ids = sorted(int(k) for k in poses)
        mats = [np.asarray(poses[k], dtype=np.float64).reshape(4, 4) for k in ids]
        key = (tuple(ids), b"".join(m.tobytes() for m in mats))
        if key == self._scene_key:
            return
        if any(k < 1 or k > 65535 for k in ids):
            raise ValueError("part ids must be 1..65535 (0 is the bin/floor)")
        scene = self._rtcore_scene.EmbreeScene()
        # global face table: parts' faces (one geometry), then bin faces, then a sentinel
        # row for "no hit"; geometry g's primID p is row offset[g] + p
        vw = [self.vertices @ m[:3, :3].T + m[:3, 3] for m in mats]
        fw = [self.faces + i * len(self.vertices) for i in range(len(ids))]
        tri_parts = np.concatenate(vw)[np.concatenate(fw)] if ids else np.zeros((0, 3, 3))
        tri_bin = self.bin_vertices[self.bin_faces] if len(self.bin_faces) else np.zeros((0, 3, 3))
        offsets = []
        if ids:
            self._TriangleMesh(scene=scene, vertices=np.concatenate(vw).astype(np.float32),
                               indices=np.concatenate(fw).astype(np.int32))
            offsets.append(0)
        if len(self.bin_faces):
            self._TriangleMesh(scene=scene, vertices=self.bin_vertices.astype(np.float32), indices=self.bin_faces)
            offsets.append(len(tri_parts))
        n_rows = len(tri_parts) + len(tri_bin)
        # index by geomID + 1 (geomID -1 = miss -> the sentinel row)
        self._geom_offset = np.array([n_rows] + offsets, dtype=np.int64)
        tri = np.concatenate([tri_parts, tri_bin])
        self._tri_centroid = tri.mean(axis=1)
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ln = np.linalg.norm(nrm, axis=1, keepdims=True)
        self._tri_normal = np.where(ln > 0, nrm / np.maximum(ln, 1e-300), 0.0)
        n_part_rows = len(tri_parts)
        self._lut_instance = np.zeros(n_rows + 1, dtype=np.uint16)
        self._lut_function = np.zeros(n_rows + 1, dtype=np.uint8)
        self._lut_region = np.zeros(n_rows + 1, dtype=np.uint8)
        if ids:
            self._lut_instance[:n_part_rows] = np.repeat(np.asarray(ids, dtype=np.uint16), self.n_faces)
            self._lut_function[:n_part_rows] = np.tile(self.face_category, len(ids))
            self._lut_region[:n_part_rows] = np.tile(self.face_region1, len(ids))
        self._scene = scene
        self._scene_key = key
        self._ids = np.asarray(ids, dtype=np.uint16)
        self._poses = dict(zip(ids, mats, strict=True))

    def _camera_rays(self, K, width, height) -> np.ndarray:
        key = (np.asarray(K, dtype=np.float64).tobytes(), int(width), int(height))
        if key != self._rays_key:
            self._rays = camera_rays(K, width, height)
            self._rays_key = key
        return self._rays

    # -- render ----------------------------------------------------------------
    def render(self, poses, K, T_world_cam, width: int, height: int) -> dict:
        """Render one view of the pile ``poses`` {k: (4, 4) T_world_part}.

        K : (3, 3) intrinsics; T_world_cam : (4, 4) camera -> world (OpenCV camera).

        Returns a dict of (H, W) maps:
          ``depth_m`` float32 (z along the camera axis, 0 = no hit), ``instance`` uint16
          (0 bin/nothing, k part), ``function`` uint8 (COCO category id, 0 none),
          ``region`` uint8 (region id + 1, 0 none), ``hole`` uint16 (k where the ray
          looks through a hole of part k), ``hole_region`` uint8 (region id + 1 of that
          hole's action region), ``normal_cam`` (H, W, 3) float32 unit normals facing
          the camera (0 where no hit), and ``silhouette_px`` {k: int}.
        """
        width, height = int(width), int(height)
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.set_poses(poses)
        T = np.asarray(T_world_cam, dtype=np.float64).reshape(4, 4)
        R, t = T[:3, :3], T[:3, 3]
        # world ray directions are separable in u and v: R @ (x_u, y_v, 1)
        x = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
        y = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
        a_u = (x[:, None] * R[:, 0]).astype(np.float32)
        b_v = (y[:, None] * R[:, 1] + R[:, 2]).astype(np.float32)
        d_world = (b_v[:, None, :] + a_u[None, :, :]).reshape(-1, 3)
        n = len(d_world)
        origins = np.empty((n, 3), dtype=np.float32)
        origins[:] = t.astype(np.float32)
        out = self._scene.run(origins, d_world, output=1)
        geom = out["geomID"]
        tfar = out["tfar"]
        hit = (geom >= 0) & (tfar < _MISS)
        depth = np.where(hit, tfar, np.float32(0.0)).astype(np.float32)
        row = np.where(hit, self._geom_offset[geom + 1] + out["primID"], self._geom_offset[0])

        # per-face camera-frame normals, turned towards the camera: a triangle is flat,
        # so the sign of n . ray is the same for every ray from the camera centre
        n_cam = self._tri_normal @ R
        c_cam = (self._tri_centroid - t) @ R
        n_cam[np.einsum("ij,ij->i", n_cam, c_cam) > 0] *= -1.0
        n_cam = np.concatenate([n_cam, np.zeros((1, 3))]).astype(np.float32)

        shape = (height, width)
        maps = {
            "depth_m": depth.reshape(shape),
            "instance": self._lut_instance[row].reshape(shape),
            "function": self._lut_function[row].reshape(shape),
            "region": self._lut_region[row].reshape(shape),
            "normal_cam": n_cam[row].reshape(height, width, 3),
        }
        T_cam_world = np.linalg.inv(T)
        d_cam = self._camera_rays(K, width, height).reshape(height, width, 3)
        hole, hole_region = self._holes(maps, K, T_cam_world, d_cam)
        maps["hole"] = hole
        maps["hole_region"] = hole_region
        maps["silhouette_px"] = self._silhouettes(maps, K, T, T_cam_world, d_cam)
        return maps

    def _holes(self, maps, K, T_cam_world, d_cam) -> tuple[np.ndarray, np.ndarray]:
        """Pixels whose ray enters a hole's bore through the ring face nearer the camera
        within the hole radius and whose first hit lies beyond that face and is not the
        holed part itself (so the ray sees the floor or other parts through the hole).
        Where two holes overlap in the image the nearer entry wins."""
        h, w = maps["depth_m"].shape
        hole = np.zeros((h, w), dtype=np.uint16)
        hole_region = np.zeros((h, w), dtype=np.uint8)
        if not self.holes:
            return hole, hole_region
        entry_z = np.full((h, w), np.inf)
        depth = maps["depth_m"]
        instance = maps["instance"]
        ang = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)
        for k, T_wp in self._poses.items():
            T_cp = T_cam_world @ T_wp
            for reg in self.holes:
                hl = reg.hole
                c = T_cp[:3, :3] @ hl.centre + T_cp[:3, 3]
                a = T_cp[:3, :3] @ hl.axis
                r = hl.diameter_m / 2
                half = hl.depth_m / 2
                # image bbox of both rims (polygon of 32 points, radius inflated to cover the circle)
                e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(a, e1)
                ring = (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2) * (r / np.cos(np.pi / 32))
                pts = np.concatenate([c + half * a + ring, c - half * a + ring])
                if np.any(pts[:, 2] <= 1e-6):
                    continue  # the hole reaches behind the camera: not seen through
                uv = np.stack([pts[:, 0] / pts[:, 2] * K[0, 0] + K[0, 2], pts[:, 1] / pts[:, 2] * K[1, 1] + K[1, 2]], 1)
                box = _bbox_of_points(uv, w, h)
                if box is None:
                    continue
                u0, v0, u1, v1 = box
                d = d_cam[v0:v1, u0:u1]  # (h', w', 3), z = 1: ray parameter = depth
                dn = d @ a
                with np.errstate(divide="ignore", invalid="ignore"):
                    t_a = ((c + half * a) @ a) / dn
                    t_b = ((c - half * a) @ a) / dn
                t_in = np.where(np.abs(dn) > 1e-12, np.minimum(t_a, t_b), np.inf)
                p0 = np.where((t_a <= t_b)[..., None], c + half * a, c - half * a)
                rad2 = np.sum((t_in[..., None] * d - p0) ** 2, axis=-1)
                dz = depth[v0:v1, u0:u1]
                sel = (
                    (t_in > 0)
                    & np.isfinite(t_in)
                    & (rad2 < r * r)
                    & ((dz == 0) | (dz > t_in + _HOLE_EPS_M))
                    & (instance[v0:v1, u0:u1] != k)
                    & (t_in < entry_z[v0:v1, u0:u1])
                )
                hole[v0:v1, u0:u1][sel] = k
                hole_region[v0:v1, u0:u1][sel] = reg.id + 1
                entry_z[v0:v1, u0:u1][sel] = t_in[sel]
        return hole, hole_region

    def _silhouettes(self, maps, K, T_world_cam, T_cam_world, d_cam) -> dict[int, int]:
        """Pixels each part would cover alone: its visible pixels plus those of its image
        bbox where a nearer surface was hit before the part's farthest point, re-cast
        against the part alone (in its own frame)."""
        h, w = maps["depth_m"].shape
        depth = maps["depth_m"]
        instance = maps["instance"]
        visible = np.bincount(instance.ravel(), minlength=int(self._ids.max(initial=0)) + 1)
        out: dict[int, int] = {}
        for k, T_wp in self._poses.items():
            T_cp = T_cam_world @ T_wp
            pc = self.vertices @ T_cp[:3, :3].T + T_cp[:3, 3]
            n_vis = int(visible[k])
            if pc[:, 2].max() <= 1e-6:
                out[k] = n_vis
                continue
            if pc[:, 2].min() <= 1e-6:
                box = (0, 0, w, h)  # straddles the camera plane: no safe projection
            else:
                uv = np.stack([pc[:, 0] / pc[:, 2] * K[0, 0] + K[0, 2], pc[:, 1] / pc[:, 2] * K[1, 1] + K[1, 2]], 1)
                box = _bbox_of_points(uv, w, h)
            if box is None:
                out[k] = n_vis
                continue
            u0, v0, u1, v1 = box
            dz = depth[v0:v1, u0:u1]
            cand = (instance[v0:v1, u0:u1] != k) & (dz > 0) & (dz < pc[:, 2].max())
            if not cand.any():
                out[k] = n_vis
                continue
            T_pc = np.linalg.inv(T_cp)
            dirs = (d_cam[v0:v1, u0:u1][cand] @ T_pc[:3, :3].T).astype(np.float32)
            org = np.broadcast_to(T_pc[:3, 3].astype(np.float32), dirs.shape)
            hits = self._part_scene.run(np.ascontiguousarray(org), np.ascontiguousarray(dirs), query="OCCLUDED")
            out[k] = n_vis + int(np.count_nonzero(np.asarray(hits) != -1))
        return out
