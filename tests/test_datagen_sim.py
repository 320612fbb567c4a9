"""datagen physics side: bin geometry, hole-keeping decomposition, pybullet bodies, faults,
and the ground truth of a rod lying flat."""

import numpy as np
import pytest

from funcbin import labels
from funcbin.datagen import decompose, physics, scene

RODS = ["rod_A", "rod_B", "rod_C", "rod_D"]


@pytest.fixture(scope="module")
def parts():
    return {n: labels.load_part(f"labels/parts/{n}.ply") for n in RODS}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("collision")


def test_bin_boxes_floor_at_zero_and_walls_at_inner_size():
    boxes = scene.bin_boxes((0.4, 0.3), 0.12, 0.05, 0.05)
    lo = np.array([c - h for c, h in boxes])
    hi = np.array([c + h for c, h in boxes])
    assert hi[0, 2] == pytest.approx(0.0) and lo[0, 2] == pytest.approx(-0.05)
    # inner faces of the walls bound the 40 x 30 cm floor; walls 12 cm high, 5 cm thick
    assert hi[1, 0] == pytest.approx(-0.2) and lo[2, 0] == pytest.approx(0.2)
    assert hi[3, 1] == pytest.approx(-0.15) and lo[4, 1] == pytest.approx(0.15)
    assert np.allclose(hi[1:, 2], 0.12) and np.allclose(lo[1:, 2], 0.0)
    assert np.allclose(hi[1:, :2] - lo[1:, :2], [[0.05, 0.4], [0.05, 0.4], [0.4, 0.05], [0.4, 0.05]])
    # no two boxes overlap in volume
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            overlap = np.minimum(hi[i], hi[j]) - np.maximum(lo[i], lo[j])
            assert np.any(overlap <= 1e-12)


@pytest.mark.parametrize("name", RODS)
def test_decomposition_keeps_holes_open(parts, cache, name):
    part = parts[name]
    path = decompose.collision_obj(part, cache, method="regions", sectors=8)
    hulls = decompose.read_obj_hulls(path)
    assert len(hulls) == 17  # bar + 2 rings x 8 wedges: more than pybullet's 16-shape array limit
    cover = decompose.hole_coverage(part, hulls)
    assert set(cover) == {"big_end_hole", "small_end_hole"}
    assert max(cover.values()) == 0.0
    # the hulls stay within the part: they add < 1 % volume outside the mesh
    assert decompose.excess_volume(part, hulls) < 0.01
    # the rest of the part is covered: every mesh vertex but those of the bore walls
    # (the wedges' chords stand off them by design) lies in or on some hull
    v = np.asarray(part.mesh.vertices)
    keep = np.ones(len(v), dtype=bool)
    for h in part.holes:
        rel = v - h.hole.centre
        radial = np.linalg.norm(rel - np.outer(rel @ h.hole.axis, h.hole.axis), axis=1)
        keep &= radial > h.hole.diameter_m / 2 / np.cos(np.pi / 8) + 1e-5
    assert keep.sum() > len(v) / 3
    assert decompose._inside_any(v[keep], hulls, tol=1e-6).all()


def test_a_face_wrapped_round_a_hole_is_cut_into_wedges_that_leave_it_open(cache):
    # the plate's face meets its ring in a half circle: one hull of the face fills half the
    # bore (the decomposition then fell back to CoACD's hulls, which bulge past the part's
    # sides); cut into wedges about the hole, the hulls are exact and the hole open
    part = labels.load_part("labels/parts/plate_A.ply")
    face = part.region("face")
    faces = np.asarray(part.mesh.faces)
    on_face = np.asarray(part.vertex_region)[faces[:, 0]] == face.id
    one_hull = part.mesh.vertices[np.unique(faces[on_face])]
    assert decompose.hole_coverage(part, [one_hull])["hole"] > 0.2
    hulls = decompose.read_obj_hulls(decompose.collision_obj(part, cache))  # method auto
    assert decompose.hole_coverage(part, hulls) == {"hole": 0.0}
    assert decompose.excess_volume(part, hulls) < 0.01
    lo, hi = np.asarray(part.mesh.bounds)
    assert all((h.min(0) >= lo - 1e-6).all() and (h.max(0) <= hi + 1e-6).all() for h in hulls)


def test_coarse_hulls_would_fill_the_hole(parts):
    # the measure can fail: one convex hull of the rod covers both holes completely
    part = parts["rod_B"]
    cover = decompose.hole_coverage(part, [part.mesh.convex_hull])
    assert min(cover.values()) == 1.0


def test_collision_obj_is_cached_by_content(parts, cache):
    part = parts["rod_A"]
    a = decompose.collision_obj(part, cache, method="regions", sectors=8)
    mtime = a.stat().st_mtime_ns
    assert decompose.collision_obj(part, cache, method="regions", sectors=8) == a
    assert a.stat().st_mtime_ns == mtime
    b = decompose.collision_obj(part, cache, method="regions", sectors=10)
    assert b != a and len(decompose.read_obj_hulls(b)) == 21


def test_another_release_of_a_hull_library_is_another_cache_file(parts, cache, monkeypatch):
    # the cache is shared under the home folder by every checkout and venv: hulls that another
    # coacd or trimesh cut must not be read back as this one's
    part = parts["rod_A"]
    a = decompose.collision_obj(part, cache, method="regions", sectors=8)
    assert set(decompose.library_versions()) == {"coacd", "trimesh", "numpy", "scipy"}
    monkeypatch.setattr(decompose, "library_versions", lambda: {"trimesh": "0.0.1"})
    b = decompose.collision_obj(part, cache, method="regions", sectors=8)
    assert b != a and "0.0.1" in b.read_text().splitlines()[0]


def _drop_over_shaft(obj_path, part, hole_xy):
    """Drop the rod flat with its big-end hole centred over a fixed 5 cm shaft narrower
    than the hole; return the rod's resting height (part origin z)."""
    big = part.region("big_end_hole").hole
    with physics.Sim() as sim:
        sim.add_boxes(scene.bin_boxes((0.4, 0.3), 0.12))
        p, c = sim.p, sim.client
        r = big.diameter_m / 2 - 0.006
        shaft = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=0.05, physicsClientId=c)
        p.createMultiBody(0, shaft, basePosition=[hole_xy[0], hole_xy[1], 0.025], physicsClientId=c)
        mass = physics.mass_properties(part)
        T = np.eye(4)
        T[:3, 3] = [hole_xy[0] - big.centre[0], hole_xy[1] - big.centre[1], 0.08]
        body = sim.add_part(obj_path, mass, T)
        sim.settle([body], max_steps=1200)
        return sim.pose(body)[2, 3]


def test_ring_goes_over_a_shaft_with_open_holes_and_not_with_filled_ones(parts, cache, tmp_path):
    part = parts["rod_B"]
    t = part.meta["thickness_m"]
    z_open = _drop_over_shaft(decompose.collision_obj(part, cache, method="regions", sectors=8), part, (0, 0))
    assert z_open == pytest.approx(t / 2, abs=0.001)  # on the floor, shaft through the hole
    filled = tmp_path / "filled.obj"
    filled.write_text(decompose.obj_text([part.mesh.convex_hull]))
    z_filled = _drop_over_shaft(filled, part, (0, 0))
    assert z_filled > t / 2 + 0.01  # held up by the shaft (on it or leaning off it)


def _drop_ring_over_standing_rod(obj_path, rod):
    """Rod 1 stands fixed on its big end (small end up, a post 18 cm tall); rod 2 is
    dropped flat with its big-end hole centred over it. Returns rod 2's big-hole centre
    (world) and the post's top height."""
    from funcbin.datagen.scene import pose_matrix

    big = rod.region("big_end_hole").hole
    lo, hi = rod.mesh.bounds
    R_up = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # part x -> world z
    with physics.Sim() as sim:
        sim.add_boxes(scene.bin_boxes((0.4, 0.3), 0.12))
        sim.add_part(obj_path, {"mass_kg": 0.0}, pose_matrix([0, 0, -lo[0] + 1e-4], R_up))
        top = hi[0] - lo[0]
        ring = sim.add_part(obj_path, physics.mass_properties(rod),
                            pose_matrix([-big.centre[0], 0, top + 0.02], np.eye(3)))
        sim.settle([ring], max_steps=1500)
        T = sim.pose(ring)
        c, a = T[:3, :3] @ big.centre + T[:3, 3], T[:3, :3] @ big.axis
        # where the post's axis (the world z axis) crosses the plane of the hole
        z = c[2] + (a[0] * c[0] + a[1] * c[1]) / a[2] if abs(a[2]) > 1e-6 else np.inf
        return float(np.linalg.norm(np.array([0.0, 0.0, z]) - c)), float(z), top


def _threaded(off_axis_m, z, top, r):
    return off_axis_m < r and z < top - 0.03  # the post goes through the hole, well down it


def test_a_ring_threads_over_another_rod(parts, cache, tmp_path):
    """The big-end ring of a rod B slides down around another rod B standing on end (its
    small end, 46 x 15 mm, fits through the 60 mm hole); with the holes filled by one
    convex hull it cannot."""
    rod = parts["rod_B"]
    r = rod.region("big_end_hole").hole.diameter_m / 2
    obj = decompose.collision_obj(rod, cache, method="regions", sectors=8)
    assert _threaded(*_drop_ring_over_standing_rod(obj, rod), r)
    filled = tmp_path / "filled.obj"
    filled.write_text(decompose.obj_text([rod.mesh.convex_hull]))
    assert not _threaded(*_drop_ring_over_standing_rod(filled, rod), r)


def test_pile_faults_name_the_reason(parts, cache):
    part = parts["rod_A"]
    obj = decompose.collision_obj(part, cache, method="regions", sectors=8)
    mass = physics.mass_properties(part)
    hv = np.asarray(part.mesh.convex_hull.vertices)
    t = part.meta["thickness_m"]

    def faults(*positions):
        with physics.Sim() as sim:
            sim.add_boxes(scene.bin_boxes((0.4, 0.3), 0.12))
            bodies = [sim.add_part(obj, mass, scene.pose_matrix(p, np.eye(3))) for p in positions]
            sim.p.performCollisionDetection(physicsClientId=sim.client)
            return physics.pile_faults(sim, bodies, hv, (0.4, 0.3), 0.12)

    assert faults([0, 0, t / 2 + 1e-4])[0] is None
    assert faults([0, 0, t / 2 - 0.004])[0] == "below_floor"
    assert faults([0.5, 0, t / 2])[0] == "left_bin"
    assert faults([0.16, 0, t / 2])[0] == "left_bin"  # inside the wall
    reason, fig = faults([0, 0, t / 2 + 1e-4], [0.01, 0.0, t / 2 + 1e-4 + t / 2])
    assert reason == "interpenetration" and fig["max_penetration_m"] > 0.002


def test_one_rod_lying_flat_action_point_is_the_hole_centre(tmp_path):
    """Scene with one rod: it settles flat, scene.json's hole centres sit at mid-thickness
    and agree within 1 mm with the centres back-projected from the hole pixels."""
    from funcbin.datagen.config import load_config
    from funcbin.datagen.io import load_frame, load_scene
    from funcbin.datagen.pipeline import generate

    cfg = load_config(None, {
        "scenes": 1, "parts": ["rod_B"], "parts_per_scene": [1, 1], "views_per_pile": 1, "picking_steps": 0,
        "drop": {"orientation": "flat", "max_tilt_deg": 0.0},
        "camera": {"jitter_m": 0.0, "target_jitter_m": 0.0},
        "splits": {"train": 1.0}, "physics": {"cache_dir": str(tmp_path / "cache")},
    })
    out = tmp_path / "ds"
    generate(cfg, out, progress=False)
    sj = load_scene(out, 0)
    part = labels.load_part("labels/parts/rod_B.ply")
    t = part.meta["thickness_m"]
    fr = load_frame(out, 0, 0)
    (rec,) = fr["frame"]["parts"]
    T = np.asarray(rec["T_world_part"])
    assert abs(T[2, 2]) > 0.9999  # flat (thickness axis vertical)
    K, T_wc = fr["K"], fr["T_world_cam"]
    assert {h["region"] for h in rec["holes"]} == {"big_end_hole", "small_end_hole"}
    for h in rec["holes"]:
        c_w = np.asarray(h["centre_world"])
        assert c_w[2] == pytest.approx(t / 2, abs=0.001)  # mid-thickness of a rod on the floor
        assert np.allclose(np.abs(h["axis_world"]), [0, 0, 1], atol=1e-3)
        # camera-frame record = world record seen from the camera
        c_c = np.linalg.inv(T_wc) @ np.append(c_w, 1)
        assert np.allclose(c_c[:3], h["centre_cam"], atol=1e-9)
        # back-project the centroid of the pixels seeing through this hole onto the plane
        # z = centre z: it must land on the recorded centre within 1 mm
        region = part.region(h["region"])
        ring = (fr["instance"] == 1) & (fr["region"] == region.parent + 1)
        holes = fr["hole"] == 1
        # the hole pixels of this hole: those nearer this hole's projection than the other's
        uv_c = K @ c_c[:3]
        uv_c = uv_c[:2] / uv_c[2]
        vv, uu = np.nonzero(holes)
        near = np.hypot(uu + 0.5 - uv_c[0], vv + 0.5 - uv_c[1]) < h["diameter_m"] / 2 * K[0, 0] / c_c[2] * 1.5
        assert near.sum() > 50 and ring.any()
        u, v = uu[near].mean() + 0.5, vv[near].mean() + 0.5
        ray = T_wc[:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        s = (c_w[2] - T_wc[2, 3]) / ray[2]
        p = T_wc[:3, 3] + s * ray
        assert np.linalg.norm(p[:2] - c_w[:2]) < 0.001
    assert sj["parts"][0]["id"] == 1


def test_rotation_quaternion_round_trip_including_half_turns():
    rng = np.random.default_rng(0)
    rots = [scene.random_rotation(rng) for _ in range(200)]
    rots += [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for R in rots:
        q = scene.matrix_to_quat(R)
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        assert np.allclose(scene.quat_to_matrix(q), R, atol=1e-12)
    # a quarter turn about z is (0, 0, sin 45, cos 45)
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.allclose(scene.matrix_to_quat(Rz), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_look_at_camera_sees_target_on_its_axis():
    T = scene.look_at([0.1, 0.0, 0.7], [0.0, 0.0, 0.0])
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    target_cam = R.T @ (np.zeros(3) - T[:3, 3])
    assert np.allclose(target_cam[:2], 0, atol=1e-12) and target_cam[2] > 0
