"""Checks that look at the images: what a policy sees in the first observation of every task
family, under every renderer that loads here.

* every goal-relevant thing (the task's fixed bodies: zones, squares, bowls, kits and their
  holes, containers, stands with rods, pallets, corners, fixtures) covers at least a stated
  share of its expected footprint, in each camera (segmentation) and in the fused colour
  heightmap (colour differs from the table's); the footprint comes from the body's pose and
  visual geometry (``cliport.envs.footprint``), not from hand-picked pixels;
* empty heightmap cells in the workspace <= 1 %, and the table region is uniform;
* the same seed builds the same scene under EGL and TinyRenderer;
* objects keep their colour under both renderers, and the robot's shadow falls where the
  original's does.

A new task family joins with one entry in ``FAMILIES``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from cliport import geometry  # noqa: E402
from cliport.envs import assets, footprint, make  # noqa: E402


@dataclass(frozen=True)
class Family:
    """``task``: a task id of the family; ``camera``: the least share of a goal-relevant
    body's footprint that each camera must show as that body; ``fused``: the least share of its
    footprint cells whose fused colour differs from the table's; ``slow``: only in the full run."""

    task: str
    camera: float
    fused: float
    slow: bool = True


#: One entry per task family. The shares are below what every renderer shows today (the
#: measured minimum over bodies, cameras and renderers is in the comment) and well above what
#: a hidden or dotted outline gives (0 with TinyRenderer, under 0.3 with EGL before the fix).
FAMILIES = {
    "separating-piles": Family("separating-piles-seen-colors", 0.6, 0.6, slow=False),
    "align-rope": Family("align-rope", 0.6, 0.6, slow=False),
    "put-block-in-bowl": Family("put-block-in-bowl-seen-colors", 0.6, 0.6),
    "assembling-kits-seq": Family("assembling-kits-seq-seen-colors", 0.5, 0.5),
    "packing-boxes-pairs": Family("packing-boxes-pairs-seen-colors", 0.5, 0.5),
    "packing-shapes": Family("packing-shapes", 0.5, 0.5),
    "packing-builtin-objects": Family("packing-seen-builtin-objects-seq", 0.5, 0.5),
    "stack-block-pyramid-seq": Family("stack-block-pyramid-seq-seen-colors", 0.5, 0.5),
    "towers-of-hanoi-seq": Family("towers-of-hanoi-seq-seen-colors", 0.5, 0.5),
}

#: the original's first observations (TinyRenderer) have about 0.2 % empty cells
MAX_EMPTY = 0.01
#: a cell "shows" a body in the fused colour map when its colour is this close (RGB distance)
#: to a camera pixel that sees the body at that cell
COLOR_DISTANCE = 40.0


def renderers() -> list[str]:
    from cliport.envs.environment import CliportEnv

    found = ["tiny"]
    try:
        env = CliportEnv("put-block-in-bowl-seen-colors", renderer="egl")
    except RuntimeError:
        return found
    env.close()
    return ["egl"] + found


RENDERERS = renderers()


@pytest.fixture(autouse=True)
def _asset_cache(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    yield
    assets.set_cache_dir(None)


def _params():
    out = []
    for name, fam in FAMILIES.items():
        for r in RENDERERS:
            marks = [pytest.mark.slow] if fam.slow else []
            out.append(pytest.param(fam, r, id=f"{name}-{r}", marks=marks))
    return out


# -- measurements -----------------------------------------------------------------------------


def expected_cells(env, body):
    """(footprint mask [320, 160], top z [320, 160]) of ``body`` from its pose and geometry."""
    urdf, scale = env._sources.get(body, (None, 1.0))
    tris = footprint.body_triangles(env.client, body, urdf, scale)
    return footprint.rasterize(tris, geometry.BOUNDS, geometry.PIXEL_SIZE, heights=True)


def cell_points(mask, top) -> np.ndarray:
    """[N, 3] world points at the centres of the cells of ``mask``, at the body's top z."""
    rows, cols = np.nonzero(mask)
    x = geometry.BOUNDS[0, 0] + (cols + 0.5) * geometry.PIXEL_SIZE
    y = geometry.BOUNDS[1, 0] + (rows + 0.5) * geometry.PIXEL_SIZE
    return np.stack([x, y, np.maximum(top[rows, cols], 0.0)], axis=1)


def project(camera, points, renderer: str):
    """(row, col) int arrays of the pixels that see ``points`` and a bool 'inside the image',
    with the renderer's pixel sample positions (``camera.sample_offset``)."""
    rot = camera.rotation_matrix()
    cam = (points - np.asarray(camera.position)) @ rot
    fx, fy, cx, cy = camera.intrinsics
    qx = fx * cam[:, 0] / cam[:, 2] + cx
    qy = fy * cam[:, 1] / cam[:, 2] + cy
    ox, oy = camera.sample_offset
    col, row = np.floor(qx + 0.5 - ox).astype(np.int64), np.floor(qy + 0.5 - oy).astype(np.int64)
    h, w = camera.image_size
    inside = (cam[:, 2] > 0) & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    return row, col, inside


def coverage(env, obs, images, renderer: str) -> dict[int, dict[str, float]]:
    """Per fixed body: the share of its footprint each camera shows as that body, and the share
    of its footprint cells whose fused colour is the colour some camera sees the body with at
    that cell."""
    out = {}
    for body in env.obj_ids["fixed"]:
        mask, top = expected_cells(env, body)
        if mask.sum() == 0:
            continue
        pts = cell_points(mask, top)
        fused = obs["color"][mask].astype(np.float64)
        shown = np.zeros(len(pts), dtype=bool)  # the fused cell has the colour a camera sees the body with
        shares = {}
        for cam, im in zip(env.cameras, images):
            row, col, inside = project(cam, pts, renderer)
            assert inside.mean() > 0.5, f"body {body} is mostly outside camera {cam.name}"
            row, col = np.clip(row, 0, cam.image_size[0] - 1), np.clip(col, 0, cam.image_size[1] - 1)
            seen = inside & (im["segmentation"][row, col] == body)
            shares[cam.name] = float(seen[inside].mean())
            near = np.linalg.norm(fused - im["color"][row, col].astype(np.float64), axis=1) < COLOR_DISTANCE
            shown |= seen & near
        shares["fused"] = float(shown.mean())
        out[body] = shares
    return out


# -- tests ------------------------------------------------------------------------------------


@pytest.mark.parametrize("family,renderer", _params())
def test_goal_things_are_visible_in_every_camera_and_the_fused_map(family, renderer):
    env = make(family.task, mode="val", renderer=renderer)
    try:
        obs, info = env.reset(seed=1)
        assert info["renderer"] == renderer
        assert env.obj_ids["fixed"], f"{family.task}: no fixed (goal-relevant) body to check"
        cov = coverage(env, obs, env.render_cameras(), renderer)
        assert cov, f"{family.task}: no fixed body has a footprint inside the workspace"
        for body, shares in cov.items():
            for where, share in shares.items():
                need = family.fused if where == "fused" else family.camera
                assert share >= need, (
                    f"{family.task} ({renderer}): body {body} covers {share:.2f} of its footprint in {where}, "
                    f"expected at least {need}; all: {shares}")
    finally:
        env.close()


@pytest.mark.parametrize("renderer", RENDERERS)
def test_no_empty_cells_and_a_uniform_table(renderer):
    env = make("put-block-in-bowl-seen-colors", mode="val", renderer=renderer)
    try:
        for seed in (1, 3):
            obs, _ = env.reset(seed=seed)
            empty = float((obs["height"] == 0).mean())
            assert empty <= MAX_EMPTY, f"{renderer}: {100 * empty:.2f} % of heightmap cells are empty"
            _, _, mask = env.get_true_image()
            assert (mask == env.workspace_id).mean() > 0.5, f"{renderer}: the oracle view lost the plate"
            from scipy import ndimage

            free = ~ndimage.binary_dilation(env.occupied_cells(), iterations=3)
            gray = obs["color"][free].astype(np.float64).mean(axis=1)
            median = float(np.median(gray))
            # the original's table is gray 47 (TinyRenderer); EGL lights it at about 51
            assert 40 <= median <= 58, f"{renderer}: table gray {median}"
            # shadows darken a few percent of the table by up to ~8 gray levels; stripes or
            # z-fighting spread it far more
            off = float((np.abs(gray - median) > 10).mean())
            assert off < 0.02, f"{renderer}: {100 * off:.1f} % of table cells are more than 10 gray levels off"
            assert float(np.std(gray)) < 3.0, f"{renderer}: table gray spread {np.std(gray):.2f}"
    finally:
        env.close()


SAME_SCENE_TASKS = ["put-block-in-bowl-seen-colors", "assembling-kits-seq-seen-colors", "separating-piles-seen-colors",
                    "packing-shapes"]


@pytest.mark.skipif("egl" not in RENDERERS, reason="the EGL renderer plugin does not load here")
@pytest.mark.parametrize("task", SAME_SCENE_TASKS)
def test_same_seed_same_scene_under_both_renderers(task):
    poses = {}
    for r in ("egl", "tiny"):
        env = make(task, mode="val", renderer=r)
        try:
            _, info = env.reset(seed=1)
            poses[r] = {b: (np.asarray(p), np.asarray(q)) for b, (p, q, _) in info["objects"].items()}
            poses[r + "-goal"] = info["lang_goal"]
        finally:
            env.close()
    assert poses["egl-goal"] == poses["tiny-goal"]
    assert poses["egl"].keys() == poses["tiny"].keys()
    for b in poses["egl"]:
        (p0, q0), (p1, q1) = poses["egl"][b], poses["tiny"][b]
        assert np.allclose(p0, p1, atol=1e-9) and np.allclose(q0, q1, atol=1e-9), (task, b, p0, p1)


def _manifest(root, task, split, renderer):
    import json

    from cliport.data.demos import DATASET_FORMAT, DATASET_VERSION, dataset_dir

    folder = dataset_dir(root, task, split)
    folder.mkdir(parents=True, exist_ok=True)
    m = {"format": DATASET_FORMAT, "version": DATASET_VERSION, "task": task, "split": split, "episodes": [],
         "seeds": [], "renderer": renderer}
    (folder / "manifest.json").write_text(json.dumps(m))


def test_evaluation_uses_the_datasets_renderer_and_refuses_mixed_ones(tmp_path, monkeypatch):
    from cliport import evaluate

    task = "align-rope"
    _manifest(tmp_path, task, "train", "tiny")
    _manifest(tmp_path, task, "val", "tiny")
    assert evaluate.dataset_renderer(tmp_path, task, "val") == "tiny"
    _manifest(tmp_path, task, "test", "egl")
    with pytest.raises(ValueError, match="different renderers"):
        evaluate.dataset_renderer(tmp_path, task, "test")
    _manifest(tmp_path, "other", "val", None)
    monkeypatch.delenv("CLIPORT_RENDERER", raising=False)
    with pytest.warns(UserWarning, match="record no renderer"):
        assert evaluate.dataset_renderer(tmp_path, "other", "val") == "tiny"  # the default renderer


# -- one mesh file at several scales ------------------------------------------------------------

#: a closed box 2 cm across (outward normals), the mesh every scaled body below is loaded from
_BOX_OBJ = "".join(f"v {x} {y} {z}\n" for x in (-0.01, 0.01) for y in (-0.01, 0.01) for z in (-0.005, 0.005)) + (
    "f 1 2 4 3\nf 5 7 8 6\nf 1 5 6 2\nf 3 4 8 7\nf 1 3 7 5\nf 2 6 8 4\n")

_BOX_URDF = """<?xml version="1.0"?>
<robot name="box"><link name="base">
  <inertial><mass value="0.1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
  <visual><geometry><mesh filename="box.obj" scale="{s} {s} {s}"/></geometry></visual>
  <collision><geometry><mesh filename="box.obj" scale="{s} {s} {s}"/></geometry></collision>
</link></robot>
"""


def _scaled_boxes_drawn(renderer: str, folder) -> tuple[str, list[int]]:
    """(renderer, oracle-view pixels of each body) for one box mesh loaded six times in one
    scene: at mesh scales 1, 2, 3 in the URDF, then at globalScaling 3, 2, 1."""
    (folder / "box.obj").write_text(_BOX_OBJ)
    env = make("put-block-in-bowl-seen-colors", mode="val", renderer=renderer)
    try:
        env.reset(seed=1)
        for body in env.all_object_ids():
            env.client.removeBody(body)
        env.obj_ids = {k: [] for k in env.obj_ids}
        bodies = []
        for i, s in enumerate((1, 2, 3)):
            urdf = folder / f"box-{s}.urdf"
            urdf.write_text(_BOX_URDF.format(s=s))
            bodies.append(env.add_object(str(urdf), ((0.4, -0.35 + 0.25 * i, 0.02), (0, 0, 0, 1)), category="fixed"))
        for i, g in enumerate((3, 2, 1)):
            bodies.append(env.add_object(str(folder / "box-1.urdf"), ((0.6, -0.35 + 0.25 * i, 0.02), (0, 0, 0, 1)),
                                         category="fixed", scale=g))
        _, _, mask = env.get_true_image()
        return env.renderer, [int((mask == b).sum()) for b in bodies]
    finally:
        env.close()


def test_one_mesh_file_at_several_scales_is_drawn_at_each_scale(tmp_path):
    # EGL draws every body of one mesh file name at the first such body's scale unless each
    # scale gets its own name; TinyRenderer never did
    renderer, egl = _scaled_boxes_drawn("auto", tmp_path)
    if renderer != "egl":
        pytest.skip("the EGL renderer plugin does not load here")
    _, tiny = _scaled_boxes_drawn("tiny", tmp_path)
    # scales 1, 2, 3 then 3, 2, 1: about 41, 164 and 369 cells of 3.125 mm
    assert tiny[0] < tiny[1] < tiny[2] and tiny[3] > tiny[4] > tiny[5], tiny
    for e, t in zip(egl, tiny):
        assert abs(e - t) <= 0.25 * t, f"EGL draws {egl} pixels, TinyRenderer {tiny}"


@pytest.mark.parametrize("task", ["packing-seen-builtin-objects-group", "packing-unseen-builtin-objects-group"])
def test_repeated_objects_at_other_scales_are_drawn_at_their_own_size(task):
    counts = {}
    for r in ("auto", "tiny"):
        env = make(task, mode="val", renderer=r)
        try:
            if r == "auto" and env.renderer != "egl":
                pytest.skip("the EGL renderer plugin does not load here")
            env.reset(seed=1)
            _, _, mask = env.get_true_image()
            counts[env.renderer] = {b: int((mask == b).sum()) for b in env.obj_ids["rigid"]}
        finally:
            env.close()
    assert counts["egl"].keys() == counts["tiny"].keys()
    for b, t in counts["tiny"].items():
        assert t > 0 and abs(counts["egl"][b] - t) <= 0.25 * t, f"{task}: EGL {counts['egl']}, TinyRenderer {counts['tiny']}"


def _body_colours(renderer: str, bodies_of) -> dict:
    """{key: (chromaticity rgb / sum, mean brightness)} of each body that ``bodies_of(env)``
    loads into a packing scene emptied of its objects, in the oracle view."""
    env = make("packing-seen-builtin-objects-seq", mode="val", renderer=renderer)
    try:
        env.reset(seed=0)
        for b in env.obj_ids["rigid"]:
            env.client.removeBody(b)
        env.obj_ids["rigid"].clear()
        bodies = bodies_of(env)
        color, _, mask = env.get_true_image()
        out = {}
        for key, b in bodies.items():
            c = color[mask == b].astype(np.float64)
            assert len(c) >= 20, f"{renderer}: {key} covers {len(c)} cells of the oracle view"
            c = c.mean(axis=0)
            out[key] = (c / max(c.sum(), 1.0), c.mean())
        return out
    finally:
        env.close()


@pytest.mark.skipif("egl" not in RENDERERS, reason="the EGL renderer plugin does not load here")
def test_every_builtin_object_has_its_colour_under_both_renderers():
    # A URDF without a material made the EGL plugin tint its mesh with a palette colour of its
    # own (green soccer balls and dominoes, a cyan-green duck) where TinyRenderer draws white or
    # the texture: chromaticity 0.23 apart. Lighting differs between the two renderers (EGL
    # 0.76-1.15 times TinyRenderer's brightness over every body of every task), hue does not
    # (under 0.005 over every body of every task, val seed 1).
    from cliport.envs import objects

    def load_all(env):
        return {name: env.add_object(objects.builtin_object_urdf(name),
                                     ((0.3 + 0.1 * (i % 5), -0.4 + 0.2 * (i // 5), 0.05), (0, 0, 0, 1)), scale=1.5)
                for i, name in enumerate(objects.BUILTIN_OBJECT_NAMES)}

    egl, tiny = _body_colours("egl", load_all), _body_colours("tiny", load_all)
    for name in objects.BUILTIN_OBJECT_NAMES:
        (ce, be), (ct, bt) = egl[name], tiny[name]
        assert np.abs(ce - ct).max() < 0.02, f"{name}: chromaticity {ce.round(3)} under EGL, {ct.round(3)} under TinyRenderer"
        assert 0.7 < be / bt < 1.3, f"{name}: brightness {be:.0f} under EGL, {bt:.0f} under TinyRenderer"


#: Cells of the fused colour map where the original's robot (arm at home) casts its shadow on the
#: table: cells more than 2 gray levels darker than the table's median in at least 80 % of the
#: original's first observations that see the table there (the 7 observations of
#: ../shared/reference-observations, TinyRenderer), and the cells at least 3 of them see.
ORIGINAL_SHADOW = Path(__file__).parent / "data" / "original_robot_shadow.npz"


def _table_shadow(color, height):
    from scipy import ndimage

    free = ndimage.binary_erosion((height > 0) & (height < 0.002), iterations=3)
    gray = color.astype(np.float64).mean(axis=-1)
    return free, free & (gray < np.median(gray[free]) - 2)


@pytest.mark.parametrize("renderer", RENDERERS)
def test_the_robot_casts_its_shadow_where_the_originals_falls(renderer):
    # The EGL plugin's own light stands elsewhere than TinyRenderer's default: before every
    # render was given TinyRenderer's light direction, 1-5 % of EGL's shadow cells fell in the
    # original's robot shadow. Measured since: EGL 0.39-0.52 inside, covering 0.29-0.36 of it
    # (its shadows are harder and offset); TinyRenderer 0.70-0.88 inside, covering 0.75-0.84.
    ref = np.load(ORIGINAL_SHADOW)
    shape = tuple(ref["shape"])
    known = np.unpackbits(ref["known"])[: shape[0] * shape[1]].reshape(shape).astype(bool)
    original = np.unpackbits(ref["shadow"])[: shape[0] * shape[1]].reshape(shape).astype(bool)
    inside_min, covered_min = (0.3, 0.2) if renderer == "egl" else (0.6, 0.6)
    env = make("align-rope", mode="val", renderer=renderer)
    try:
        for seed in (1, 3):
            obs, _ = env.reset(seed=seed)
            free, ours = _table_shadow(obs["color"], obs["height"])
            ours &= known
            inside = (ours & original).sum() / max(ours.sum(), 1)
            covered = (ours & original).sum() / max((original & free).sum(), 1)
            assert inside >= inside_min and covered >= covered_min, (
                f"{renderer}, seed {seed}: {inside:.2f} of our shadow cells lie in the original's robot shadow, "
                f"covering {covered:.2f} of it")
    finally:
        env.close()


#: Variants the default renderer is checked on (bench/bench_renderers.py prints every task): one
#: per family whose colours the EGL plugin shaded furthest from TinyRenderer's (separating-piles
#: objects 20.4/255 apart, towers-of-hanoi 19.7, block-insertion 17.0, packing-boxes-pairs 12.9).
DEFAULT_RENDERER_TASKS = ["separating-piles-seen-colors", "towers-of-hanoi-seq-seen-colors", "block-insertion"]


@pytest.mark.parametrize("task", DEFAULT_RENDERER_TASKS)
def test_the_default_images_are_the_original_benchmarks(task, monkeypatch):
    # The original's images came from TinyRenderer. Built without a renderer, an environment
    # must show what TinyRenderer shows: mean colour difference <= 3/255 on object cells and
    # <= 2/255 on table cells, and the separating-piles target square recognisable (its
    # near-colour count within 25 % of TinyRenderer's; EGL showed 65 cells against 289).
    from cliport.envs import renderers as rc

    monkeypatch.delenv("CLIPORT_RENDERER", raising=False)
    for seed in (1, 2, 3):
        env = make(task, mode="val")
        try:
            obs, info = env.reset(seed=seed)
        finally:
            env.close()
        env = make(task, mode="val", renderer="tiny")
        try:
            ref, _ = env.reset(seed=seed)
        finally:
            env.close()
        d = rc.colour_difference(obs, ref)
        assert d["object"] <= 3.0 and d["table"] <= 2.0, (task, seed, info["renderer"], d)
        if task.startswith("separating-piles"):
            ours, theirs = rc.target_square_pixels(obs, info["lang_goal"]), rc.target_square_pixels(ref, info["lang_goal"])
            assert abs(ours - theirs) <= 0.25 * theirs, (seed, ours, theirs)


def test_the_default_renderer_is_tinyrenderer_unless_named(monkeypatch):
    from cliport import envs

    monkeypatch.delenv("CLIPORT_RENDERER", raising=False)
    assert envs.default_renderer() == "tiny"
    env = make("place-red-in-green", mode="val")
    try:
        assert env.renderer == "tiny" and env.reset(seed=1)[1]["renderer"] == "tiny"
    finally:
        env.close()
    monkeypatch.setenv("CLIPORT_RENDERER", "tiny")
    assert envs.default_renderer() == "tiny"
    monkeypatch.setenv("CLIPORT_RENDERER", "opengl")
    with pytest.raises(ValueError, match="CLIPORT_RENDERER='opengl'"):
        make("place-red-in-green")
    # an explicit renderer wins over the variable
    env = make("place-red-in-green", renderer="tiny")
    try:
        assert env.renderer == "tiny"
    finally:
        env.close()


def test_egl_ignores_every_lighting_option_but_the_direction():
    # Why the default is TinyRenderer and not EGL matched to it: under EGL no lighting option of
    # getCameraImage but the light direction changes a pixel, so its shading cannot be brought
    # to TinyRenderer's (bench/bench_renderers.py --lighting --light-sweep: the best light
    # direction on a grid leaves 9.5/255 on put-block-in-bowl's objects and 15.5 on hanoi's).
    from cliport.envs import renderers as rc

    changes = {}
    for r in RENDERERS:
        env = make("put-block-in-bowl-seen-colors", mode="val", renderer=r)
        try:
            env.reset(seed=1)
            changes[r] = rc.lighting_sensitivity(env)
        finally:
            env.close()
    if "egl" in changes:
        assert changes["egl"]["lightDirection"] > 5.0, changes["egl"]
        assert all(v == 0.0 for k, v in changes["egl"].items() if k != "lightDirection"), changes["egl"]
    assert all(v > 1.0 for v in changes["tiny"].values()), changes["tiny"]
