"""Top-down footprints of bodies computed from their visual geometry, not from a rendering.

``body_footprint(client, body)`` marks the heightmap cells (rows along world y, columns along
world x, as ``geometry``) whose centre lies under some part of the body's visual shapes:
boxes, cylinders, spheres, capsules and meshes are turned into world-frame triangles and their
xy projections are rasterised. Pose sampling reads free space from these footprints, so a
scene does not depend on the renderer that draws the observations; the image checks compare
what the cameras show with the same footprints.

This is what an orthographic top-down rendering's segmentation marks as the body, except that
nothing is hidden: a body under another still has its whole footprint.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pybullet

from ..geometry import PIXEL_SIZE, TASK_BOUNDS

_SEGMENTS = 24  # polygon sides for cylinders, spheres and capsules
_KNOWN_GEOMETRY = (pybullet.GEOM_SPHERE, pybullet.GEOM_BOX, pybullet.GEOM_CYLINDER, pybullet.GEOM_MESH,
                   pybullet.GEOM_PLANE, pybullet.GEOM_CAPSULE, pybullet.GEOM_HEIGHTFIELD)


def _rotation(q) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _box_triangles(half) -> np.ndarray:
    hx, hy, hz = half
    c = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    # the xy projection of a box is covered by the projections of its six faces
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    tris = []
    for a, b, cc, d in faces:
        tris += [(a, b, cc), (a, cc, d)]
    return c[np.array(tris)]


def _disc_triangles(radius: float, z: float) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, _SEGMENTS, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.full_like(a, z)], axis=1)
    centre = np.array([0.0, 0.0, z])
    return np.stack([np.broadcast_to(centre, ring.shape), ring, np.roll(ring, -1, axis=0)], axis=1)


def _cylinder_triangles(radius: float, length: float) -> np.ndarray:
    top, bottom = _disc_triangles(radius, length / 2), _disc_triangles(radius, -length / 2)
    a = np.linspace(0.0, 2 * math.pi, _SEGMENTS + 1)
    sides = []
    for k in range(_SEGMENTS):
        p = [np.array([radius * math.cos(t), radius * math.sin(t), s * length / 2]) for t in (a[k], a[k + 1]) for s in (-1, 1)]
        sides += [(p[0], p[1], p[3]), (p[0], p[3], p[2])]
    return np.concatenate([top, bottom, np.array(sides)])


def _sphere_triangles(radius: float) -> np.ndarray:
    # seen from any direction a sphere projects onto a disc through its centre; three
    # orthogonal discs cover that disc whatever the body's orientation
    d = _disc_triangles(radius, 0.0)
    rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64)
    ry = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=np.float64)
    return np.concatenate([d, d @ rx.T, d @ ry.T])


@lru_cache(maxsize=256)
def _mesh_triangles(filename: str) -> np.ndarray:
    """[T, 3, 3] triangles of a Wavefront OBJ file (polygons fanned)."""
    vertices, tris = [], []
    with open(filename, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                vertices.append([float(t) for t in line.split()[1:4]])
            elif line.startswith("f "):
                idx = []
                for tok in line.split()[1:]:
                    i = int(tok.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(vertices) + i)
                for k in range(1, len(idx) - 1):
                    tris.append((idx[0], idx[k], idx[k + 1]))
    if not vertices or not tris:
        raise ValueError(f"{filename}: an OBJ mesh without vertices or faces")
    return np.asarray(vertices, dtype=np.float64)[np.asarray(tris, dtype=np.int64)]


def _shape_triangles(geometry: int, dims, mesh_file: bytes | str) -> np.ndarray | None:
    if geometry == pybullet.GEOM_BOX:
        return _box_triangles([d / 2 for d in dims[:3]])
    if geometry == pybullet.GEOM_CYLINDER:
        return _cylinder_triangles(dims[1], dims[0])
    if geometry == pybullet.GEOM_SPHERE:
        return _sphere_triangles(dims[0])
    if geometry == pybullet.GEOM_CAPSULE:
        length, radius = dims[0], dims[1]
        s = _sphere_triangles(radius)
        return np.concatenate([_cylinder_triangles(radius, length), s + [0, 0, length / 2], s - [0, 0, length / 2]])
    if geometry == pybullet.GEOM_MESH:
        name = mesh_file.decode() if isinstance(mesh_file, bytes) else str(mesh_file)
        if not name.lower().endswith(".obj"):
            raise ValueError(f"footprint: mesh {name!r} is not an OBJ file")
        return _mesh_triangles(name) * np.asarray(dims[:3], dtype=np.float64)
    return None  # planes and heightfields have no footprint of their own


def _floats(text: str | None, n: int, default: float = 0.0) -> list[float]:
    vals = [float(t) for t in (text or "").split()]
    return vals if len(vals) == n else [default] * n


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@lru_cache(maxsize=512)
def _urdf_triangles(path: str, scale: float) -> np.ndarray | None:
    """Triangles of a single-link URDF's visual shapes in the frame PyBullet reports for the
    base (its inertial frame), or ``None`` when the file has more than one link."""
    import os
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    links = root.findall("link")
    if len(links) != 1:
        return None
    link = links[0]
    inertial_origin = link.find("inertial/origin")
    i_xyz = np.asarray(_floats(None if inertial_origin is None else inertial_origin.get("xyz"), 3))
    i_rot = _rpy_matrix(_floats(None if inertial_origin is None else inertial_origin.get("rpy"), 3))
    out = []
    for vis in link.findall("visual"):
        origin = vis.find("origin")
        xyz = np.asarray(_floats(None if origin is None else origin.get("xyz"), 3))
        rot = _rpy_matrix(_floats(None if origin is None else origin.get("rpy"), 3))
        geom = vis.find("geometry")
        if geom is None or len(geom) == 0:
            continue
        g = geom[0]
        if g.tag == "box":
            tris = _box_triangles([d / 2 for d in _floats(g.get("size"), 3)])
        elif g.tag == "cylinder":
            tris = _cylinder_triangles(float(g.get("radius")), float(g.get("length")))
        elif g.tag == "sphere":
            tris = _sphere_triangles(float(g.get("radius")))
        elif g.tag == "capsule":
            radius, length = float(g.get("radius")), float(g.get("length"))
            sph = _sphere_triangles(radius)
            tris = np.concatenate([_cylinder_triangles(radius, length), sph + [0, 0, length / 2], sph - [0, 0, length / 2]])
        elif g.tag == "mesh":
            name = g.get("filename", "")
            mesh = name if os.path.isabs(name) else os.path.join(os.path.dirname(path), name)
            tris = _mesh_triangles(mesh) * np.asarray(_floats(g.get("scale"), 3, 1.0))
        else:
            continue
        out.append(tris @ rot.T + xyz)
    if not out:
        return np.zeros((0, 3, 3))
    tris = np.concatenate(out) * scale
    # link frame -> inertial frame: p_inertial = R_i^T (p_link - xyz_i * scale)
    return (tris - i_xyz * scale) @ i_rot


def body_triangles(client, body: int, urdf: str | None = None, scale: float = 1.0) -> np.ndarray:
    """[T, 3, 3] world-frame triangles covering every visual shape of ``body``.

    With ``urdf`` (the file the body was loaded from, with its ``globalScaling``), a single-link
    body's shapes are read from that file: the EGL renderer plugin reports garbage for some
    meshes through ``getVisualShapeData``. Otherwise, or for articulated bodies, PyBullet's
    visual shape data is used."""
    if urdf is not None:
        local = _urdf_triangles(str(urdf), float(scale))
        if local is not None:
            pos, rot = client.getBasePositionAndOrientation(body)
            return local @ _rotation(rot).T + np.asarray(pos, dtype=np.float64)
    out = []
    for shape in client.getVisualShapeData(body):
        link, geometry, dims, mesh_file, local_pos, local_rot = shape[1], shape[2], shape[3], shape[4], shape[5], shape[6]
        if geometry not in _KNOWN_GEOMETRY:
            raise ValueError(f"footprint: body {body} reports visual geometry type {geometry}, which is not one PyBullet defines")
        tris = _shape_triangles(geometry, dims, mesh_file)
        if tris is None or len(tris) == 0:
            continue
        if link < 0:
            # the base's visual frames are given relative to its inertial frame, which is the
            # pose getBasePositionAndOrientation reports
            pos, rot = client.getBasePositionAndOrientation(body)
        else:
            state = client.getLinkState(body, link, computeForwardKinematics=True)
            pos, rot = state[0], state[1]
        r_link, r_local = _rotation(rot), _rotation(local_rot)
        rot_w = r_link @ r_local
        pos_w = np.asarray(pos, dtype=np.float64) + r_link @ np.asarray(local_pos, dtype=np.float64)
        out.append(tris @ rot_w.T + pos_w)
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def rasterize(triangles: np.ndarray, bounds=TASK_BOUNDS, pixel_size: float = PIXEL_SIZE, heights: bool = False):
    """bool [rows, cols]: cells whose centre lies inside the xy projection of a triangle.
    With ``heights``, also float [rows, cols]: the highest world z of the triangles over each
    cell centre (NaN where there is none)."""
    rows = int(round((bounds[1, 1] - bounds[1, 0]) / pixel_size))
    cols = int(round((bounds[0, 1] - bounds[0, 0]) / pixel_size))
    mask = np.zeros((rows, cols), dtype=bool)
    top = np.full(rows * cols, -np.inf) if heights else None

    def result():
        if not heights:
            return mask
        t = top.reshape(rows, cols)
        return mask, np.where(np.isfinite(t), t, np.nan)

    if len(triangles) == 0:
        return result()
    # triangle vertices in cell units: u along columns (x), v along rows (y); centres at k + 0.5
    u = (triangles[..., 0] - bounds[0, 0]) / pixel_size - 0.5
    v = (triangles[..., 1] - bounds[1, 0]) / pixel_size - 0.5
    c0 = np.clip(np.ceil(u.min(1) - 1e-9), 0, cols).astype(np.int64)
    c1 = np.clip(np.floor(u.max(1) + 1e-9), -1, cols - 1).astype(np.int64)
    r0 = np.clip(np.ceil(v.min(1) - 1e-9), 0, rows).astype(np.int64)
    r1 = np.clip(np.floor(v.max(1) + 1e-9), -1, rows - 1).astype(np.int64)
    w, h = c1 - c0 + 1, r1 - r0 + 1
    area = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    keep = (w > 0) & (h > 0) & (np.abs(area) > 1e-12)
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return result()
    # process triangles in groups of similar window size so the padded windows stay small
    order = idx[np.argsort((w[idx] * h[idx]), kind="stable")]
    start = 0
    while start < order.size:
        size = int(w[order[start]] * h[order[start]])
        stop = start
        budget = 2_000_000
        while stop < order.size and (stop - start + 1) * max(size, int(w[order[stop]] * h[order[stop]])) <= budget:
            size = max(size, int(w[order[stop]] * h[order[stop]]))
            stop += 1
        stop = max(stop, start + 1)
        group = order[start:stop]
        start = stop
        gw, gh = int(w[group].max()), int(h[group].max())
        dc, dr = np.meshgrid(np.arange(gw), np.arange(gh))
        cc = c0[group, None, None] + dc[None]
        rr = r0[group, None, None] + dr[None]
        valid = (cc <= c1[group, None, None]) & (rr <= r1[group, None, None])
        px, py = cc.astype(np.float64), rr.astype(np.float64)
        s = np.sign(area[group])[:, None, None]
        inside = valid
        for a, b in ((0, 1), (1, 2), (2, 0)):
            ua, va = u[group, a][:, None, None], v[group, a][:, None, None]
            ub, vb = u[group, b][:, None, None], v[group, b][:, None, None]
            edge = (ub - ua) * (py - va) - (vb - va) * (px - ua)
            inside = inside & (s * edge >= -1e-9)
        mask[rr[inside], cc[inside]] = True
        if heights:
            # barycentric z at the cell centres inside each triangle
            g = np.broadcast_to(np.arange(len(group))[:, None, None], inside.shape)[inside]
            ti = group[g]
            x, y = px[inside], py[inside]
            du1, dv1 = u[ti, 1] - u[ti, 0], v[ti, 1] - v[ti, 0]
            du2, dv2 = u[ti, 2] - u[ti, 0], v[ti, 2] - v[ti, 0]
            det = du1 * dv2 - du2 * dv1
            b1 = ((x - u[ti, 0]) * dv2 - (y - v[ti, 0]) * du2) / det
            b2 = ((y - v[ti, 0]) * du1 - (x - u[ti, 0]) * dv1) / det
            z = triangles[ti, 0, 2] + b1 * (triangles[ti, 1, 2] - triangles[ti, 0, 2]) + b2 * (triangles[ti, 2, 2] - triangles[ti, 0, 2])
            np.maximum.at(top, rr[inside] * cols + cc[inside], z)
    return result()


def body_footprint(client, body: int, bounds=TASK_BOUNDS, pixel_size: float = PIXEL_SIZE, urdf: str | None = None,
                   scale: float = 1.0) -> np.ndarray:
    """bool [rows, cols]: the cells under ``body``'s visual shapes (see the module docstring
    and ``body_triangles``)."""
    return rasterize(body_triangles(client, body, urdf, scale), bounds, pixel_size)
