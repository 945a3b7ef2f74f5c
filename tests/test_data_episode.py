import json
import zipfile

import numpy as np
import pytest

from cliport.data.cli import data_main
from cliport.data.episode import (
    HEIGHT_UNIT,
    EpisodeError,
    Step,
    decode_height,
    encode_height,
    episode_arrays,
    read_episode,
    read_episode_meta,
    write_episode,
)
from cliport.data.manifest import verify_dataset
from cliport.geometry import pix_to_xyz, xyz_to_pix


def _steps(rng, t_count=3, cameras=False):
    steps = []
    for t in range(t_count):
        color = rng.integers(0, 256, size=(320, 160, 3), dtype=np.uint8)
        height = rng.uniform(0, 0.28, size=(320, 160)).astype(np.float32)
        last = t == t_count - 1
        action = None if last else {
            "pick": [0.4 + 0.01 * t, -0.1, 0.02, 0.0],
            "place": [0.6, 0.2 - 0.05 * t, 0.05, 0.3 * (t + 1)],
        }
        steps.append(Step(
            color=color, height=height, action=action, reward=0.0 if t == 0 else 0.5,
            info={"lang_goal": f"instruction {t}", "objects": {5: (np.array([0.5, 0.1, 0.02]), (0, 0, 0, 1))}},
            camera_color=rng.integers(0, 256, size=(3, 8, 10, 3), dtype=np.uint8) if cameras else None,
            camera_depth=rng.uniform(0, 2, size=(3, 8, 10)).astype(np.float32) if cameras else None,
        ))
    return steps


META = {"task": "demo-task", "split": "train", "seed": 4}


def test_round_trip_identical_arrays(tmp_path):
    rng = np.random.default_rng(0)
    steps = _steps(rng, cameras=True)
    path = tmp_path / "ep.npz"
    write_episode(path, steps, META)
    ep = read_episode(path)
    assert ep.n_steps == 3 and ep.n_actions == 2
    for t, s in enumerate(steps):
        np.testing.assert_array_equal(ep.color[t], s.color)
        np.testing.assert_allclose(ep.height_m(t), s.height, atol=HEIGHT_UNIT / 2 + 1e-7)
        np.testing.assert_array_equal(ep.camera_color[t], s.camera_color)
        np.testing.assert_array_equal(ep.camera_depth[t], s.camera_depth)
        assert ep.instructions[t] == f"instruction {t}"
    np.testing.assert_allclose(ep.pick_pose[0], [0.4, -0.1, 0.02, 0.0], atol=1e-6)
    assert tuple(ep.pick_pix[0]) == xyz_to_pix([0.4, -0.1, 0.02])
    assert tuple(ep.place_pix[1]) == xyz_to_pix([0.6, 0.15, 0.05])
    np.testing.assert_allclose(ep.place_theta[:2], [-0.3, -0.6], atol=1e-6)
    assert np.isnan(ep.pick_pose[-1]).all() and (ep.pick_pix[-1] == -1).all()
    # The policy input of a step (the image-goal evaluation reads the last one) is what the
    # environment's observation would give the policy.
    from cliport.envs import policy_input

    for t in (0, -1):
        np.testing.assert_array_equal(ep.image(t), policy_input(ep.observation(t)))
    np.testing.assert_allclose(ep.reward, [0.0, 0.5, 0.5])
    assert ep.infos[0]["objects"]["5"][0] == pytest.approx([0.5, 0.1, 0.02])
    assert ep.seed == 4 and ep.task == "demo-task"
    # writing the decoded episode again gives identical arrays
    path2 = tmp_path / "ep2.npz"
    write_episode(path2, episode_arrays(ep))
    ep2 = read_episode(path2)
    for key in ("color", "height", "pick_pose", "place_pix", "reward", "camera_depth"):
        np.testing.assert_array_equal(getattr(ep2, key), getattr(ep, key))
    assert ep2.meta == ep.meta
    # plain numpy reads it without this package and without pickle
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(f["meta"].tobytes())
        assert f["color"].dtype == np.uint8 and meta["seed"] == 4
    assert read_episode_meta(path)["instructions"][1] == "instruction 1"


def test_height_precision_keeps_pix_to_xyz():
    rng = np.random.default_rng(1)
    h = rng.uniform(0, 0.28, size=(320, 160))
    back = decode_height(encode_height(h))
    assert np.abs(back - h).max() <= HEIGHT_UNIT / 2 + 1e-7
    for u, v in [(0, 0), (100, 50), (319, 159)]:
        a, b = pix_to_xyz((u, v), h), pix_to_xyz((u, v), back)
        assert a[:2] == b[:2] and abs(a[2] - b[2]) < 1e-4
    with pytest.raises(ValueError, match="NaN"):
        encode_height(np.full((2, 2), np.nan))


def test_no_pickle_anywhere_in_file(tmp_path):
    path = tmp_path / "ep.npz"
    write_episode(path, _steps(np.random.default_rng(2), 2), META)
    with zipfile.ZipFile(path) as z:
        for name in z.namelist():
            header = z.read(name)[:128]
            assert b"'descr': '|O'" not in header  # no object arrays


def test_truncated_file_error_names_file(tmp_path):
    path = tmp_path / "ep.npz"
    write_episode(path, _steps(np.random.default_rng(3)), META)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(EpisodeError) as e:
        read_episode(path)
    assert str(path) in str(e.value) and "truncated" in str(e.value)


def test_corrupted_file_error_names_file_and_field(tmp_path):
    path = tmp_path / "ep.npz"
    write_episode(path, _steps(np.random.default_rng(4)), META)
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("color.npy")
    # flip bytes inside the compressed color array (after its local header)
    start = info.header_offset + 30 + len(info.filename) + 200
    for i in range(start, start + 64):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(EpisodeError) as e:
        read_episode(path)
    assert str(path) in str(e.value) and "'color'" in str(e.value)


def test_missing_or_malformed_fields(tmp_path):
    path = tmp_path / "ep.npz"
    arrays = episode_arrays(read_episode(_write(tmp_path / "ok.npz")))
    bad = dict(arrays)
    del bad["reward"]
    write_episode(path, bad)
    with pytest.raises(EpisodeError, match="missing field"):
        read_episode(path)
    bad = dict(arrays, height=arrays["height"].astype(np.float32))
    write_episode(path, bad)
    with pytest.raises(EpisodeError, match="'height'"):
        read_episode(path)
    bad = dict(arrays, meta={**arrays["meta"], "version": 99})
    write_episode(path, bad)
    with pytest.raises(EpisodeError, match="meta.version"):
        read_episode(path)
    with pytest.raises(EpisodeError, match="does not exist"):
        read_episode(tmp_path / "nope.npz")


def _write(path):
    write_episode(path, _steps(np.random.default_rng(5)), META)
    return path


def test_invalid_steps_rejected(tmp_path):
    steps = _steps(np.random.default_rng(6))
    steps[0].action = {"pick": [0.4, 0.0, 0.0], "place": [0.5, 0, 0, 0]}
    with pytest.raises(ValueError, match="step 0: action.pick"):
        write_episode(tmp_path / "x.npz", steps, META)
    steps = _steps(np.random.default_rng(6))
    steps[1].action = None
    with pytest.raises(ValueError, match="only the last step"):
        write_episode(tmp_path / "x.npz", steps, META)
    assert not list(tmp_path.iterdir())


def test_bytes_per_step_is_small(tmp_path):
    # a scene-like image: flat table, a few blocks (real renders compress similarly)
    rng = np.random.default_rng(7)
    steps = []
    for t in range(4):
        color = np.full((320, 160, 3), (80, 80, 85), np.uint8)
        color += rng.integers(0, 6, size=color.shape, dtype=np.uint8)
        height = np.zeros((320, 160), np.float32)
        for _ in range(6):
            u, v = rng.integers(10, 300), rng.integers(10, 140)
            color[u:u + 13, v:v + 13] = rng.integers(0, 256, 3)
            height[u:u + 13, v:v + 13] = 0.04
        steps.append(Step(color=color, height=height, info={"lang_goal": "x"},
                          action=None if t == 3 else {"pick": [0.5, 0, 0.02, 0], "place": [0.5, 0.1, 0.02, 0]}))
    size = write_episode(tmp_path / "ep.npz", steps, META)
    assert size / 4 < 300_000
    assert 6.45e6 / (size / 4) > 20


def test_verify_cli_reports_bad_file(tmp_path, capsys):
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from cliport.data.demos import generate
    from helpers import fake_env_factory

    rep = generate("fake-task", "val", 3, tmp_path, env_factory=fake_env_factory, progress=False)
    assert data_main(["verify", str(rep.path)]) == 0
    assert data_main(["verify", str(tmp_path)]) == 0
    assert data_main(["info", str(rep.path)]) == 0
    from cliport.cli import main

    assert main(["data", "info", str(tmp_path)]) == 0  # through the `cliport` dispatcher
    out = capsys.readouterr().out
    assert '"n_episodes": 3' in out and '"split": "val"' in out
    victim = rep.path / "episodes" / f"seed-{rep.seeds[1]:06d}.npz"
    data = victim.read_bytes()
    victim.write_bytes(data[:-100])
    assert data_main(["verify", str(rep.path)]) == 1
    err = capsys.readouterr().err
    assert str(victim) in err and "truncated" in err
    res = verify_dataset(rep.path)
    assert not res.ok and len(res.problems) == 1
    (rep.path / "episodes" / "stray.npz").write_bytes(b"x")
    assert any("not listed" in p for p in verify_dataset(rep.path).problems)
