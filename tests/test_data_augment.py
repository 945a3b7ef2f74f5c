import math

import numpy as np
import pytest
import torch

from cliport.data.augment import AugmentConfig, sample_transform, transform_matrix, transform_pixel, warp
from cliport.data.dataset import sample_from_episode
from cliport.data.episode import Step, read_episode, write_episode


def test_matrix_matches_original_definition():
    theta, trans, pivot = 0.7, (5.0, -3.0), (80.0, 160.0)
    m = transform_matrix(theta, trans, pivot)
    # the pivot moves by exactly the translation
    np.testing.assert_allclose(m @ [80, 160, 1], [85, 157, 1], atol=1e-12)
    # a point 10 columns right of the pivot rotates by theta in (x, y)
    x, y, _ = m @ [90, 160, 1]
    np.testing.assert_allclose([x, y], [85 + 10 * math.cos(theta), 157 + 10 * math.sin(theta)], atol=1e-12)
    u, v = transform_pixel(m, (160, 90))
    assert (u, v) == pytest.approx((y, x))


def test_sampled_parameters_follow_config():
    rng = np.random.default_rng(0)
    cfg = AugmentConfig(max_tries=1)
    thetas, trans = [], []
    for _ in range(4000):
        tf = sample_transform(rng, [], cfg)  # no pixels: the first draw is always kept
        thetas.append(tf.theta)
        trans.append(tf.trans)
    thetas, trans = np.array(thetas), np.array(trans)
    assert np.std(thetas) == pytest.approx(math.radians(60), rel=0.05)
    assert np.std(trans, axis=0) == pytest.approx([160 / 6, 160 / 6], rel=0.05)
    assert abs(np.mean(thetas)) < 0.05
    no_rot = sample_transform(rng, [], AugmentConfig(rotation=False))
    assert no_rot.theta == 0.0
    narrow = [sample_transform(rng, [], AugmentConfig(theta_sigma=5.0)).theta for _ in range(2000)]
    assert np.std(narrow) == pytest.approx(math.radians(5), rel=0.1)
    assert sample_transform(rng, [(3, 4)], AugmentConfig(enabled=False)).identity


def test_labels_stay_in_frame_rounded_and_unrounded():
    rng = np.random.default_rng(1)
    for _ in range(300):
        pix = [(int(rng.integers(0, 320)), int(rng.integers(0, 160))) for _ in range(2)]
        tf = sample_transform(rng, pix)
        assert not tf.identity
        for p, q in zip(pix, tf.pixels):
            raw = transform_pixel(tf.matrix, p)
            assert 0 <= raw[0] < 320 and 0 <= raw[1] < 160
            assert 0 <= q[0] < 320 and 0 <= q[1] < 160
            assert q == (int(np.round(raw[0])), int(np.round(raw[1])))


def test_reproducible_per_generator_seed():
    a = sample_transform(np.random.default_rng(7), [(100, 50), (200, 80)])
    b = sample_transform(np.random.default_rng(7), [(100, 50), (200, 80)])
    np.testing.assert_array_equal(a.matrix, b.matrix)
    assert a.pixels == b.pixels


def test_warp_moves_content_with_the_labels():
    rng = np.random.default_rng(2)
    for _ in range(25):
        img = torch.zeros(6, 320, 160)
        pick = (int(rng.integers(10, 310)), int(rng.integers(10, 150)))
        place = (int(rng.integers(10, 310)), int(rng.integers(10, 150)))
        u, v = pick
        img[:3, u - 4:u + 5, v - 4:v + 5] = 255.0
        img[3:, u - 4:u + 5, v - 4:v + 5] = 0.1
        u2, v2 = place
        img[1, u2 - 4:u2 + 5, v2 - 4:v2 + 5] = 200.0
        tf = sample_transform(rng, [pick, place])
        out = warp(img, tf.matrix)
        (pu, pv), (qu, qv) = tf.pixels
        assert out[0, pu, pv] > 200 and out[3, pu, pv] > 0.08  # the bright square is at the new pick
        assert out[1, qu, qv] > 150 and out[0, qu, qv] < 60 or _overlap(pick, place)
        # only a square's worth of bright pixels remains (plus interpolation fringe)
        assert (out[0] > 128).sum() < 2 * 81


def _overlap(a, b):
    return abs(a[0] - b[0]) < 10 and abs(a[1] - b[1]) < 10


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_warp_matches_grid_sample_reference(mode):
    import torch.nn.functional as F

    rng = np.random.default_rng(5)
    img = torch.from_numpy(rng.uniform(0, 255, size=(2, 6, 320, 160)).astype(np.float32))
    m = transform_matrix(0.613, (12.3, -7.7), (80, 160))
    inv = np.linalg.inv(m)
    ys, xs = np.meshgrid(np.arange(320.0), np.arange(160.0), indexing="ij")
    sx = inv[0, 0] * xs + inv[0, 1] * ys + inv[0, 2]
    sy = inv[1, 0] * xs + inv[1, 1] * ys + inv[1, 2]
    grid = torch.from_numpy(np.stack([sx * 2 / 159 - 1, sy * 2 / 319 - 1], -1)).float()[None].expand(2, -1, -1, -1)
    ref = F.grid_sample(img, grid, mode=mode, padding_mode="zeros", align_corners=True)
    out = warp(img, m, mode)
    if mode == "bilinear":
        torch.testing.assert_close(out, ref, atol=2e-2, rtol=1e-3)  # grid_sample takes float32 coordinates
    else:
        assert (out == ref).float().mean() > 0.999
    np.testing.assert_array_equal(warp(img.numpy(), m, mode), out.numpy())


def test_warp_zero_border_and_identity():
    img = torch.full((3, 320, 160), 100.0)
    m = transform_matrix(0.0, (40.0, 0.0), (80, 160))  # shift right by 40 columns
    out = warp(img, m)
    assert out[:, :, :39].abs().max() == 0 and out[:, :, 41:].min() > 99.99
    np.testing.assert_array_equal(warp(img, np.eye(3)).numpy(), img.numpy())
    u8 = torch.full((3, 320, 160), 7, dtype=torch.uint8)
    assert warp(u8, m).dtype == torch.uint8
    near = warp(torch.arange(320 * 160.0).reshape(1, 320, 160), transform_matrix(0.0, (3.0, 2.0), (80, 160)), "nearest")
    assert near[0, 10, 10] == (10 - 2) * 160 + (10 - 3)


def _episode(tmp_path, seq_goal=False):
    steps = []
    blocks = [(60, 40), (150, 100), (250, 60)]
    for t in range(3):
        color = np.zeros((320, 160, 3), np.uint8)
        height = np.zeros((320, 160), np.float32)
        for k, (u, v) in enumerate(blocks):
            color[u - 4:u + 5, v - 4:v + 5] = (255, 60 * k, 10 * t)
            height[u - 4:u + 5, v - 4:v + 5] = 0.02 * (k + 1)
        action = None
        if t < 2:
            pu, pv = blocks[t]
            qu, qv = blocks[t + 1]
            x = lambda v_: 0.25 + v_ * 0.003125  # noqa: E731
            y = lambda u_: -0.5 + u_ * 0.003125  # noqa: E731
            action = {"pick": [x(pv), y(pu), 0.02, 0.0], "place": [x(qv), y(qu), 0.02, 0.4 * (t + 1)]}
        steps.append(Step(color=color, height=height, info={"lang_goal": f"go {t}"}, action=action, reward=0.5 * (t > 0)))
    path = tmp_path / "ep.npz"
    write_episode(path, steps, {"task": "stack-seq" if seq_goal else "stack", "split": "train", "seed": 0})
    return read_episode(path)


def test_sample_labels_follow_oracle_poses(tmp_path):
    ep = _episode(tmp_path)
    s = sample_from_episode(ep, 1, goal="language")
    assert s["image"].shape == (6, 320, 160) and s["image"].dtype == torch.float32
    assert s["pick"].tolist() == [150, 100] and s["place"].tolist() == [250, 60]
    assert s["pick_theta"].item() == 0.0
    assert s["place_theta"].item() == pytest.approx(-0.8)  # policy angle -yaw, relative to the pick
    assert s["goal"] == "go 1"
    assert s["image"][0, 150, 100] == 255 and s["image"][3, 150, 100] == pytest.approx(0.04, abs=1e-4)
    torch.testing.assert_close(s["image"][4], s["image"][3])


@pytest.mark.parametrize("seq", [False, True])
def test_goal_image_is_transformed_identically(tmp_path, seq):
    ep = _episode(tmp_path, seq_goal=seq)
    rng = np.random.default_rng(4)
    plain = sample_from_episode(ep, 0, goal="image", seq=seq)
    target = 1 if seq else 2
    torch.testing.assert_close(plain["goal"][:3], torch.from_numpy(ep.color[target]).permute(2, 0, 1).float())
    for _ in range(5):
        state = rng.bit_generator.state
        aug = sample_from_episode(ep, 0, goal="image", seq=seq, augment=AugmentConfig(), rng=rng)
        rng2 = np.random.default_rng()
        rng2.bit_generator.state = state
        tf = sample_transform(rng2, [ep.pick_pix[0], ep.place_pix[0]], AugmentConfig())
        torch.testing.assert_close(aug["image"], warp(plain["image"], tf.matrix))
        torch.testing.assert_close(aug["goal"], warp(plain["goal"], tf.matrix))
        assert aug["pick"].tolist() == list(tf.pixels[0]) and aug["place"].tolist() == list(tf.pixels[1])
        assert aug["place_theta"] == plain["place_theta"]  # rotation labels unchanged
        pu, pv = tf.pixels[0]
        assert aug["image"][0, pu, pv] > 200  # the picked block is under the new label


def test_config_coercion_errors():
    assert AugmentConfig.coerce(True).enabled and not AugmentConfig.coerce(None).enabled
    assert AugmentConfig.coerce({"rotation": False}).rotation is False
    with pytest.raises(ValueError, match="did you mean 'theta_sigma'"):
        AugmentConfig.coerce({"theta_sigm": 3})
    with pytest.raises(ValueError, match="interpolation"):
        AugmentConfig(interpolation="cubic")
