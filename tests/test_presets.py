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
#: example presets beside the paper's: other encoders by spec (their pretrained models are large,
#: so they are tested at a reduced input size, see test_example_presets_build_train_and_act)
EXAMPLE_PRESETS = ["cliport_siglip2", "cliport_convnext", "cliport_dinov2", "cliport_rn50x4"]
PAPER_PRESETS = [p for p in PRESETS if p not in EXAMPLE_PRESETS]
#: trainable parameters and a digest of the state-dict layout (sorted names and shapes) of every
#: paper preset, recorded from the implementation before the encoders became generic: the
#: refactor must keep both (and the outputs, see test_generic_encoders_reproduce_the_paper_presets)
PAPER_LAYOUT = {
    "cliport": (277015435, "becfa046d36e7f24"),
    "transporter": (29470288, "1abb375292cd5658"),
    "clip_only": (155458295, "469209f560d605de"),
    "rn50_bert": (279377803, "631e19c7a4b9b590"),
    "untrained_rn50_bert": (279377803, "631e19c7a4b9b590"),
    "image_goal": (39293792, "e8d4d99f8e203755"),
    "transporter_lang": (32225488, "d2410450087e4650"),
    "cliport_woskip": (211979275, "b186b8d4fb1b8ed9"),
    "cliport_nolang": (271505035, "fa5e5dbf5cabc8c0"),
    "cliport_nolat": (184928619, "2feb5defbefc531d"),
    "cliport_film": (282525835, "1b2c6ed460d2a480"),
    "cliport_woskip_original": (127135579, "b9de86e01aa164a8"),
}


def layout_digest(policy) -> str:
    import hashlib

    keys = sorted((k, tuple(v.shape)) for k, v in policy.state_dict().items())
    return hashlib.sha256(repr(keys).encode()).hexdigest()[:16]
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


def test_every_paper_preset_has_a_recorded_layout():
    assert set(PAPER_PRESETS) == set(PAPER_LAYOUT)


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER_PRESETS)
def test_preset_forward_backward_full_size(name, vocab_file):
    torch.manual_seed(0)
    policy = cliport.create_policy(offline_spec(name, vocab_file))
    trainable_count = sum(p.numel() for p in policy.trainable_parameters())
    assert (trainable_count, layout_digest(policy)) == PAPER_LAYOUT[name]
    policy.train()
    batch = make_batch(policy, 1)
    goal = batch.get("goal")
    # One head's graph at a time (the gradients of the total are their sum): the peak memory of
    # the test stays that of the larger head. Each head's logits are its loss's (loss() is
    # loss_from_logits of the forward pass), so one forward pass per head gives both.
    pick_logits = policy.pick(batch["image"], goal)
    assert pick_logits.shape == (1, 1, H, W)
    pick_loss = policy.pick.loss_from_logits(pick_logits, batch["pick"], batch["pick_theta"])
    del pick_logits
    pick_loss.backward()
    place_logits = policy.place(batch["image"], goal, pivot=batch["pick"])
    assert place_logits.shape == (1, 36, H, W)
    place_loss = policy.place.loss_from_logits(place_logits, batch["place"], batch["place_theta"])
    del place_logits
    place_loss.backward()
    with torch.no_grad():
        losses = policy.loss(batch)
    assert set(losses) == {"pick", "place", "total"}
    assert all(torch.isfinite(v) for v in losses.values())
    assert float(losses["pick"]) == pytest.approx(float(pick_loss), rel=1e-5)
    assert float(losses["place"]) == pytest.approx(float(place_loss), rel=1e-5)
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
    batch = make_batch(policy, 2, seed=1)
    with torch.no_grad():
        pick = policy.pick(batch["image"], batch["goal"])
        place = policy.place(batch["image"], batch["goal"], pivot=batch["pick"])
        for b in range(2):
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
    assert len(actions) == 2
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


# -- any encoder by spec --------------------------------------------------------------------------

SMALL = ["place.n_rotations=4"]
SMALL_H, SMALL_W = 128, 64


def small_batch(policy, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.cat([torch.rand(2, 3, SMALL_H, SMALL_W, generator=g) * 255,
                       torch.rand(2, 1, SMALL_H, SMALL_W, generator=g).expand(-1, 3, -1, -1) * 0.1], dim=1)
    batch = {"image": image, "pick": torch.tensor([[60, 30], [70, 20]]), "pick_theta": torch.zeros(2),
             "place": torch.tensor([[50, 40], [80, 30]]), "place_theta": torch.tensor([0.5, 2.0])}
    if policy.goal_kind == "language":
        batch["goal"] = ["put the red block in a blue bowl", "pack all the blue blocks in the brown box"]
    return batch


def logits(policy, batch):
    with torch.no_grad():
        return (policy.pick(batch["image"], batch.get("goal")),
                policy.place(batch["image"], batch.get("goal"), pivot=batch["pick"]))


@pytest.mark.slow
@pytest.mark.parametrize("name, overrides", [
    ("cliport", ["streams.semantic.vision={type: open_clip, model: RN50-quickgelu, weights: null}",
                 "streams.semantic.text={type: open_clip_text, model: RN50-quickgelu, weights: null}"]),
    ("rn50_bert", ["streams.semantic.vision={type: torchvision, model: resnet50, weights: null}"]),
])
def test_generic_encoders_reproduce_the_paper_presets(name, overrides, vocab_file):
    """The paper's encoders (clip_rn50, clip_text, imagenet_rn50) are the generic families with
    their models named: the same policy, bit for bit."""
    outputs = []
    for extra in ([], overrides):
        torch.manual_seed(0)
        policy = cliport.create_policy(offline_spec(name, vocab_file, SMALL + extra)).eval()
        outputs.append(logits(policy, small_batch(policy)))
        counts = (sum(p.numel() for p in policy.trainable_parameters()), layout_digest(policy))
        assert counts == PAPER_LAYOUT[name]
        del policy
    for a, b in zip(*outputs):
        assert torch.equal(a, b)


def _offline_tokenizers(policy):
    """open_clip text encoders whose tokenizer comes from the Hugging Face hub (SigLIP) get
    open_clip's bundled BPE tokenizer instead: a tokenizer has no parameters, and the ids stay
    inside the model's vocabulary."""
    import open_clip

    from cliport.encoders import OpenClipText

    for module in policy.modules():
        if isinstance(module, OpenClipText) and module._tokenizer_ref.value is None:
            cfg = open_clip.get_model_config(module.model_name) or {}
            if cfg.get("text_cfg", {}).get("hf_tokenizer_name"):
                module._tokenizer_ref.value = open_clip.SimpleTokenizer(context_length=module.context_length)


@pytest.mark.slow
@pytest.mark.parametrize("name", EXAMPLE_PRESETS)
def test_example_presets_build_train_and_act(name, vocab_file, tmp_path):
    from cliport.describe import parameter_counts

    torch.manual_seed(0)
    policy = cliport.create_policy(offline_spec(name, vocab_file, SMALL))
    _offline_tokenizers(policy)
    policy.train()
    batch = small_batch(policy)
    losses = policy.loss(batch)
    assert all(torch.isfinite(v) for v in losses.values())
    optimizer = torch.optim.SGD(policy.trainable_parameters(), lr=1e-4)  # no optimizer state: these are large
    losses["total"].backward()
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"no gradient reached {missing[:5]}"
    frozen = frozen_models(policy)
    # vision and text share one frozen open_clip copy; DINOv2 comes with the paper's CLIP text encoder
    assert len(frozen) == (2 if name == "cliport_dinov2" else 1)
    frozen_ids = {id(p) for m in frozen for p in m.parameters()}
    assert not frozen_ids & {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert all(p.grad is None for m in frozen for p in m.parameters())
    optimizer.step()
    counts = parameter_counts(policy.pick)
    assert counts["trainable"] > 0 and counts["frozen"] > 0
    policy.eval()
    actions = policy.act(batch["image"], batch["goal"])
    assert len(actions) == 2
    del policy


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    """A tiny open_clip ViT CLIP (registered from a config written here) and a tiny BERT directory."""
    import open_clip
    import transformers

    root = tmp_path_factory.mktemp("tiny_models")
    cfg = {"embed_dim": 32, "vision_cfg": {"image_size": 64, "layers": 4, "width": 64, "head_width": 32, "patch_size": 16},
           "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}
    (root / "cliport-preset-test-vit.json").write_text(json.dumps(cfg))
    open_clip.add_model_config(root)
    (root / "vocab.txt").write_text("\n".join(VOCAB) + "\n")
    tok = transformers.BertTokenizer(str(root / "vocab.txt"), do_lower_case=True)
    bert = transformers.BertModel(transformers.BertConfig(vocab_size=32, hidden_size=32, num_hidden_layers=1,
                                                          num_attention_heads=2, intermediate_size=64))
    bert.save_pretrained(str(root / "bert"))
    tok.save_pretrained(str(root / "bert"))
    return {"open_clip": "cliport-preset-test-vit", "bert": str(root / "bert")}


FAMILIES = {
    "open_clip_vit": lambda m: ["streams.semantic.vision={type: open_clip, model: %s, weights: null}" % m["open_clip"],
                                "streams.semantic.text={type: open_clip_text, model: %s, weights: null}" % m["open_clip"]],
    "timm_convnext_hf_text": lambda m: ["streams.semantic.vision={type: timm, model: test_convnext, weights: null}",
                                        "streams.semantic.text={type: hf_text, model: %s, pooling: cls}" % m["bert"]],
    "timm_vit_registers": lambda m: ["streams.semantic.vision={type: timm, model: test_vit2, weights: null}",
                                     "streams.semantic.text={type: hf_text, model: %s, weights: null}" % m["bert"]],
    "torchvision_mobilenet": lambda m: [
        "streams.semantic.vision={type: torchvision, model: mobilenet_v3_small, weights: null}",
        "streams.semantic.text={type: open_clip_text, model: %s, weights: null}" % m["open_clip"]],
}


@pytest.mark.slow
@pytest.mark.parametrize("family", list(FAMILIES))
def test_each_encoder_family_trains_acts_and_round_trips_in_a_policy(family, tiny_models, tmp_path):
    torch.manual_seed(0)
    policy = cliport.create_policy(load_spec("cliport", SMALL + FAMILIES[family](tiny_models)))
    policy.train()
    batch = small_batch(policy)
    optimizer = torch.optim.Adam(policy.trainable_parameters(), lr=1e-3)
    losses = policy.loss(batch)
    losses["total"].backward()
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"no gradient reached {missing[:5]}"
    frozen = frozen_models(policy)
    assert frozen and all(not m.training for m in frozen)
    frozen_ids = {id(p) for m in frozen for p in m.parameters()}
    in_optimizer = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert not frozen_ids & in_optimizer and not frozen_ids & {id(p) for p in policy.parameters()}
    assert all(p.grad is None for m in frozen for p in m.parameters())
    before = [p.detach().clone() for p in policy.trainable_parameters()]
    optimizer.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, policy.trainable_parameters()))
    policy.eval()
    actions = policy.act(batch["image"], batch["goal"])
    assert len(actions) == 2
    cliport.save(policy, tmp_path / "model")
    loaded = cliport.load(tmp_path / "model").eval()
    for a, b in zip(logits(policy, batch), logits(loaded, batch)):
        torch.testing.assert_close(a, b)


@pytest.mark.slow
def test_describe_counts_any_text_encoder_offline():
    """The default weights of an encoder given only by type are cleared too (this exited 1)."""
    info = describe("transporter_lang", ["streams.net.text={type: distilbert}", "place.n_rotations=4"])
    assert info["spec"]["streams"]["net"]["text"]["weights"] == "distilbert-base-uncased"  # the printed spec
    assert info["parameters"]["total"]["frozen"] == 66362880  # DistilBERT base, random init
    assert describe_main(["transporter_lang", "--set", "streams.net.text={type: distilbert}"]) == 0
