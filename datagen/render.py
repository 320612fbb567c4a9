"""Exact label rendering of a settled pile by ray casting (Embree via embreex).

One ray per pixel through (u + 0.5, v + 0.5) (CONTRACTS.md conventions), with direction
``((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1)`` in the camera frame, not normalised,
so the ray parameter *is* the depth along the camera axis.

Parts: every part of one pose set goes into one Embree geometry (faces concatenated),
built once per pose set and reused for every view of it. A hit's ``primID`` gives the
part instance, the region (``Part.face_region``) and the COCO function category by one
array lookup, so the label maps are exact from the mesh labels. Rays are cast only over
the union of the parts' image bounding boxes.

Bin: axis-aligned boxes, cast analytically face by face (faces turned towards the
camera, each over its image bounding box); the nearer of bin and part hit wins.

Silhouettes (the pixels a part would cover if nothing occluded it) are re-cast against
a fixed scene of the part in its own frame, only for the pixels of the part's box that
a nearer surface might hide.
"""

from __future__ import annotations

import logging

import numpy as np

from funcbin.labels import taxonomy

log = logging.getLogger(__name__)

_MISS = 1e30  # embree leaves tfar at ~1e37 where nothing is hit
_HOLE_EPS_M = 1e-6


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


def _perpendicular_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing unit ``a`` (3,) to an orthonormal basis."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - a * float(helper @ a)
    e1 /= np.sqrt(float(e1 @ e1))
    e2 = np.array([a[1] * e1[2] - a[2] * e1[1], a[2] * e1[0] - a[0] * e1[2], a[0] * e1[1] - a[1] * e1[0]])
    return e1, e2


class Renderer:
    """Renders depth and exact label maps of piles of one part type in a bin.

    part : labels.Part (mesh in metres, part frame)
    bin_boxes : list of ``(centre (3,), half_extents (3,))`` world-frame boxes (metres);
        they render as instance 0 with no function or region.
    """

    def __init__(self, part, bin_boxes):
        import embreex.rtcore as rtcore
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
        # hole action regions (no faces; a Hole in the part frame)
        self.holes = [r for r in part.regions if r.function == "action" and r.hole is not None]
        self.bin_boxes = [
            (np.asarray(c, dtype=np.float64).reshape(3), np.asarray(h, dtype=np.float64).reshape(3))
            for c, h in bin_boxes
        ]
        if any(np.any(h <= 0) for _, h in self.bin_boxes):
            raise ValueError("bin boxes need positive half extents")
        # one Embree device for every scene of this renderer (a device per scene is the default)
        self._device = rtcore.EmbreeDevice()
        # fixed scene of the part in its own frame, for silhouettes
        self._part_scene = rtcore_scene.EmbreeScene(self._device)
        TriangleMesh(scene=self._part_scene, vertices=self.vertices.astype(np.float32), indices=self.faces)
        self._scene = None
        self._scene_key = None
        self._ids = np.zeros(0, dtype=np.uint16)
        self._poses: dict[int, np.ndarray] = {}
        self._rays_key = None
        self._rays = None

    # -- scene -----------------------------------------------------------------
    def set_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Build the Embree scene of the parts at ``poses`` {k >= 1: (4, 4) T_world_part}.

        A no-op when the poses equal the last ones, so several views of one pile share it.
        """
        ids = sorted(int(k) for k in poses)
        mats = [np.asarray(poses[k], dtype=np.float64).reshape(4, 4) for k in ids]
        key = (tuple(ids), b"".join(m.tobytes() for m in mats))
        if key == self._scene_key:
            return
        if any(k < 1 or k > 65535 for k in ids):
            raise ValueError("part ids must be 1..65535 (0 is the bin/floor)")
        self._scene = None
        n_rows = len(ids) * self.n_faces
        if ids:
            # all parts in one geometry: primID p is face p % F of the p // F-th part
            vw = np.concatenate([self.vertices @ m[:3, :3].T + m[:3, 3] for m in mats])
            fw = np.concatenate([self.faces + i * len(self.vertices) for i in range(len(ids))])
            self._scene = self._rtcore_scene.EmbreeScene(self._device)
            self._TriangleMesh(scene=self._scene, vertices=vw.astype(np.float32), indices=fw.astype(np.int32))
            tri = vw[fw]
            self._tri_centroid = tri.mean(axis=1)
            nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            ln = np.linalg.norm(nrm, axis=1, keepdims=True)
            self._tri_normal = np.where(ln > 0, nrm / np.maximum(ln, 1e-300), 0.0)
        # label tables indexed by primID; the last row is "no part"
        self._lut_instance = np.zeros(n_rows + 1, dtype=np.uint16)
        self._lut_function = np.zeros(n_rows + 1, dtype=np.uint8)
        self._lut_region = np.zeros(n_rows + 1, dtype=np.uint8)
        self._lut_instance[:n_rows] = np.repeat(np.asarray(ids, dtype=np.uint16), self.n_faces)
        self._lut_function[:n_rows] = np.tile(self.face_category, len(ids))
        self._lut_region[:n_rows] = np.tile(self.face_region1, len(ids))
        self._scene_key = key
        self._ids = np.asarray(ids, dtype=np.uint16)
        self._poses = dict(zip(ids, mats, strict=True))

    def _camera_rays(self, K, width, height) -> np.ndarray:
        key = (np.asarray(K, dtype=np.float64).tobytes(), int(width), int(height))
        if key != self._rays_key:
            self._rays = camera_rays(K, width, height)
            self._rays_key = key
        return self._rays

    def _render_bin(self, o, a_u, b_v, K, T_cam_world, width, height):
        """Exact ray casting of the axis-aligned bin boxes, face by face.

        Only the faces turned towards the camera, each only over its image bounding box.
        Returns depth (H, W) float32 (inf = no hit) and camera-frame normals (H, W, 3).
        """
        depth = np.full((height, width), np.inf, dtype=np.float32)
        normal = np.zeros((height, width, 3), dtype=np.float32)
        R_cw, t_cw = T_cam_world[:3, :3], T_cam_world[:3, 3]
        a_u, b_v = a_u.astype(np.float32), b_v.astype(np.float32)
        for c, h in self.bin_boxes:
            lo, hi = c - h, c + h
            for ax in range(3):
                for side in (-1.0, 1.0):
                    plane = c[ax] + side * h[ax]
                    if side * (o[ax] - plane) <= 0:
                        continue  # the face looks away from the camera
                    b1, b2 = [i for i in range(3) if i != ax]
                    corners = np.empty((4, 3))
                    corners[:, ax] = plane
                    corners[:, b1] = [lo[b1], hi[b1], hi[b1], lo[b1]]
                    corners[:, b2] = [lo[b2], lo[b2], hi[b2], hi[b2]]
                    pc = corners @ R_cw.T + t_cw
                    if np.all(pc[:, 2] <= 0):
                        continue
                    if np.any(pc[:, 2] <= 1e-9):
                        box = (0, 0, width, height)
                    else:
                        uv = pc[:, :2] / pc[:, 2:3] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
                        box = _bbox_of_points(uv, width, height)
                        if box is None:
                            continue
                    u0, v0, u1, v1 = box
                    # ray direction components are separable: b_v[v] + a_u[u]
                    bv, au = b_v[v0:v1], a_u[u0:u1]
                    with np.errstate(divide="ignore", invalid="ignore"):
                        t = (np.float32(plane - o[ax])) / (bv[:, ax, None] + au[None, :, ax])
                    p1 = np.float32(o[b1]) + t * (bv[:, b1, None] + au[None, :, b1])
                    p2 = np.float32(o[b2]) + t * (bv[:, b2, None] + au[None, :, b2])
                    zb = depth[v0:v1, u0:u1]
                    sel = (t > 0) & (t < zb)
                    sel &= (p1 >= lo[b1]) & (p1 <= hi[b1])
                    sel &= (p2 >= lo[b2]) & (p2 <= hi[b2])
                    zb[sel] = t[sel]
                    normal[v0:v1, u0:u1][sel] = side * R_cw[:, ax]
        return depth, normal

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
        T_cam_world = np.linalg.inv(T)
        # world ray directions are separable in u and v: R @ (x_u, y_v, 1); with the
        # camera-frame z = 1 the ray parameter is the depth along the camera axis
        x = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
        y = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
        a_u = x[:, None] * R[:, 0]
        b_v = y[:, None] * R[:, 1] + R[:, 2]
        depth, normal = self._render_bin(t, a_u, b_v, K, T_cam_world, width, height)
        shape = (height, width)
        instance = np.zeros(shape, dtype=np.uint16)
        function = np.zeros(shape, dtype=np.uint8)
        region = np.zeros(shape, dtype=np.uint8)

        # parts: Embree rays only over the union of the parts' projected convex hulls
        cover, cam_vertices, boxes = self._cover(K, T_cam_world, width, height)
        idx = np.flatnonzero(cover)
        if self._scene is not None and len(idx):
            self._cast(idx, t, R, a_u, b_v, width, depth, normal, instance, function, region)

        maps = {
            "depth_m": np.where(np.isfinite(depth), depth, 0.0).astype(np.float32),
            "instance": instance,
            "function": function,
            "region": region,
            "normal_cam": normal,
        }
        d_cam = self._camera_rays(K, width, height).reshape(height, width, 3)
        hole, hole_region = self._holes(maps, K, T_cam_world, d_cam)
        maps["hole"] = hole
        maps["hole_region"] = hole_region
        maps["silhouette_px"] = self._silhouettes(maps, cam_vertices, boxes, T_cam_world, d_cam)
        return maps

    def _cover(self, K, T_cam_world, width: int, height: int):
        """(pixels the parts may cover, camera-frame vertices per part, image boxes per
        part): the parts' projected convex hulls, filled by OpenCV at 1/16 px, then grown
        by a pixel so the cover is conservative."""
        import cv2

        cam_vertices = {}
        boxes = {}
        cover = np.zeros((height, width), dtype=np.uint8)
        for k, T_wp in self._poses.items():
            T_cp = T_cam_world @ T_wp
            pc = self.vertices @ T_cp[:3, :3].T + T_cp[:3, 3]
            cam_vertices[k] = pc
            if pc[:, 2].max() <= 1e-9:
                boxes[k] = None
            elif pc[:, 2].min() <= 1e-9:
                boxes[k] = (0, 0, width, height)  # straddles the camera plane
                cover[:] = 1
            else:
                uv = pc[:, :2] / pc[:, 2:3] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
                boxes[k] = _bbox_of_points(uv, width, height)
                box = boxes[k]
                if box is None:
                    continue
                if np.abs(uv).max() > 8 * max(width, height):  # keep OpenCV's fixed point in range
                    cover[box[1]:box[3], box[0]:box[2]] = 1
                else:
                    hull = cv2.convexHull(uv.astype(np.float32))
                    cv2.fillConvexPoly(cover, np.rint((hull - 0.5) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        return cv2.dilate(cover, np.ones((3, 3), np.uint8)).astype(bool), cam_vertices, boxes

    def _cast(self, idx, t, R, a_u, b_v, width, depth, normal, instance, function, region) -> None:
        """Embree rays through the flat pixel indices ``idx``; the nearer part hits are
        written into the maps in place."""
        vv, uu = np.divmod(idx, width)
        dirs = (b_v[vv] + a_u[uu]).astype(np.float32)
        org = np.empty((len(idx), 3), dtype=np.float32)
        org[:] = t.astype(np.float32)
        out = self._scene.run(org, dirs, output=1)
        prim = out["primID"]
        tfar = out["tfar"].astype(np.float64)
        flat_depth = depth.reshape(-1)
        hit = (prim >= 0) & (tfar < _MISS) & (tfar < flat_depth[idx])
        px = idx[hit]
        row = prim[hit]
        flat_depth[px] = tfar[hit]
        instance.reshape(-1)[px] = self._lut_instance[row]
        function.reshape(-1)[px] = self._lut_function[row]
        region.reshape(-1)[px] = self._lut_region[row]
        # a triangle is flat: n . ray has one sign for every ray from the camera centre
        n_cam = self._tri_normal[row] @ R
        c_cam = (self._tri_centroid[row] - t) @ R
        n_cam[np.einsum("ij,ij->i", n_cam, c_cam) > 0] *= -1.0
        normal.reshape(-1, 3)[px] = n_cam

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
                e1, e2 = _perpendicular_basis(a)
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

    def _silhouettes(self, maps, cam_vertices, boxes, T_cam_world, d_cam) -> dict[int, int]:
        """Pixels each part would cover alone: its visible pixels plus those of its image
        bbox where a nearer surface was hit before the part's farthest point, re-cast
        against the part alone (in its own frame)."""
        depth = maps["depth_m"]
        instance = maps["instance"]
        visible = np.bincount(instance.ravel(), minlength=int(self._ids.max(initial=0)) + 1)
        out: dict[int, int] = {}
        for k, T_wp in self._poses.items():
            n_vis = int(visible[k])
            out[k] = n_vis
            box = boxes[k]
            if box is None:
                continue
            u0, v0, u1, v1 = box
            dz = depth[v0:v1, u0:u1]
            cand = (instance[v0:v1, u0:u1] != k) & (dz > 0) & (dz < cam_vertices[k][:, 2].max())
            if not cand.any():
                continue
            T_pc = np.linalg.inv(T_cam_world @ T_wp)
            dirs = (d_cam[v0:v1, u0:u1][cand] @ T_pc[:3, :3].T).astype(np.float32)
            org = np.empty(dirs.shape, dtype=np.float32)
            org[:] = T_pc[:3, 3].astype(np.float32)
            hits = self._part_scene.run(org, dirs, query="OCCLUDED")
            out[k] = n_vis + int(np.count_nonzero(np.asarray(hits) != -1))
        return out
