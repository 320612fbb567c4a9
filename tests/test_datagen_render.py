"""datagen.render and datagen.sensor: known answers from a hand-built rod under a
camera looking straight down."""

from __future__ import annotations

import os

import embreex  # noqa: F401
import numpy as np
import pytest
import trimesh  # a hard dependency, like embreex: missing, the tests fail, never skip

from funcbin.labels import taxonomy
from funcbin.labels.part import Hole, Part, Region

THICK = 0.01  # ring thickness, m
R_BIG = (0.015, 0.03)  # big end ring: hole radius, outer radius
R_SMALL = (0.01, 0.02)
X_SMALL = 0.12  # small end centre on the part x axis
BAR_TOP = 0.003  # bar top in the part frame (rings' top at THICK / 2)
F_PX = 600.0
CAM_Z = 0.6
W, H = 640, 480
K = np.array([[F_PX, 0, 320.0], [0, F_PX, 240.0], [0, 0, 1.0]])
FLOOR = [(np.array([0.0, 0.0, -0.025]), np.array([0.3, 0.3, 0.025]))]


def make_part(sections: int = 128) -> Part:
    """A flat connecting rod: two rings (big and small end) joined by a lower bar.

    Part frame: big hole centred at the origin, axis +z, thickness THICK centred on z=0;
    the bar's top (BAR_TOP) lies below the rings' top so their labels never tie.
    """
    big = trimesh.creation.annulus(r_min=R_BIG[0], r_max=R_BIG[1], height=THICK, sections=sections)
    small = trimesh.creation.annulus(r_min=R_SMALL[0], r_max=R_SMALL[1], height=THICK, sections=sections)
    small.apply_translation([X_SMALL, 0, 0])
    bar = trimesh.creation.box(extents=[0.108 - 0.02, 0.02, BAR_TOP + THICK / 2])
    bar.apply_translation([(0.108 + 0.02) / 2, 0, (BAR_TOP - THICK / 2) / 2])
    meshes, regs = [bar, big, small], [0, 1, 3]
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes])
    mesh = trimesh.Trimesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offs, strict=False)]),
        process=False,
    )
    vr = np.concatenate([np.full(len(m.vertices), r) for m, r in zip(meshes, regs, strict=True)])
    hb = Hole([0, 0, 0], [0, 0, 1], 2 * R_BIG[0], THICK)
    hs = Hole([X_SMALL, 0, 0], [0, 0, 1], 2 * R_SMALL[0], THICK)
    regions = [
        Region(0, "bar", "grasping"),
        Region(1, "big_end_ring", "action_assist", "big_end", hb),
        Region(2, "big_end_hole", "action", "big_end", hb, 1),
        Region(3, "small_end_ring", "action_assist", "small_end", hs),
        Region(4, "small_end_hole", "action", "small_end", hs, 3),
    ]
    fn = np.array([taxonomy.function_id(r.function) for r in regions], np.uint8)[vr]
    return Part("test_rod", "connecting_rod", mesh, fn, vr, regions, {})


def down_camera(z: float = CAM_Z, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    """T_world_cam of a camera at (x, y, z) looking straight down (image x = world x)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, z]
    return T


def flat_pose(x: float, y: float, z: float = THICK / 2, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, z]
    return T


def pixel_centres():
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return u, v


@pytest.fixture(scope="module")
def part():
    return make_part()


@pytest.fixture(scope="module")
def flat(part):
    from funcbin.datagen.render import Renderer

    r = Renderer(part, FLOOR)
    pose = flat_pose(-0.05, 0.02)
    return r, pose, r.render({1: pose}, K, down_camera(), W, H)


def test_depth_is_the_analytic_top_face_distance(flat):
    _, pose, m = flat
    u, v = pixel_centres()
    x = (u - 320) / F_PX * (CAM_Z - THICK)  # world x of the ray at the rings' top plane
    y = -(v - 240) / F_PX * (CAM_Z - THICK)
    r_big = np.hypot(x - pose[0, 3], y - pose[1, 3])
    # 1 px inside the polygonal ring edges: top face at z = THICK
    on_ring = (r_big > R_BIG[0] + 0.0015) & (r_big < R_BIG[1] * np.cos(np.pi / 128) - 0.0015)
    assert on_ring.sum() > 1500
    np.testing.assert_allclose(m["depth_m"][on_ring], CAM_Z - THICK, atol=2e-6)
    assert np.all(m["instance"][on_ring] == 1)
    # floor far from the part: depth CAM_Z; bar top: CAM_Z - (THICK/2 + BAR_TOP)
    far = np.hypot(x - pose[0, 3] - 0.05, y - pose[1, 3]) > 0.2
    np.testing.assert_allclose(m["depth_m"][far & (m["depth_m"] > 0)], CAM_Z, atol=2e-6)
    assert np.all(m["instance"][far] == 0) and np.all(m["function"][far] == 0)
    bar = m["region"] == 1
    assert bar.sum() > 1000
    np.testing.assert_allclose(m["depth_m"][bar], CAM_Z - THICK / 2 - BAR_TOP, atol=2e-6)
    # top faces look straight at the camera
    np.testing.assert_allclose(m["normal_cam"][on_ring], [[0, 0, -1]] * int(on_ring.sum()), atol=1e-6)
    assert m["depth_m"].dtype == np.float32 and m["instance"].dtype == np.uint16


def test_hole_pixels_form_a_disk_of_the_projected_radius(flat):
    _, pose, m = flat
    u, v = pixel_centres()
    for reg_id, (r_hole, cx_part) in ((2, (R_BIG[0], 0.0)), (4, (R_SMALL[0], X_SMALL))):
        z = CAM_Z - THICK  # the ring face nearer the camera
        uc = 320 + F_PX * (pose[0, 3] + cx_part) / z
        vc = 240 - F_PX * pose[1, 3] / z
        r_px = r_hole * F_PX / z  # = diameter_m * f / z / 2
        dist = np.hypot(u - uc, v - vc)
        got = m["hole"] == 1
        mine = got & (m["hole_region"] == reg_id + 1)
        # nothing outside the disk; everything 1.5 px inside its rim (the rim loses a
        # sliver where oblique rays meet the bore wall, which the camera sees as ring)
        assert not np.any(mine & (dist > r_px + 1e-9))
        assert np.all(mine[dist < r_px - 1.5])
        assert abs(mine.sum() - np.pi * r_px**2) < 2 * np.pi * r_px
        assert np.all(m["instance"][mine] == 0)  # they see the floor
    assert set(np.unique(m["hole_region"][got])) == {3, 5}


def test_function_and_region_maps_equal_the_face_labels(flat, part):
    r, pose, m = flat
    # an independent ray cast (trimesh) of the same pixels, face -> label by hand
    world = part.mesh.copy()
    world.apply_transform(pose)
    floor = trimesh.creation.box(extents=2 * FLOOR[0][1])
    floor.apply_translation(FLOOR[0][0])
    both = trimesh.util.concatenate([world, floor])
    rng = np.random.default_rng(0)
    u = rng.integers(0, W, 4000)
    v = rng.integers(0, H, 4000)
    d = np.stack([(u + 0.5 - 320) / F_PX, -(v + 0.5 - 240) / F_PX, -np.ones(len(u))], 1)
    o = np.tile([0.0, 0.0, CAM_Z], (len(u), 1))
    tri = both.ray.intersects_first(o, d)
    face_region = part.face_region
    F = len(part.mesh.faces)
    on_part = (tri >= 0) & (tri < F)
    want_region = np.where(on_part, face_region[np.clip(tri, 0, F - 1)] + 1, 0)
    cat = np.array([taxonomy.category_id("connecting_rod", g.function, g.region_class) for g in part.regions])
    want_fn = np.where(on_part, cat[face_region[np.clip(tri, 0, F - 1)]], 0)
    # rays grazing a triangle edge may pick either neighbour: allow a handful
    assert np.mean(m["region"][v, u] == want_region) > 0.998
    assert np.mean(m["function"][v, u] == want_fn) > 0.998
    assert np.mean(m["instance"][v, u] == on_part) > 0.998
    assert set(np.unique(m["function"])) == {0, 1, 4, 5}  # grasping, both assist rings


def test_silhouette_counts_occluded_pixels(part):
    from funcbin.datagen.render import Renderer

    r = Renderer(part, FLOOR)
    below = flat_pose(-0.05, 0.0)
    above = flat_pose(-0.02, 0.01, z=THICK * 1.5 + 1e-4, yaw=0.4)
    alone = r.render({1: below}, K, down_camera(), W, H)
    pile = r.render({1: below, 2: above}, K, down_camera(), W, H)
    n_alone = int(np.count_nonzero(alone["instance"] == 1))
    assert alone["silhouette_px"] == {1: n_alone}
    n_vis = int(np.count_nonzero(pile["instance"] == 1))
    assert n_vis < n_alone - 300  # really occluded
    assert pile["silhouette_px"][1] == n_alone
    assert pile["silhouette_px"][2] == int(np.count_nonzero(pile["instance"] == 2))
    # several views of one pile reuse the scene
    key = r._scene_key
    r.render({1: below, 2: above}, K, down_camera(x=0.05), W, H)
    assert r._scene_key is key


def test_hole_covered_by_another_part_is_not_seen_through(part):
    from funcbin.datagen.render import Renderer

    r = Renderer(part, FLOOR)
    below = flat_pose(0.0, 0.0)
    # the second rod's big ring lies centred over the first one's small hole, a bit higher
    above = flat_pose(X_SMALL, 0.0, z=THICK * 1.5 + 1e-4)
    m = r.render({1: below, 2: above}, K, down_camera(), W, H)
    # part 1's small hole sees part 2's ring or looks through part 2's big hole too;
    # where it looks through both, the nearer hole (part 2's) wins
    small1 = (m["hole"] == 1) & (m["hole_region"] == 5)
    assert not small1.any()
    assert np.count_nonzero((m["hole"] == 2) & (m["hole_region"] == 3)) > 200
    # part 1's big hole is still open
    assert np.count_nonzero((m["hole"] == 1) & (m["hole_region"] == 3)) > 500


def test_tilted_view_keeps_labels_consistent(part):
    """A camera off to the side: hole pixels never show the holed part itself and every
    visible part pixel carries a region and a function."""
    from funcbin.datagen.render import Renderer

    r = Renderer(part, FLOOR)
    a = 0.5
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, -np.cos(a), -np.sin(a)], [0, np.sin(a), -np.cos(a)]])
    T[:3, 3] = [0.0, 0.6 * np.sin(a), 0.6 * np.cos(a)]
    m = r.render({1: flat_pose(-0.05, 0.0)}, K, T, W, H)
    seen = m["instance"] > 0
    assert seen.sum() > 2000
    assert np.all(m["region"][seen] > 0) and np.all(m["function"][seen] > 0)
    assert np.all(m["instance"][m["hole"] == 1] != 1)
    assert np.count_nonzero(m["hole"] == 1) > 200
    n = np.linalg.norm(m["normal_cam"][seen], axis=1)
    np.testing.assert_allclose(n, 1.0, atol=1e-5)


# -- sensor model ---------------------------------------------------------------


def _plane(h=120, w=160, z=0.8):
    depth = np.full((h, w), z, np.float32)
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = -1.0
    return depth, normal


def test_sensor_off_is_the_exact_ground_truth(flat):
    from funcbin.datagen.sensor import SensorConfig, apply

    _, _, m = flat
    before = m["depth_m"].copy()
    out = apply(m["depth_m"], m["normal_cam"], SensorConfig(), np.random.default_rng(0))
    assert out.dtype == np.float32 and out.tobytes() == before.tobytes()
    assert m["depth_m"].tobytes() == before.tobytes()  # input untouched


def test_sensor_noise_grows_with_distance_as_configured():
    from funcbin.datagen.sensor import SensorConfig, apply

    cfg = SensorConfig(enabled=True, noise_a_m=0.0005, noise_b_per_m=0.002, quant_step_m=0.0,
                       grazing_deg=90.0, edge_width_px=0)
    stds = []
    for z in (0.5, 1.0, 2.0):
        depth, normal = _plane(z=z)
        out = apply(depth, normal, cfg, np.random.default_rng([7, 1]))
        err = out.astype(np.float64) - z
        stds.append(err.std())
        want = 0.0005 + 0.002 * z * z
        assert abs(err.std() - want) < 0.05 * want
        assert abs(err.mean()) < 0.05 * want
    assert stds[0] < stds[1] < stds[2]
    depth, normal = _plane()
    a = apply(depth, normal, cfg, np.random.default_rng([7, 1]))
    b = apply(depth, normal, cfg, np.random.default_rng([7, 1]))
    assert a.tobytes() == b.tobytes()  # the scene's rng is the only randomness


def test_sensor_quantises_to_its_step():
    from funcbin.datagen.sensor import SensorConfig, apply

    depth, normal = _plane(z=0.8123)
    cfg = SensorConfig(enabled=True, noise_a_m=0.002, noise_b_per_m=0.0, quant_step_m=0.0025,
                       grazing_deg=90.0, edge_width_px=0)
    out = apply(depth, normal, cfg, np.random.default_rng(3)).astype(np.float64)
    steps = out / 0.0025
    np.testing.assert_allclose(steps, np.rint(steps), atol=1e-3)
    assert len(np.unique(out)) > 3  # noise still spreads over several steps


def test_sensor_drops_grazing_and_edge_pixels():
    from funcbin.datagen.sensor import SensorConfig, apply

    depth, normal = _plane(h=100, w=100, z=0.8)
    depth[:, 50:] = 0.7  # a 10 cm step at column 50
    tilt = np.deg2rad(85.0)
    normal[:40, :20] = [0.0, np.sin(tilt), -np.cos(tilt)]  # 85 deg from the optical axis
    tilt = np.deg2rad(60.0)
    normal[60:, :20] = [0.0, np.sin(tilt), -np.cos(tilt)]
    K_ = np.array([[5000.0, 0, 50], [0, 5000.0, 50], [0, 0, 1]])  # nearly parallel rays
    cfg = SensorConfig(enabled=True, noise_a_m=0.0, noise_b_per_m=0.0, quant_step_m=0.0,
                       grazing_deg=80.0, edge_jump_m=0.01, edge_width_px=2)
    out = apply(depth, normal, cfg, np.random.default_rng(0), K=K_)
    assert np.all(out[:40, :20] == 0)  # grazing
    np.testing.assert_array_equal(out[60:, :20], np.float32(0.8))  # 60 deg is still seen
    # a band 2 px each side of the step goes missing, nothing else does
    assert np.all(out[:, 48:52] == 0)
    np.testing.assert_array_equal(out[40:60, 20:48], np.float32(0.8))
    np.testing.assert_array_equal(out[:, 52:], np.float32(0.7))


def test_sensor_config_names_the_bad_key():
    from funcbin.datagen.sensor import SensorConfig

    for kw, key in (({"noise_a_m": -1.0}, "sensor.noise_a_m"), ({"grazing_deg": 120.0}, "sensor.grazing_deg"),
                    ({"edge_width_px": -1}, "sensor.edge_width_px"), ({"quant_step_m": 1.0}, "sensor.quant_step_m")):
        with pytest.raises(ValueError, match=key):
            SensorConfig(**kw)


def test_bin_walls_match_an_independent_ray_cast(part):
    """Floor and walls of a bin seen obliquely: depth and normals equal trimesh's ray cast."""
    from funcbin.datagen.render import Renderer

    hx, hy, t, hw = 0.2, 0.15, 0.03, 0.1
    boxes = [
        (np.array([0.0, 0.0, -0.025]), np.array([hx + t, hy + t, 0.025])),
        (np.array([-(hx + t / 2), 0.0, hw / 2]), np.array([t / 2, hy + t, hw / 2])),
        (np.array([hx + t / 2, 0.0, hw / 2]), np.array([t / 2, hy + t, hw / 2])),
        (np.array([0.0, -(hy + t / 2), hw / 2]), np.array([hx, t / 2, hw / 2])),
        (np.array([0.0, hy + t / 2, hw / 2]), np.array([hx, t / 2, hw / 2])),
    ]
    r = Renderer(part, boxes)
    a = 0.6  # tilted about x, off to +y: the far wall's inner face and tops are in view
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, -np.cos(a), np.sin(a)], [0, -np.sin(a), -np.cos(a)]])
    T[:3, 3] = [0.03, -0.35, 0.45]
    m = r.render({1: flat_pose(0.0, 0.0)}, K, T, W, H)
    meshes = []
    for c, h in boxes:
        b = trimesh.creation.box(extents=2 * h)
        b.apply_translation(c)
        meshes.append(b)
    rod = part.mesh.copy()
    rod.apply_transform(flat_pose(0.0, 0.0))
    scene = trimesh.util.concatenate(meshes + [rod])
    rng = np.random.default_rng(2)
    u = rng.integers(0, W, 3000)
    v = rng.integers(0, H, 3000)
    d_cam = np.stack([(u + 0.5 - 320) / F_PX, (v + 0.5 - 240) / F_PX, np.ones(len(u))], 1)
    d = d_cam @ T[:3, :3].T
    tri = scene.ray.intersects_first(np.tile(T[:3, 3], (len(u), 1)), d)
    hit = tri >= 0
    # depth of the first hit along the camera axis, by plane intersection with its face
    n = scene.face_normals[tri[hit]]
    p0 = scene.triangles[tri[hit], 0]
    s = np.einsum("ij,ij->i", n, p0 - T[:3, 3]) / np.einsum("ij,ij->i", n, d[hit])
    got = m["depth_m"][v, u]
    assert np.mean(got[~hit] == 0) > 0.99
    close = np.abs(got[hit] - s) < 1e-5
    assert np.mean(close) > 0.995  # all but rays grazing an edge
    n_cam = n @ T[:3, :3]
    n_cam *= -np.sign(np.einsum("ij,ij->i", n_cam, d_cam[hit]))[:, None]
    agree = np.all(np.abs(m["normal_cam"][v, u][hit] - n_cam) < 1e-4, axis=1)
    assert np.mean(agree[close]) > 0.995
    walls = (tri[hit] >= 12) & (tri[hit] < 60)
    assert walls.sum() > 100  # the walls are really in view
    assert np.all(m["instance"][v[hit], u[hit]][tri[hit] < 60] == 0)


def test_built_in_rod_lying_flat_has_exact_depth_labels_and_hole_disks():
    """labels/parts/rod_A.ply, the built-in rod: ring top depth, ring category and both
    hole disks (radius diameter_m * f / z / 2 about the projected hole centre)."""
    from funcbin import labels
    from funcbin.datagen.render import Renderer

    path = os.path.join(os.path.dirname(__file__), "..", "labels", "parts", "rod_A.ply")
    if not os.path.exists(path):
        pytest.skip("built-in parts not made yet (funcbin parts make)")
    rod = labels.load_part(path)
    assert len(rod.holes) == 2
    lo, hi = rod.mesh.bounds
    pose = flat_pose(0.01, -0.02, z=-lo[2])
    m = Renderer(rod, FLOOR).render({3: pose}, K, down_camera(), W, H)
    top = hi[2] - lo[2]
    u, v = pixel_centres()
    for h in rod.holes:
        z = CAM_Z - top
        c = pose[:3, :3] @ h.hole.centre + pose[:3, 3]
        uc, vc = 320 + F_PX * c[0] / z, 240 - F_PX * c[1] / z
        r_px = h.hole.diameter_m / 2 * F_PX / z
        dist = np.hypot(u - uc, v - vc)
        mine = (m["hole"] == 3) & (m["hole_region"] == h.id + 1)
        assert not np.any(mine & (dist > r_px + 0.5))
        assert np.all(mine[dist < r_px - 2.0])
        # just outside the hole: the ring's top face, its action-assist category
        ring = rod.regions[h.parent]
        band = (dist > r_px + 2.0) & (dist < r_px + 3.0)
        assert np.all(m["region"][band] == ring.id + 1)
        assert np.all(m["function"][band] == taxonomy.category_id(rod.family, ring.function, ring.region_class))
        np.testing.assert_allclose(m["depth_m"][band], CAM_Z - top, atol=1e-5)
    assert set(np.unique(m["instance"])) == {0, 3}


def test_same_poses_and_camera_give_the_same_bytes(part):
    """Fresh renderers and a renderer that rendered another pile in between agree byte
    for byte (datasets must be reproducible)."""
    from funcbin.datagen.render import Renderer

    a = {1: flat_pose(-0.05, 0.0), 2: flat_pose(0.0, 0.02, z=THICK * 1.5 + 1e-4, yaw=1.0)}
    b = {4: flat_pose(0.02, -0.03, yaw=0.3)}
    keys = ("depth_m", "instance", "function", "region", "hole", "hole_region", "normal_cam")

    def digest(m):
        return [m[k].tobytes() for k in keys] + [sorted(m["silhouette_px"].items())]

    r1, r2 = Renderer(part, FLOOR), Renderer(part, FLOOR)
    first = digest(r1.render(a, K, down_camera(), W, H))
    r1.render(b, K, down_camera(), W, H)
    assert digest(r1.render(a, K, down_camera(), W, H)) == first
    assert digest(r2.render(a, K, down_camera(), W, H)) == first
