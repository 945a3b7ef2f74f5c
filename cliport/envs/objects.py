"""Object catalogs for the packing tasks and how their bodies are built.

Two catalogs:

* **Google Scanned Objects** (the paper's packing-google-objects tasks): the 56 object names with
  the 37 / 19 split of the unseen variants, exactly as in the original. The meshes cannot be
  shipped or downloaded; they are read by name from a folder the user provides (the ``objects_dir``
  env option or the ``CLIPORT_GOOGLE_OBJECTS`` environment variable) laid out as::

      <folder>/meshes_fixed/<name_with_underscores>.obj
      <folder>/textures/<name_with_underscores>.png

  (``<folder>/google/meshes_fixed/...`` is accepted too, i.e. the folder that holds the unzipped
  ``google`` directory). The meshes are the authors' "fixed" versions: recentred so that the
  centre of mass is the geometric centre. See docs/objects.md.

* **Built-in objects** (the offline stand-in, never the paper's task): named objects whose meshes
  come with installed packages (``pybullet_data``: a rubber duck, a teddy bear, a mug, ...) plus
  objects this project generates (extruded nuts, arches, stars, primitives), with a disjoint
  seen/unseen split of names in the same spirit as the Google split. Every built-in object is
  recentred the same way (its geometric centre is its origin and its centre of mass), turned
  upright, and normalised so that its largest extent is ``REFERENCE_EXTENT``; tasks load it with
  ``globalScaling = wanted_extent / REFERENCE_EXTENT``.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from cliport.errors import CliportError

__all__ = [
    "GOOGLE_OBJECT_NAMES", "GOOGLE_UNSEEN_TRAIN", "GOOGLE_UNSEEN_EVAL", "GOOGLE_OBJECTS_ENV",
    "BUILTIN_OBJECT_NAMES", "BUILTIN_UNSEEN_TRAIN", "BUILTIN_UNSEEN_EVAL", "REFERENCE_EXTENT",
    "ObjectsFolderMissing", "object_names", "google_objects_folder", "google_object_files",
    "builtin_object", "builtin_object_urdf", "builtin_object_size", "builtin_object_files", "BuiltinObject",
    "mesh_vertices",
]

#: The 56 Google Scanned Objects of the packing tasks (seen variants use all of them in every mode).
GOOGLE_OBJECT_NAMES: tuple[str, ...] = (
    "alarm clock", "android toy", "ball puzzle", "black and blue sneakers",
    "black boot with leopard print", "black fedora", "black razer mouse", "black sandal",
    "black shoe with green stripes", "black shoe with orange stripes", "brown fedora", "bull figure",
    "butterfinger chocolate", "c clamp", "can opener", "crayon box", "dinosaur figure", "dog statue",
    "frypan", "green and white striped towel", "grey soccer shoe with cleats", "hammer", "hard drive",
    "honey dipper", "light brown boot with golden laces", "lion figure", "magnifying glass",
    "mario figure", "nintendo 3ds", "nintendo cartridge", "office depot box", "orca plush toy",
    "pepsi gold caffeine free box", "pepsi max box", "pepsi next box", "pepsi wild cherry box",
    "porcelain cup", "porcelain salad plate", "porcelain spoon", "purple tape",
    "red and white flashlight", "red and white striped towel", "red cup", "rhino figure",
    "rocket racoon figure", "scissors", "screwdriver", "silver tape", "spatula with purple head",
    "spiderman figure", "tablet", "toy school bus", "toy train", "unicorn toy", "white razer mouse",
    "yoshi figure",
)
#: Names the unseen variants train on (37).
GOOGLE_UNSEEN_TRAIN: tuple[str, ...] = (
    "alarm clock", "android toy", "black boot with leopard print", "black fedora", "black razer mouse",
    "black sandal", "black shoe with orange stripes", "bull figure", "butterfinger chocolate", "c clamp",
    "can opener", "crayon box", "dog statue", "frypan", "green and white striped towel",
    "grey soccer shoe with cleats", "hard drive", "honey dipper", "magnifying glass", "mario figure",
    "nintendo 3ds", "nintendo cartridge", "office depot box", "orca plush toy",
    "pepsi gold caffeine free box", "pepsi wild cherry box", "porcelain cup", "purple tape",
    "red and white flashlight", "rhino figure", "rocket racoon figure", "scissors", "silver tape",
    "spatula with purple head", "spiderman figure", "tablet", "toy school bus",
)
#: Names the unseen variants validate and test on (19).
GOOGLE_UNSEEN_EVAL: tuple[str, ...] = (
    "ball puzzle", "black and blue sneakers", "black shoe with green stripes", "brown fedora",
    "dinosaur figure", "hammer", "light brown boot with golden laces", "lion figure", "pepsi max box",
    "pepsi next box", "porcelain salad plate", "porcelain spoon", "red and white striped towel", "red cup",
    "screwdriver", "toy train", "unicorn toy", "white razer mouse", "yoshi figure",
)
GOOGLE_OBJECTS_ENV = "CLIPORT_GOOGLE_OBJECTS"

#: Largest extent (m) of a built-in object's URDF at globalScaling 1.
REFERENCE_EXTENT = 0.1

_MODES = ("train", "val", "test")


class ObjectsFolderMissing(CliportError, FileNotFoundError):
    """The Google Scanned Objects folder (or one of its files) is not where it should be."""


# --------------------------------------------------------------------------------------------
# Google Scanned Objects


def _google_help() -> str:
    return (
        "The packing-*-google-objects-* tasks need the Google Scanned Objects meshes used by the "
        "CLIPort authors, which cannot be shipped with this package or downloaded by it. Provide a "
        "folder laid out as <folder>/meshes_fixed/<name_with_underscores>.obj and "
        "<folder>/textures/<name_with_underscores>.png (for example the 'google' folder of the "
        "authors' google.zip), and point to it with the env option objects_dir=<folder> or the "
        f"environment variable {GOOGLE_OBJECTS_ENV}=<folder>. Without it, use the offline stand-ins "
        "packing-{seen,unseen}-builtin-objects-{seq,group} (not the paper's task); see docs/objects.md."
    )


def google_objects_folder(folder: str | os.PathLike | None = None) -> Path:
    """The folder holding ``meshes_fixed/`` and ``textures/``: ``folder`` if given, else
    ``$CLIPORT_GOOGLE_OBJECTS``. Raises ``ObjectsFolderMissing`` with what to provide otherwise."""
    source = "objects_dir option"
    if folder is None or str(folder) == "":
        folder = os.environ.get(GOOGLE_OBJECTS_ENV) or None
        source = f"${GOOGLE_OBJECTS_ENV}"
    if folder is None:
        raise ObjectsFolderMissing(f"no Google Scanned Objects folder given. {_google_help()}")
    root = Path(folder).expanduser()
    for candidate in (root, root / "google"):
        if (candidate / "meshes_fixed").is_dir():
            return candidate
    raise ObjectsFolderMissing(
        f"Google Scanned Objects folder {str(root)!r} (from the {source}) has no 'meshes_fixed' "
        f"sub-folder. {_google_help()}"
    )


def google_object_files(name: str, folder: str | os.PathLike | None = None) -> tuple[Path, Path]:
    """(mesh, texture) paths of a Google object; raises ``ObjectsFolderMissing`` naming the file."""
    if name not in GOOGLE_OBJECT_NAMES:
        raise KeyError(f"unknown Google object {name!r}")
    root = google_objects_folder(folder)
    stem = name.replace(" ", "_")
    mesh, texture = root / "meshes_fixed" / f"{stem}.obj", root / "textures" / f"{stem}.png"
    for f in (mesh, texture):
        if not f.is_file():
            raise ObjectsFolderMissing(f"Google object {name!r}: file {str(f)!r} is missing. {_google_help()}")
    return mesh, texture


# --------------------------------------------------------------------------------------------
# Built-in objects


@dataclass(frozen=True)
class BuiltinObject:
    """One built-in object.

    ``source`` is ``"pybullet_data"`` (meshes from the installed pybullet_data package, paths
    relative to it) or ``"generated"`` (meshes built here). ``collision`` is ``"mesh"`` (the
    ``collision_mesh`` file, one convex hull per OBJ object) or a primitive kind (``"box"``,
    ``"sphere"``, ``"cylinder"``). ``scale`` and ``rpy`` turn the raw mesh into metres, upright."""

    name: str
    source: str
    visual_mesh: str = ""
    collision: str = "mesh"
    collision_mesh: str = ""
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    color: tuple[float, float, float, float] | None = None
    description: str = ""
    generator: str = ""
    params: tuple = field(default=())


_PD = "pybullet_data"
_GEN = "generated"

_BUILTINS: tuple[BuiltinObject, ...] = (
    BuiltinObject("rubber duck", _PD, "duck.obj", "mesh", "duck_vhacd.obj", (1, 1, 1), (math.pi / 2, 0, 0),
                  description="pybullet_data duck.obj (textured), its V-HACD hulls for collision"),
    BuiltinObject("teddy bear", _PD, "teddy2_VHACD_CHs.obj", "mesh", "teddy2_VHACD_CHs.obj", (1, 1, 1),
                  (math.pi / 2, 0, 0), (0.72, 0.52, 0.34, 1.0), "pybullet_data teddy (V-HACD hulls)"),
    BuiltinObject("mug", _PD, "objects/mug.obj", "mesh", "objects/mug_col.obj",
                  color=(0.9, 0.2, 0.2, 1.0), description="pybullet_data mug with its convex pieces"),
    BuiltinObject("lego brick", _PD, "lego/lego.obj", "box", "", (1, 1, 1), (math.pi / 2, 0, 0),
                  (1.0, 0.85, 0.2, 1.0), "pybullet_data lego brick, box collision"),
    BuiltinObject("jenga block", _PD, "jenga/jenga.obj", "box", "", (0.15, 0.05, 0.03),
                  description="pybullet_data jenga block (textured), box collision"),
    BuiltinObject("domino", _PD, "domino/domino.obj", "box", "", (1, 1, 1), (-math.pi / 2, 0, 0),
                  description="pybullet_data domino (textured) lying flat, box collision"),
    BuiltinObject("soccer ball", _PD, "soccerball.obj", "sphere", "", description="pybullet_data soccer ball"),
    BuiltinObject("stanford bunny", _PD, "bunny.obj", "mesh", "bunny.obj", (1, 1, 1), (math.pi / 2, 0, 0),
                  (0.85, 0.8, 0.7, 1.0), "pybullet_data Stanford bunny (convex hull collision)"),
    BuiltinObject("red can", _GEN, collision="cylinder", color=(0.85, 0.15, 0.15, 1.0), generator="cylinder",
                  params=(0.5, 0.6), description="generated cylinder, upright"),
    BuiltinObject("green capsule", _GEN, collision="mesh", color=(0.35, 0.66, 0.31, 1.0), generator="capsule",
                  params=(0.45, 1.0), description="generated capsule lying flat"),
    BuiltinObject("yellow pyramid", _GEN, color=(0.93, 0.79, 0.28, 1.0), generator="pyramid",
                  params=(1.0, 0.6), description="generated square pyramid"),
    BuiltinObject("blue cube", _GEN, collision="box", color=(0.31, 0.47, 0.65, 1.0), generator="box",
                  params=(1.0, 1.0, 0.7), description="generated box"),
    BuiltinObject("orange hex nut", _GEN, color=(0.95, 0.56, 0.17, 1.0), generator="hex_nut",
                  description="generated hexagonal nut (concave: six convex pieces)"),
    BuiltinObject("purple star block", _GEN, color=(0.69, 0.48, 0.63, 1.0), generator="star",
                  description="generated extruded star"),
    BuiltinObject("pink heart block", _GEN, color=(1.0, 0.62, 0.65, 1.0), generator="heart",
                  description="generated extruded heart"),
    BuiltinObject("cyan arch", _GEN, color=(0.46, 0.72, 0.70, 1.0), generator="arch",
                  description="generated arch (concave)"),
    BuiltinObject("white plus block", _GEN, color=(0.95, 0.95, 0.95, 1.0), generator="plus",
                  description="generated extruded plus"),
    BuiltinObject("gray angle bracket", _GEN, color=(0.73, 0.69, 0.67, 1.0), generator="angle",
                  description="generated L-shaped bracket (concave)"),
    BuiltinObject("brown plank", _GEN, collision="box", color=(0.61, 0.46, 0.37, 1.0), generator="box",
                  params=(1.0, 0.3, 0.15), description="generated long flat box"),
    BuiltinObject("green ring", _GEN, color=(0.35, 0.66, 0.31, 1.0), generator="ring",
                  description="generated flat ring (concave: sixteen convex pieces)"),
)

BUILTIN_OBJECT_NAMES: tuple[str, ...] = tuple(o.name for o in _BUILTINS)
#: Unseen split of the built-in objects: 13 training names, 7 evaluation names (disjoint).
BUILTIN_UNSEEN_TRAIN: tuple[str, ...] = (
    "rubber duck", "mug", "jenga block", "soccer ball", "red can", "yellow pyramid",
    "blue cube", "orange hex nut", "purple star block", "cyan arch", "gray angle bracket", "brown plank",
    "stanford bunny",
)
BUILTIN_UNSEEN_EVAL: tuple[str, ...] = tuple(n for n in BUILTIN_OBJECT_NAMES if n not in BUILTIN_UNSEEN_TRAIN)


def object_names(catalog: str, split: str, mode: str) -> tuple[str, ...]:
    """Names a task draws from: ``catalog`` "google" or "builtin", ``split`` "seen" (every name in
    every mode) or "unseen" (training names in train mode, the held-out names in val/test)."""
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    tables = {
        "google": (GOOGLE_OBJECT_NAMES, GOOGLE_UNSEEN_TRAIN, GOOGLE_UNSEEN_EVAL),
        "builtin": (BUILTIN_OBJECT_NAMES, BUILTIN_UNSEEN_TRAIN, BUILTIN_UNSEEN_EVAL),
    }
    if catalog not in tables:
        raise ValueError(f"catalog must be 'google' or 'builtin', got {catalog!r}")
    everything, train, held_out = tables[catalog]
    if split == "seen":
        return everything
    if split == "unseen":
        return train if mode == "train" else held_out
    raise ValueError(f"split must be 'seen' or 'unseen', got {split!r}")


def builtin_object(name: str) -> BuiltinObject:
    for o in _BUILTINS:
        if o.name == name:
            return o
    raise KeyError(f"unknown built-in object {name!r}; known: {', '.join(BUILTIN_OBJECT_NAMES)}")


# ---- geometry helpers


def _pybullet_data_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def mesh_vertices(path: str | os.PathLike) -> np.ndarray:
    """``[V, 3]`` vertices of a Wavefront OBJ file (its ``v`` lines)."""
    return _obj_vertices(str(path)).copy()


@lru_cache(maxsize=None)
def _obj_vertices(path: str) -> np.ndarray:
    verts = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
    if not verts:
        raise ValueError(f"mesh {path!r} has no vertices")
    return np.asarray(verts, dtype=np.float64)


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx  # URDF rpy: fixed-axis roll, then pitch, then yaw


def _regular(n, r, phase=0.0):
    return [(r * math.cos(phase + 2 * math.pi * k / n), r * math.sin(phase + 2 * math.pi * k / n)) for k in range(n)]


def _annulus(r_in, r_out, n, phase=0.0):
    outer, inner = _regular(n, r_out, phase), _regular(n, r_in, phase)
    return [[inner[k], outer[k], outer[(k + 1) % n], inner[(k + 1) % n]] for k in range(n)]


def _generated_pieces(kind: str):
    """(convex pieces in metres at REFERENCE_EXTENT, extrusion height) of an extruded object."""
    from cliport.envs import kitting

    e = REFERENCE_EXTENT
    if kind == "hex_nut":
        return _annulus(0.22 * e, 0.5 * e, 6, math.pi / 6), 0.35 * e
    if kind == "ring":
        return _annulus(0.3 * e, 0.5 * e, 16), 0.2 * e
    if kind == "arch":
        w, h, leg, top = 0.5 * e, 0.35 * e, 0.3 * e, 0.22 * e
        pieces = [[(-w, -h), (-w + leg, -h), (-w + leg, h - top), (-w, h - top)],
                  [(w - leg, -h), (w, -h), (w, h - top), (w - leg, h - top)],
                  [(-w, h - top), (w, h - top), (w, h), (-w, h)]]
        return pieces, 0.35 * e
    if kind == "angle":
        w, t = 0.5 * e, 0.18 * e
        return [[(-w, -w), (w, -w), (w, -w + t), (-w, -w + t)], [(-w, -w + t), (-w + t, -w + t), (-w + t, w), (-w, w)]], 0.3 * e
    if kind in ("star", "heart", "plus"):
        idx = {"star": 10, "heart": 18, "plus": 4}[kind]
        raw = kitting.shape_pieces(idx)
        radius = max(np.abs(p).max() for p in raw)
        k = 0.5 * e / radius
        return [p * k for p in raw], 0.35 * e
    raise ValueError(f"unknown generated object kind {kind!r}")


def _fmt(x: float) -> str:
    s = f"{x:.7g}"
    return "0" if s in ("-0", "") else s


def _vec(v) -> str:
    return " ".join(_fmt(float(x)) for x in v)


def _urdf(name, visual_geom, collision_geoms, xyz, rpy, color, inertia, rolling: float = 0.0001):
    # An explicit colour always: without one the EGL plugin tints a mesh with its own palette
    # (green, yellow, ...) where TinyRenderer draws white; white keeps a textured mesh's texture.
    mat = f'<material name="object-color"><color rgba="{_vec(color if color is not None else (1.0, 1.0, 1.0, 1.0))}"/></material>'
    cols = "".join(
        f'<collision><origin xyz="{_vec(cxyz)}" rpy="{_vec(crpy)}"/><geometry>{g}</geometry></collision>'
        for g, cxyz, crpy in collision_geoms
    )
    ixx, iyy, izz = inertia
    return f"""<?xml version="1.0"?>
<robot name="{name}">
  <link name="baseLink">
    <contact><lateral_friction value="1.0"/><rolling_friction value="{_fmt(rolling)}"/><spinning_friction value="0.001"/></contact>
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1"/>
      <inertia ixx="{_fmt(ixx)}" ixy="0" ixz="0" iyy="{_fmt(iyy)}" iyz="0" izz="{_fmt(izz)}"/></inertial>
    <visual><origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/><geometry>{visual_geom}</geometry>{mat}</visual>
    {cols}
  </link>
</robot>
"""


def _box_inertia(size, mass=0.1):
    x, y, z = size
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def _slug(name: str) -> str:
    return name.replace(" ", "-")


def builtin_object_files(name: str) -> dict[str, str]:
    """Files of a built-in object's asset (URDF first): origin at the geometric centre (also the
    centre of mass), upright, largest extent ``REFERENCE_EXTENT``."""
    from cliport.envs import kitting

    obj = builtin_object(name)
    slug = _slug(name)
    color = obj.color
    e = REFERENCE_EXTENT
    if obj.source == _PD:
        root = _pybullet_data_dir()
        vpath = root / obj.visual_mesh
        verts = _obj_vertices(str(vpath)) * np.asarray(obj.scale)
        rot = _rpy_matrix(obj.rpy)
        pts = verts @ rot.T
        lo, hi = pts.min(0), pts.max(0)
        k = e / float((hi - lo).max())
        centre = (lo + hi) / 2 * k
        size = (hi - lo) * k
        scale = np.asarray(obj.scale) * k
        xyz = -centre
        vis = f'<mesh filename="{vpath}" scale="{_vec(scale)}"/>'
        if obj.collision == "mesh":
            cols = [(f'<mesh filename="{root / obj.collision_mesh}" scale="{_vec(scale)}"/>', xyz, obj.rpy)]
        elif obj.collision == "box":
            cols = [(f'<box size="{_vec(size)}"/>', (0, 0, 0), (0, 0, 0))]
        elif obj.collision == "sphere":
            cols = [(f'<sphere radius="{_fmt(float(size.max()) / 2)}"/>', (0, 0, 0), (0, 0, 0))]
            # a ball that rolls away never rests in a box: rolling friction stops it
            return {f"{slug}.urdf": _urdf(slug, vis, cols, xyz, obj.rpy, color, _box_inertia(size), rolling=0.01)}
        else:  # pragma: no cover - catalog is fixed
            raise ValueError(f"built-in object {name!r}: unknown collision {obj.collision!r}")
        return {f"{slug}.urdf": _urdf(slug, vis, cols, xyz, obj.rpy, color, _box_inertia(size))}

    # generated objects
    if obj.generator == "pyramid":
        h = obj.params[1] * e
        base = [(-e / 2, -e / 2), (e / 2, -e / 2), (e / 2, e / 2), (-e / 2, e / 2)]
        verts = [(x, y, -h / 2) for x, y in base] + [(0.0, 0.0, h / 2)]
        faces = [(0, 2, 1), (0, 3, 2), (0, 1, 4), (1, 2, 4), (2, 3, 4), (3, 0, 4)]
        mesh = "o pyramid\n" + "".join(f"v {_vec(v)}\n" for v in verts) + "".join(
            f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
        vis = '<mesh filename="pyramid.obj" scale="1 1 1"/>'
        return {f"{slug}.urdf": _urdf(slug, vis, [(vis, (0, 0, 0), (0, 0, 0))], (0, 0, 0), (0, 0, 0), color,
                                      _box_inertia((e, e, h))), "pyramid.obj": mesh}
    if obj.generator == "box":
        size = np.asarray(obj.params) * e / max(obj.params)
        g = f'<box size="{_vec(size)}"/>'
        return {f"{slug}.urdf": _urdf(slug, g, [(g, (0, 0, 0), (0, 0, 0))], (0, 0, 0), (0, 0, 0), color, _box_inertia(size))}
    if obj.generator == "cylinder":
        r_frac, h_frac = obj.params
        r, h = r_frac * e, h_frac * e
        g = f'<cylinder radius="{_fmt(r)}" length="{_fmt(h)}"/>'
        return {f"{slug}.urdf": _urdf(slug, g, [(g, (0, 0, 0), (0, 0, 0))], (0, 0, 0), (0, 0, 0), color,
                                      _box_inertia((2 * r, 2 * r, h)))}
    if obj.generator == "capsule":
        # A capsule lying along x, as a convex polyhedral mesh (one convex hull): diameter
        # params[0] * extent, total length params[1] * extent.
        d_frac, l_frac = obj.params
        r = d_frac * e / 2
        half = l_frac * e / 2 - r
        verts, faces = _capsule_mesh(r, half)
        mesh = "o capsule\n" + "".join(f"v {_vec(v)}\n" for v in verts) + "".join(
            f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
        vis = '<mesh filename="capsule.obj" scale="1 1 1"/>'
        cols = [(vis, (0, 0, 0), (0, 0, 0))]
        return {f"{slug}.urdf": _urdf(slug, vis, cols, (0, 0, 0), (0, 0, 0), color, _box_inertia((e, 2 * r, 2 * r))),
                "capsule.obj": mesh}
    pieces, height = _generated_pieces(obj.generator)
    header = f"cliport built-in object: {name}"
    vis_text = kitting.extrusion_obj_text(pieces, height, header, z0=-height / 2)
    col_text = kitting.prisms_obj_text(pieces, height, header + " (collision, one convex piece per object)", z0=-height / 2)
    vis = '<mesh filename="mesh.obj" scale="1 1 1"/>'
    cols = [('<mesh filename="collision.obj" scale="1 1 1"/>', (0, 0, 0), (0, 0, 0))]
    allp = np.concatenate([np.asarray(p) for p in pieces])
    size = (*(allp.max(0) - allp.min(0)), height)
    return {f"{slug}.urdf": _urdf(slug, vis, cols, (0, 0, 0), (0, 0, 0), color, _box_inertia(size)),
            "mesh.obj": vis_text, "collision.obj": col_text}


def _capsule_mesh(r: float, half: float, n: int = 16, rings: int = 4):
    """Closed convex capsule mesh along x (radius r, cylinder half-length half)."""
    verts = []
    profile = []  # (x, radius) from -x tip to +x tip
    for k in range(rings, 0, -1):
        a = math.pi / 2 * k / rings
        profile.append((-half - r * math.sin(a), r * math.cos(a)))
    profile += [(-half, r), (half, r)]
    for k in range(1, rings + 1):
        a = math.pi / 2 * k / rings
        profile.append((half + r * math.sin(a), r * math.cos(a)))
    # drop the zero-radius tips, add them as single vertices
    tip0, tip1 = profile[0], profile[-1]
    body = profile[1:-1]
    for x, rad in body:
        for j in range(n):
            t = 2 * math.pi * j / n
            verts.append((x, rad * math.cos(t), rad * math.sin(t)))
    i_tip0 = len(verts)
    verts.append((tip0[0], 0.0, 0.0))
    i_tip1 = len(verts)
    verts.append((tip1[0], 0.0, 0.0))
    faces = []
    m = len(body)
    for i in range(m - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            c, d = (i + 1) * n + (j + 1) % n, (i + 1) * n + j
            faces += [(a, b, c), (a, c, d)]
    for j in range(n):
        faces.append((i_tip0, (j + 1) % n, j))
        last = (m - 1) * n
        faces.append((i_tip1, last + j, last + (j + 1) % n))
    return verts, faces


@lru_cache(maxsize=None)
def _builtin_size(name: str) -> tuple[float, float, float]:
    obj = builtin_object(name)
    e = REFERENCE_EXTENT
    if obj.source == _PD:
        verts = _obj_vertices(str(_pybullet_data_dir() / obj.visual_mesh)) * np.asarray(obj.scale)
        pts = verts @ _rpy_matrix(obj.rpy).T
        ext = pts.max(0) - pts.min(0)
        return tuple(float(x) for x in ext * e / ext.max())
    if obj.generator == "pyramid":
        return (e, e, obj.params[1] * e)
    if obj.generator == "box":
        return tuple(float(x) for x in np.asarray(obj.params) * e / max(obj.params))
    if obj.generator == "cylinder":
        r, h = obj.params[0] * e, obj.params[1] * e
        return (2 * r, 2 * r, h)
    if obj.generator == "capsule":
        d, length = obj.params[0] * e, obj.params[1] * e
        return (length, d, d)
    pieces, height = _generated_pieces(obj.generator)
    allp = np.concatenate([np.asarray(p) for p in pieces])
    ext = allp.max(0) - allp.min(0)
    return (float(ext[0]), float(ext[1]), float(height))


def builtin_object_size(name: str) -> np.ndarray:
    """Extents (x, y, z) in metres of a built-in object's bounding box at globalScaling 1 (its
    largest extent is ``REFERENCE_EXTENT``), centred on the body origin."""
    return np.array(_builtin_size(name))


def builtin_object_urdf(name: str) -> str:
    """Path of a built-in object's URDF in the asset cache (generated on first use)."""
    from cliport.envs import assets

    asset = f"object-{_slug(name)}"
    if asset not in assets.names():
        builtin_object(name)  # raises for unknown names
        assets.register(asset)(lambda name=name: builtin_object_files(name))
    return assets.path(asset)
