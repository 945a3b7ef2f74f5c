"""Training-memory switches (cliport.memory): activation checkpointing of the streams, the Adam
implementations and Adam inside the backward pass give the numbers of the plain training step.

A small two-stream policy: LingUNet streams over a frozen shared torchvision ResNet-18 (random
init, not part of the state dict) and the tiny test encoders, on a 64 x 32 input with 4 place
rotations of 32-pixel crops.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

import cliport
import test_streams  # noqa: F401  (registers the tiny_vision and tiny_text test encoders)
from cliport import memory
from cliport import train as tr
from cliport.train_args import build_parser

RESNET18 = {"type": "torchvision", "model": "resnet18", "weights": None}
SPEC = {
    "type": "pick_place",
    "goal": "language",
    "streams": {
        "type": "two_stream",
        "laterals": False,
        "spatial": {"type": "lingunet", "vision": {"type": "tiny_vision"}, "text": {"type": "tiny_text"}},
        "semantic": {"type": "lingunet", "vision": RESNET18, "text": {"type": "tiny_text"}},
    },
    "pick": {"type": "attention", "n_rotations": 1, "output_fusion": {"type": "add"}},
    "place": {"type": "transport", "n_rotations": 4, "crop_size": 32, "kernel_dim": 3,
              "output_fusion": {"type": "conv"}},
}
WRAPPED = "._checkpoint_wrapped_module"


def _batch(seed: int = 0, b: int = 2) -> dict:
    g = torch.Generator().manual_seed(seed)
    scale = torch.tensor([255.0] * 3 + [0.1] * 3).view(1, 6, 1, 1)
    return {"image": torch.rand(b, 6, 64, 32, generator=g) * scale,
            "pick": torch.stack([torch.randint(4, 60, (b,), generator=g), torch.randint(4, 28, (b,), generator=g)], 1),
            "place": torch.stack([torch.randint(4, 60, (b,), generator=g), torch.randint(4, 28, (b,), generator=g)], 1),
            "pick_theta": torch.zeros(b), "place_theta": torch.rand(b, generator=g) * 6.28,
            "goal": [f"put block {i} in the bowl" for i in range(b)]}


def _policy(seed: int = 0):
    return tr.build_policy(SPEC, seed)


def _grads(policy) -> dict[str, torch.Tensor]:
    return {n.replace(WRAPPED, ""): p.grad.clone() for n, p in policy.named_parameters() if p.requires_grad}


def _losses_and_grads(policy, batch, autocast: torch.dtype | None = None):
    policy.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=autocast or torch.bfloat16, enabled=autocast is not None):
        losses = policy(batch)
    losses["total"].float().backward()
    return {k: float(v) for k, v in losses.items()}, _grads(policy)


@pytest.mark.parametrize("level", memory.CHECKPOINT_LEVELS)
def test_checkpointing_gives_the_same_losses_gradients_and_batchnorm_statistics(level):
    plain, ckpt = _policy(), _policy()
    keys = list(plain.state_dict())
    names = memory.apply_activation_checkpointing(ckpt, level)
    streams = ["pick.fcn.spatial", "pick.fcn.semantic", "place.key.spatial", "place.key.semantic",
               "place.query.spatial", "place.query.semantic"]
    blocks = [n for n in names if ".ups." in n or ".tail." in n]
    if level == "streams":
        assert names == streams
    elif level == "blocks":
        assert len(names) > 20 and blocks == names
    else:  # every block inside its stream's wrapper
        assert [n for n in names if n not in blocks] == streams and len(blocks) > 20
        assert all(n.split(WRAPPED)[0] in streams for n in blocks)
    assert list(ckpt.state_dict()) == keys  # checkpoint files are unchanged
    # The segments really are recomputed in backward: a wrapped module starts twice per step (a
    # pre-hook: torch stops a recomputation early once it has the tensors backward needs, so the
    # second run need not finish).
    inner = ckpt.get_submodule(names[-1] + WRAPPED)
    calls = []
    inner.register_forward_pre_hook(lambda *_: calls.append(1))
    batch = _batch()
    want, want_grads = _losses_and_grads(plain, batch)
    got, got_grads = _losses_and_grads(ckpt, batch)
    # nested: the forward pass, the stream's recomputation, the block's own recomputation
    assert len(calls) == (3 if level == "nested" else 2)
    assert got == pytest.approx(want, rel=1e-6)
    # Every trainable parameter has a gradient, the ones whose segment input (the image, the
    # frozen encoder's features) needs none included, and it is the plain model's.
    assert got_grads.keys() == want_grads.keys() and len(want_grads) == len(ckpt.trainable_parameters())
    for name, g in want_grads.items():
        torch.testing.assert_close(got_grads[name], g, rtol=1e-5, atol=1e-9, msg=name)
    # BatchNorm statistics (the U-Net steps have BatchNorm) moved once, as without checkpointing.
    sd_plain, sd_ckpt = plain.state_dict(), ckpt.state_dict()
    stats = [k for k in keys if k.endswith("running_mean")]
    assert stats and all(float(sd_plain[k].abs().sum()) > 0 for k in stats)
    for k in keys:
        torch.testing.assert_close(sd_ckpt[k], sd_plain[k], rtol=1e-6, atol=1e-9, msg=k)
    with pytest.raises(ValueError, match="already checkpointed"):
        memory.apply_activation_checkpointing(ckpt, level)


def test_checkpointing_composes_with_bf16_autocast_and_channels_last():
    plain, ckpt = _policy(), _policy()
    memory.apply_activation_checkpointing(ckpt, "blocks")
    for p in (plain, ckpt):
        p.to(memory_format=torch.channels_last)
    batch = _batch(1)
    want, want_grads = _losses_and_grads(plain, batch, torch.bfloat16)
    got, got_grads = _losses_and_grads(ckpt, batch, torch.bfloat16)
    assert got == pytest.approx(want, rel=1e-5)
    for name, g in want_grads.items():
        torch.testing.assert_close(got_grads[name], g, rtol=1e-4, atol=1e-7, msg=name)


def test_unknown_level_and_a_policy_without_streams_are_refused():
    with pytest.raises(ValueError, match="expected one of streams, blocks, nested, got 'layers'"):
        memory.apply_activation_checkpointing(_policy(), "layers")
    with pytest.raises(ValueError, match="Sequential has no Stream module"):
        memory.apply_activation_checkpointing(nn.Sequential(nn.Linear(2, 2)), "streams")


def test_a_checkpointed_policy_saves_and_loads_like_a_plain_one(tmp_path):
    policy = _policy()
    memory.apply_activation_checkpointing(policy, "streams")
    opt = memory.make_adam(policy.trainable_parameters(), 1e-3)
    _losses_and_grads(policy, _batch())
    opt.step()
    cliport.save(policy, tmp_path / "trained")
    loaded = cliport.load(tmp_path / "trained")  # a plain policy
    assert memory.checkpointed_modules(loaded) == []
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0, msg=k)
    again = _policy(seed=5)  # other weights, checkpointed, then loaded through the wrappers
    memory.apply_activation_checkpointing(again, "blocks")
    again.load_state_dict(loaded.state_dict())
    for p in (policy, loaded, again):
        p.eval()
    with torch.no_grad():
        batch = _batch(2)
        want = loaded(batch)["total"]
        assert float(policy(batch)["total"]) == float(want) == float(again(batch)["total"])


# ----------------------------------------------------------------------------- optimizer


def _tiny_net(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Conv2d(3, 8, 3), nn.ReLU(), nn.Conv2d(8, 4, 3), nn.Flatten(), nn.Linear(4 * 8 * 8, 5))


def _train_tiny(opt_factory, steps: int = 4) -> tuple[nn.Module, object]:
    net = _tiny_net()
    opt = opt_factory(list(net.parameters()))
    g = torch.Generator().manual_seed(3)
    for _ in range(steps):
        x = torch.randn(6, 3, 12, 12, generator=g)
        net(x).square().mean().backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    return net, opt


@pytest.mark.parametrize("impl", memory.ADAM_IMPLS)
def test_adam_implementations_give_the_parameters_of_plain_adam(impl):
    want, _ = _train_tiny(lambda ps: torch.optim.Adam(ps, lr=1e-2))
    got, opt = _train_tiny(lambda ps: memory.make_adam(ps, 1e-2, impl))
    group = opt.param_groups[0]
    assert (group["foreach"], group["fused"]) == {"for-loop": (False, False), "foreach": (True, False),
                                                 "fused": (False, True)}[impl]
    for a, b in zip(got.parameters(), want.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_saved_adam_state_loads_with_this_runs_implementation():
    _, fused = _train_tiny(lambda ps: memory.make_adam(ps, 1e-2, "fused"))
    other = memory.make_adam(list(_tiny_net().parameters()), 1e-2, "for-loop")
    memory.load_adam_state(other, fused.state_dict(), "for-loop")
    assert (other.param_groups[0]["foreach"], other.param_groups[0]["fused"]) == (False, False)
    torch.testing.assert_close(other.state_dict()["state"], fused.state_dict()["state"])


def test_optimizer_in_backward_gives_the_parameters_and_state_of_the_normal_step():
    want, normal = _train_tiny(lambda ps: memory.make_adam(ps, 1e-2, "fused"))
    # The gradients are applied and freed during backward: none is left for step().
    got, inback = _train_tiny(lambda ps: memory.OptimizerInBackward(ps, 1e-2, "fused"))
    assert all(p.grad is None for p in got.parameters())
    for a, b in zip(got.parameters(), want.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    sd = inback.state_dict()
    assert sd["param_groups"] == normal.state_dict()["param_groups"]
    torch.testing.assert_close(sd["state"], normal.state_dict()["state"], rtol=1e-6, atol=1e-7)
    # Checkpoints move both ways between the two.
    fresh = memory.OptimizerInBackward(list(_tiny_net().parameters()), 1e-2, "for-loop")
    fresh.load_state_dict(normal.state_dict())
    torch.testing.assert_close(fresh.state_dict()["state"], normal.state_dict()["state"])
    back = memory.make_adam(list(_tiny_net().parameters()), 1e-2, "fused")
    back.load_state_dict(sd)
    with pytest.raises(ValueError, match="optimizer state for 5 parameters in 1 groups, expected one group of 6"):
        fresh.load_state_dict({"state": {}, "param_groups": [{**sd["param_groups"][0], "params": list(range(5))}]})


def test_optimizer_in_backward_with_checkpointing_matches_the_normal_step_on_the_policy():
    # One thread: with two, the recomputed and the kept activations' reductions are split
    # differently, and a few of 10^5 weights differ by up to 4e-6 after two Adam steps (0.4 % of
    # one step), which is the threads' summation order, not the step.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _optimizer_in_backward_matches(_batch(4))
    finally:
        torch.set_num_threads(threads)


def _optimizer_in_backward_matches(batch):
    plain, fast = _policy(), _policy()
    memory.apply_activation_checkpointing(fast, "blocks")
    opt_a = memory.make_adam(plain.trainable_parameters(), 1e-3, "for-loop")
    opt_b = memory.OptimizerInBackward(fast.trainable_parameters(), 1e-3, "fused")
    for _ in range(2):
        for policy, opt in ((plain, opt_a), (fast, opt_b)):
            policy(batch)["total"].backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
    got = fast.state_dict()
    for k, v in plain.state_dict().items():
        torch.testing.assert_close(got[k], v, rtol=1e-5, atol=1e-6, msg=k)


def test_optimizer_in_backward_refuses_fp16_and_data_parallel(tmp_path):
    with pytest.raises(ValueError, match="--amp fp16: the gradient scaler"):
        memory.check_in_backward(amp="fp16", world=1)
    with pytest.raises(ValueError, match="data-parallel training"):
        memory.check_in_backward(amp="bf16", world=2)
    memory.check_in_backward(amp="bf16", world=1)
    with pytest.raises(ValueError, match="--amp fp16"):
        tr.train(SPEC, "fake", 1, 2, tmp_path / "run", sampler=_Sampler(), amp="fp16", optimizer_in_backward=True,
                 progress=False, device="cpu")
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- train() and the CLI


class _Sampler:
    """Training batches without a dataset: sample j of step s from a generator seeded (s, j)."""

    def step_batch(self, step, indices):
        parts = [_batch(1000 * step + j, 1) for j in indices]
        out = {k: torch.cat([p[k] for p in parts]) for k in parts[0] if k != "goal"}
        out["goal"] = [g for p in parts for g in p["goal"]]
        return out

    def batch(self, seed_words):  # the sampler interface of older trainers: [seed, step, index] each
        return self.step_batch(seed_words[0][1], [w[2] for w in seed_words])


def test_train_flags_train_like_the_default_run(tmp_path):
    from safetensors.torch import load_file

    kw = dict(sampler=_Sampler(), save_steps=[2], progress=False, device="cpu", batch_size=2)
    plain = tr.train(SPEC, "fake", 1, 2, tmp_path / "plain", adam_impl="for-loop", **kw)
    fast = tr.train(SPEC, "fake", 1, 2, tmp_path / "fast", activation_checkpointing="blocks",
                    optimizer_in_backward=True, **kw)
    np.testing.assert_allclose([r["total"] for r in fast.losses], [r["total"] for r in plain.losses], rtol=1e-5)
    run = json.loads((tmp_path / "fast" / "run.json").read_text())
    assert (run["activation_checkpointing"], run["adam_impl"], run["optimizer_in_backward"]) == ("blocks", "fused", True)
    a = load_file(str(tmp_path / "plain" / "checkpoints" / "step-0000002" / "weights.safetensors"))
    b = load_file(str(tmp_path / "fast" / "checkpoints" / "step-0000002" / "weights.safetensors"))
    assert a.keys() == b.keys()
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-5
    # The run resumes with the normal step from the in-backward run's optimizer state.
    more = tr.train(SPEC, "fake", 1, 3, tmp_path / "fast", **kw)
    assert more.resumed_from == 2 and [r["step"] for r in more.losses] == [3]
    with pytest.raises(ValueError, match="activation_checkpointing: expected one of streams, blocks, nested"):
        tr.train(SPEC, "fake", 1, 2, tmp_path / "bad", activation_checkpointing="all", **kw)
    with pytest.raises(ValueError, match="adam_impl: expected one of for-loop, foreach, fused"):
        tr.train(SPEC, "fake", 1, 2, tmp_path / "bad", adam_impl="sgd", **kw)


def test_cli_flags_reach_train(monkeypatch, tmp_path):
    args = build_parser().parse_args(["--preset", "cliport", "--task", "t", "--demos", "1", "--steps", "1",
                                      "--out", "o"])
    assert (args.activation_checkpointing, args.adam_impl, args.optimizer_in_backward) == (None, None, False)
    # the parser (kept free of torch) lists the levels and Adam implementations of cliport.memory
    choices = {a.dest: a.choices for a in build_parser()._actions}
    assert tuple(choices["activation_checkpointing"]) == memory.CHECKPOINT_LEVELS
    assert tuple(choices["adam_impl"]) == memory.ADAM_IMPLS
    seen = {}

    def fake_train(config):
        seen.update(vars(config))
        return tr.TrainResult(run_dir=tmp_path, steps=1, resumed_from=1, checkpoints=[])

    monkeypatch.setattr(tr, "train", fake_train)
    base = ["--preset", "cliport", "--task", "t", "--demos", "1", "--steps", "1", "--out", str(tmp_path)]
    assert tr.main(base + ["--activation-checkpointing", "--adam-impl", "foreach", "--optimizer-in-backward"]) == 0
    assert (seen["activation_checkpointing"], seen["adam_impl"], seen["optimizer_in_backward"]) == ("streams", "foreach", True)
    assert tr.main(base + ["--activation-checkpointing", "blocks"]) == 0
    assert (seen["activation_checkpointing"], seen["adam_impl"], seen["optimizer_in_backward"]) == ("blocks", memory.DEFAULT_ADAM_IMPL, False)
    returned = []
    monkeypatch.setattr("cliport.allocator.return_freed_memory", lambda: returned.append(1) or True)
    assert tr.main(base + ["--low-memory"]) == 0
    assert (seen["activation_checkpointing"], seen["adam_impl"], seen["optimizer_in_backward"]) == ("nested", memory.DEFAULT_ADAM_IMPL, True)
    assert returned == [1]
    assert tr.main(base + ["--low-memory", "--activation-checkpointing", "streams"]) == 0
    assert (seen["activation_checkpointing"], seen["optimizer_in_backward"]) == ("streams", True)
    with pytest.raises(SystemExit):
        build_parser().parse_args(base + ["--adam-impl", "sgd"])
