"""Kitting shapes, object catalogs and the kit / shape / object packing tasks."""
from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from cliport.envs import kitting, objects

# ---------------------------------------------------------------------------------------------
# Shapes


def _occupancy(index, angle=0.0, n=241, extent=15.0):
    """Boolean raster of the shape rotated by ``angle`` on an n x n grid over [-extent, extent]^2."""
    xs = np.linspace(-extent, extent, n)
    gx, gy = np.meshgrid(xs, xs)
    c, s = math.cos(-angle), math.sin(-angle)  # sample the unrotated shape at R^-1 p
    px, py = c * gx - s * gy, s * gx + c * gy
    occ = np.zeros(gx.shape, bool)
    for poly in kitting.shape_pieces(index):
        inside = np.ones(gx.shape, bool)
        for a, b in zip(poly, np.roll(poly, -1, axis=0)):
            inside &= (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0]) >= -1e-9
        occ |= inside
    return occ


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_shape_table_matches_the_original():
    assert kitting.N_SHAPES == 20
    assert kitting.SHAPE_NAMES[0] == "letter R shape" and kitting.SHAPE_NAMES[19] == "letter M shape"
    assert kitting.SHAPE_NAMES[11] == "circle" and kitting.SHAPE_NAMES[16] == "ring"
    assert kitting.TRAIN_SHAPES == tuple(range(14)) and kitting.TEST_SHAPES == tuple(range(14, 20))
    tau = 2 * math.pi
    expected = [tau, tau, tau / 3, math.pi / 2, math.pi / 2, tau, math.pi, tau / 5, math.pi, math.pi / 2,
                tau / 5, 0, tau, tau, tau, tau, 0, tau / 6, tau, tau]
    assert np.allclose(kitting.SHAPE_SYMMETRY, expected)
    assert kitting.shape_index("heart") == 18 and kitting.shape_index(3) == 3
    with pytest.raises(ValueError, match="unknown kitting shape"):
        kitting.shape_index("letter Q shape")


@pytest.mark.parametrize("index", range(20))
def test_shape_partition_and_mesh_are_sound(index):
    pieces = kitting.shape_pieces(index)
    # pieces are convex, counter-clockwise, and do not overlap
    for p in pieces:
        n = len(p)
        for k in range(n):
            a, b, c = p[k], p[(k + 1) % n], p[(k + 2) % n]
            assert (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) >= -1e-9
    xs = np.linspace(-15, 15, 301)
    gx, gy = np.meshgrid(xs, xs)
    count = np.zeros(gx.shape, int)
    for p in pieces:
        inside = np.ones(gx.shape, bool)
        for a, b in zip(p, np.roll(p, -1, axis=0)):
            inside &= (b[0] - a[0]) * (gy - a[1]) - (b[1] - a[1]) * (gx - a[0]) > 1e-6
        count += inside
    assert count.max() == 1
    # the visual mesh is closed and consistently oriented: every directed edge has its reverse
    verts, faces, normals = kitting.shape_mesh(index)
    edges = collections.Counter()
    for a, b, c in faces:
        for e in ((a, b), (b, c), (c, a)):
            edges[e] += 1
    assert all(n == 1 and edges[(e[1], e[0])] == 1 for e, n in edges.items())
    # its volume is area x height (outward normals)
    vol = sum(np.dot(verts[a], np.cross(verts[b], verts[c])) for a, b, c in faces) / 6
    assert vol == pytest.approx(kitting.shape_area(index) * kitting.MESH_HEIGHT_UNITS, rel=1e-6)
    # output is deterministic
    assert kitting.shape_obj_text(index) == kitting.shape_obj_text(index)
    assert kitting.collision_obj_text(index).count("\no hull_") == len(pieces)


@pytest.mark.parametrize("index", range(20))
def test_shapes_fit_the_kit_holes(index):
    # 3-6.6 cm objects: any yaw fits its hole without reaching a neighbour or the board's edge
    radius = kitting.shape_footprint_radius(index) * kitting.MESH_UNIT_XY
    assert 0.015 <= radius <= 0.042
    extent = np.ptp(np.concatenate(kitting.shape_pieces(index)), axis=0) * kitting.MESH_UNIT_XY
    assert extent.max() <= 0.066 and extent.min() >= 0.03
    holes = np.array(kitting.KIT_HOLES)[:, :2]
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(holes) for b in holes[i + 1:]]
    assert 2 * radius < min(gaps)
    half = np.array(kitting.KIT_SIZE[:2]) / 2
    assert np.all(np.abs(holes) + radius <= half)


@pytest.mark.parametrize("index", range(20))
def test_shape_symmetry_is_what_the_table_says(index):
    sym = kitting.SHAPE_SYMMETRY[index]
    base = _occupancy(index)
    if sym == 0:  # circle, ring: any rotation maps the shape onto itself
        for angle in (0.3, 1.0, 2.5):
            assert _iou(base, _occupancy(index, angle)) > 0.97
        return
    if sym < 2 * math.pi:
        assert _iou(base, _occupancy(index, sym)) > 0.98
    # rotating by anything that is not a multiple of the symmetry (beyond 15 degrees) changes it
    for deg in range(20, 341, 20):
        angle = math.radians(deg)
        folded = angle % sym
        if min(folded, sym - folded) > math.radians(15):
            assert _iou(base, _occupancy(index, angle)) < 0.93, (index, deg)


def test_concave_shapes_collide_as_themselves_not_their_hull(tmp_path):
    p = pytest.importorskip("pybullet")
    from cliport.envs import assets

    assets.set_cache_dir(tmp_path)
    try:
        cid = p.connect(p.DIRECT)
        s = kitting.MESH_UNIT_XY
        # (shape, point inside its convex hull but outside the shape, point on the shape), mesh units
        cases = [(15, (2, 0), (-5, 0)), (16, (0, 0), (8, 0)), (13, (0, 6), (-6, 6)), (1, (0, -8), (-6, -9)),
                 (12, (0, 0), (-8, 0)), (19, (0, 8), (-7, 0)), (18, (0, 8), (0, 0))]
        for index, hole, solid in cases:
            body = p.loadURDF(kitting.shape_urdf(index), [0, 0, 0], physicsClientId=cid)
            for (x, y), want in ((hole, False), (solid, True)):
                hit = p.rayTest([x * s, y * s, 0.1], [x * s, y * s, -0.01], physicsClientId=cid)[0]
                assert (hit[0] == body) is want, (kitting.SHAPE_NAMES[index], (x, y))
            p.removeBody(body, physicsClientId=cid)
        p.disconnect(cid)
    finally:
        assets.set_cache_dir(None)


# ---------------------------------------------------------------------------------------------
# Object catalogs


def test_google_object_split_is_exact():
    names = objects.GOOGLE_OBJECT_NAMES
    train, held_out = objects.GOOGLE_UNSEEN_TRAIN, objects.GOOGLE_UNSEEN_EVAL
    assert len(names) == len(set(names)) == 56
    assert len(train) == len(set(train)) == 37 and len(held_out) == len(set(held_out)) == 19
    assert not set(train) & set(held_out) and set(train) | set(held_out) == set(names)
    assert {"hammer", "red cup", "yoshi figure", "toy train", "porcelain spoon"} <= set(held_out)
    assert {"alarm clock", "frypan", "toy school bus", "c clamp", "tablet"} <= set(train)
    for mode in ("train", "val", "test"):
        assert objects.object_names("google", "seen", mode) == names
    assert objects.object_names("google", "unseen", "train") == train
    assert objects.object_names("google", "unseen", "val") == held_out == objects.object_names("google", "unseen", "test")


def test_builtin_object_split_is_disjoint_and_complete():
    names = objects.BUILTIN_OBJECT_NAMES
    train, held_out = objects.BUILTIN_UNSEEN_TRAIN, objects.BUILTIN_UNSEEN_EVAL
    assert len(names) == len(set(names)) >= 16
    assert not set(train) & set(held_out) and set(train) | set(held_out) == set(names)
    assert len(held_out) >= 5 and len(train) >= 10
    # real named objects from pybullet_data are on both sides of the split
    pd = {n for n in names if objects.builtin_object(n).source == "pybullet_data"}
    assert pd & set(train) and pd & set(held_out)


def test_google_folder_errors_say_what_to_provide(tmp_path, monkeypatch):
    monkeypatch.delenv(objects.GOOGLE_OBJECTS_ENV, raising=False)
    with pytest.raises(objects.ObjectsFolderMissing, match="CLIPORT_GOOGLE_OBJECTS") as e:
        objects.google_objects_folder()
    assert "meshes_fixed/<name_with_underscores>.obj" in str(e.value)
    with pytest.raises(objects.ObjectsFolderMissing, match="no 'meshes_fixed'"):
        objects.google_objects_folder(tmp_path)
    (tmp_path / "google" / "meshes_fixed").mkdir(parents=True)
    monkeypatch.setenv(objects.GOOGLE_OBJECTS_ENV, str(tmp_path))
    assert objects.google_objects_folder() == tmp_path / "google"
    with pytest.raises(objects.ObjectsFolderMissing, match="hammer.obj"):
        objects.google_object_files("hammer")


def test_builtin_objects_load_recentred_and_normalised(tmp_path):
    p = pytest.importorskip("pybullet")
    from cliport.envs import assets

    assets.set_cache_dir(tmp_path)
    try:
        cid = p.connect(p.DIRECT)
        for name in objects.BUILTIN_OBJECT_NAMES:
            body = p.loadURDF(objects.builtin_object_urdf(name), [0.5, 0, 0.3], globalScaling=0.6, physicsClientId=cid)
            lo, hi = (np.array(v) for v in p.getAABB(body, physicsClientId=cid))
            size = hi - lo
            # largest extent is 0.6 * REFERENCE_EXTENT (collision margins add a few mm)
            assert size.max() == pytest.approx(0.6 * objects.REFERENCE_EXTENT, abs=0.012), name
            assert np.allclose((lo + hi) / 2, [0.5, 0, 0.3], atol=0.006), name
            p.removeBody(body, physicsClientId=cid)
        p.disconnect(cid)
    finally:
        assets.set_cache_dir(None)
