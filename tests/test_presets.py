"""Every shipped preset validates, builds and trains at full size with random weights (offline)."""
import json

import pytest
import torch

import cliport
from cliport.describe import describe, frozen_models, main as describe_main
from cliport.registry import SpecError
from cliport.specs import load_spec, without_pretrained

H, W = 320, 160
PRESETS = cliport.list_presets()
VOCAB = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "put", "the", "red", "blue", "block", "in", "a", "bowl",
         "pack", "all", "box", "brown", "move", "ring", "to", "on", "green", "."]


@pytest.fixture(scope="module")
def vocab_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("tokenizer") / "vocab.txt"
    path.write_text("\n".join(VOCAB) + "\n")
    return str(path)


def offline_spec(name, vocab_file, overrides=()):
    """The preset with random weights and, for DistilBERT, a tokenizer written by the test."""
    spec = without_pretrained(load_spec(name, list(overrides)))

    def visit(node):
        if isinstance(node, dict):
            if node.get("type") == "distilbert":
                node["tokenizer"] = vocab_file
            for value in node.values():
                visit(value)

    visit(spec)
    return spec


def make_batch(policy, batch_size, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.cat([torch.rand(batch_size, 3, H, W, generator=g) * 255,
                       torch.rand(batch_size, 1, H, W, generator=g).expand(-1, 3, -1, -1) * 0.1], dim=1)
    batch = {
        "image": image,
        "pick": torch.stack([torch.randint(40, H - 40, (batch_size,), generator=g),
                             torch.randint(40, W - 40, (batch_size,), generator=g)], dim=1),
        "pick_theta": torch.zeros(batch_size),
        "place": torch.stack([torch.randint(40, H - 40, (batch_size,), generator=g),
                              torch.randint(40, W - 40, (batch_size,), generator=g)], dim=1),
        "place_theta": torch.rand(batch_size, generator=g) * 6.28,
    }
    if policy.goal_kind == "language":
        batch["goal"] = ["put the red block in a blue bowl", "pack all the blue blocks in the brown box",
                         "move the green ring to the middle of the stand"][:batch_size]
    elif policy.goal_kind == "image":
        batch["goal"] = image.flip(-1).contiguous()
    return batch


def test_presets_are_listed():
    expected = {"cliport", "transporter", "clip_only", "rn50_bert", "untrained_rn50_bert", "image_goal",
                "transporter_lang", "cliport_woskip", "cliport_nolang", "cliport_nolat", "cliport_film"}
    assert expected <= set(PRESETS)


@pytest.mark.parametrize("name", [p for p in PRESETS if p != "cliport"])
def test_each_preset_is_a_diff_from_cliport(name):
    from importlib import resources

    import yaml

    text = resources.files("cliport.presets").joinpath(f"{name}.yaml").read_text()
    assert yaml.safe_load(text).get("extends") is not None


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_validates(name):
    resolved = cliport.validate(load_spec(name))
    assert resolved["type"] == "pick_place"
    # the resolved spec is plain data (it is saved beside checkpoints)
    assert json.loads(json.dumps(resolved)) == resolved


@pytest.mark.slow
@pytest.mark.parametrize("name", PRESETS)
def test_preset_forward_backward_full_size(name, vocab_file):
    torch.manual_seed(0)
    policy = cliport.create_policy(offline_spec(name, vocab_file))
    policy.train()
    batch = make_batch(policy, 1)
    goal = batch.get("goal")
    pick_logits = policy.pick(batch["image"], goal)
    place_logits = policy.place(batch["image"], goal, pivot=batch["pick"])
    assert pick_logits.shape == (1, 1, H, W)
    assert place_logits.shape == (1, 36, H, W)
    losses = policy.loss(batch)
    assert set(losses) == {"pick", "place", "total"}
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    trainable = policy.trainable_parameters()
    assert trainable, "a policy must have trainable parameters"
    # Every trainable tensor is connected to the loss. (Some gradients are exactly zero at random
    # init behind inactive ReLUs, and a bias shifting all logits equally has none, so only the
    # total is required to be non-zero.)
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"no gradient reached {missing[:5]}"
    assert sum(float(p.grad.abs().sum()) for p in trainable) > 0
    for model in frozen_models(policy):
        assert all(p.grad is None for p in model.parameters())
        assert not model.training, "frozen encoders stay in eval mode"
    # frozen weights are kept out of the policy's own parameters and state
    frozen_ids = {id(p) for m in frozen_models(policy) for p in m.parameters()}
    assert not frozen_ids & {id(p) for p in policy.parameters()}


@pytest.mark.slow
def test_batch_equals_single_calls_and_save_load_roundtrip(tmp_path, vocab_file):
    torch.manual_seed(0)
    policy = cliport.create_policy(offline_spec("cliport", vocab_file)).eval()
    batch = make_batch(policy, 3, seed=1)
    with torch.no_grad():
        pick = policy.pick(batch["image"], batch["goal"])
        place = policy.place(batch["image"], batch["goal"], pivot=batch["pick"])
        for b in range(3):
            one_pick = policy.pick(batch["image"][b:b + 1], batch["goal"][b:b + 1])
            one_place = policy.place(batch["image"][b:b + 1], batch["goal"][b:b + 1], pivot=batch["pick"][b:b + 1])
            torch.testing.assert_close(pick[b:b + 1], one_pick, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(place[b:b + 1], one_place, rtol=1e-4, atol=1e-4)
    cliport.save(policy, tmp_path / "model")
    saved = json.loads((tmp_path / "model" / "spec.json").read_text())
    assert saved["spec"] == policy.spec
    loaded = cliport.load(tmp_path / "model").eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded.pick(batch["image"], batch["goal"]), pick)
        torch.testing.assert_close(loaded.place(batch["image"], batch["goal"], pivot=batch["pick"]), place)
    actions = policy.act(batch["image"], batch["goal"], return_heatmaps=True)
    assert len(actions) == 3
    assert actions[0].heatmaps["pick"].shape == (1, H, W)
    assert actions[0].heatmaps["place"].shape == (36, H, W)
    env_action = actions[0].env_action()
    assert env_action["pick"].shape == (4,) and env_action["place"].shape == (4,)
    assert 0.25 <= env_action["pick"][0] <= 0.75 and -0.5 <= env_action["pick"][1] <= 0.5


def test_save_load_small_and_corrupt_weights(tmp_path):
    spec = without_pretrained(load_spec("transporter", ["place.n_rotations=4"]))
    policy = cliport.create_policy(spec).eval()
    cliport.save(policy, tmp_path / "m")
    image = make_batch(policy, 1)["image"]
    loaded = cliport.load(tmp_path / "m").eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded.pick(image), policy.pick(image))
    weights = tmp_path / "m" / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(ValueError, match="weights.safetensors"):
        cliport.load(tmp_path / "m")


@pytest.mark.parametrize(
    "overrides, path, words",
    [
        (["streams.semantic.vison={type: clip_rn50}"], "streams.semantic.vison", ["did you mean 'vision'"]),
        (["streams.semantic.vision.type=clip_rn5"], "streams.semantic.vision.type", ["did you mean 'clip_rn50'"]),
        (["place.crop_size=sixty"], "place.crop_size", ["expected int"]),
        (["place.crop_size=48.5"], "place.crop_size", ["expected int"]),
        (["place.correlation=fast"], "place.correlation", ["valid choice", "direct"]),
        (["goal=words"], "goal", ["valid choice", "language"]),
        (["streams.semantic.vision=null"], "streams.semantic.vision", ["required"]),
        (["place.kernel_dimm=3"], "place.kernel_dimm", ["did you mean 'kernel_dim'"]),
        (["place.streams={type: one_stream}"], "place.streams", ["derived", "must not be written"]),
        (["streams.spatial.out_channels=3"], "streams.spatial.out_channels", ["derived"]),
        (["streams.spatial.type=resnet43_8s"], "streams", ["lateral"]),
        (["pick.output_fusion=null"], "pick.output_fusion", ["two-stream"]),
        (["goal=none"], "streams.semantic.text", ["encodes language"]),
        (["streams.semantic.text=null"], "goal", ["no stream encodes language"]),
        (["pick.type=attention_image_goal"], "pick.type", ["needs a head without image goal"]),
        (["place.crop_size=40"], "place", ["16"]),
    ],
)
def test_bad_specs_raise_spec_error_naming_the_path(overrides, path, words):
    with pytest.raises(SpecError) as info:
        cliport.validate(load_spec("cliport", overrides))
    assert info.value.path.startswith(path), str(info.value)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_unknown_root_type():
    with pytest.raises(SpecError, match="did you mean 'pick_place'"):
        cliport.validate({"type": "pick_plac"})


@pytest.mark.slow
def test_describe_counts_offline(capsys):
    info = describe("cliport")
    counts = info["parameters"]
    assert counts["pick"]["trainable"] > 0 and counts["pick"]["frozen"] > 0
    assert counts["total"]["frozen"] == counts["pick"]["frozen"]  # one shared CLIP copy
    assert info["frozen_models"] == 1
    assert describe_main(["transporter"]) == 0
    out = capsys.readouterr().out
    assert "pick" in out and "place" in out and "trainable" in out
    assert describe_main(["cliport", "--set", "place.crop_sz=3"]) == 2


def test_third_party_fusion_registers_and_builds_from_a_spec():
    """The docs/extending.md example: a registered op is usable from a spec with no other code."""
    from typing import Annotated

    from torch import nn

    from cliport import DERIVED, FUSIONS
    from cliport.fusion.ops import tile_like

    if "test_gated_mult" not in FUSIONS:
        @FUSIONS.register("test_gated_mult")
        class GatedMult(nn.Module):
            def __init__(self, *, temperature: float = 1.0, channels: Annotated[int, DERIVED],
                         vector_dim: Annotated[int | None, DERIVED] = None):
                super().__init__()
                self.temperature = temperature
                self.proj = nn.Linear(vector_dim, channels) if vector_dim else None
                self.channels = self.out_channels = channels

            def forward(self, x1, x2):
                if x2.dim() == 2 and self.proj is not None:
                    x2 = self.proj(x2)
                return x1 * torch.sigmoid(tile_like(x2, x1) / self.temperature)

    spec = without_pretrained(load_spec("transporter_lang", [
        "streams.net.lang_fusion={type: test_gated_mult, temperature: 2}", "place.n_rotations=4"]))
    policy = cliport.create_policy(spec)
    used = [m for m in policy.modules() if type(m).__name__ == "GatedMult"]
    assert used and all(m.temperature == 2.0 for m in used)
    with pytest.raises(SpecError, match="temperatur"):
        cliport.validate(load_spec(spec, ["streams.net.lang_fusion.temperatur=3"]))
    batch = make_batch(policy, 2)
    loss = policy.loss(batch)["total"]
    loss.backward()
    assert all(m.proj.weight.grad is not None for m in used)
