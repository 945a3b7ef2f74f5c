"""Encoders: output contracts, loading through the real code paths from files the tests write,
one shared frozen copy per process, freezing, instruction caching and offline errors."""
import copy
import gc
import os
import sys
import warnings

import pytest
import torch
from torch import nn

from cliport.encoders import (
    CLIP_MEAN,
    CLIP_STD,
    IMAGENET_MEAN,
    ClipText,
    DistilBert,
    ImageNetRN50,
    WeightsNotFoundError,
)
from cliport.encoders import shared as shared_mod
from cliport.registry import TEXT_ENCODERS, VISION_ENCODERS, SpecError

CHANNELS = [64, 256, 512, 1024, 2048]
STRIDES = [4, 4, 8, 16, 32]


def _check_pyramid(feats, n, size):
    assert isinstance(feats, list) and len(feats) == 5
    for f, c, s in zip(feats, CHANNELS, STRIDES, strict=True):
        assert f.dtype == torch.float32
        assert tuple(f.shape) == (n, c, size // s, size // s)
        assert torch.isfinite(f).all()


def _rgb(n, size, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, size, size, generator=g)


# -- CLIP ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clip_vision():
    return VISION_ENCODERS.build({"type": "clip_rn50", "weights": None})


@pytest.fixture(scope="module")
def clip_text():
    return TEXT_ENCODERS.build({"type": "clip_text", "weights": None})


def test_clip_rn50_shapes_320_and_64(clip_vision):
    assert clip_vision.out_channels == CHANNELS
    assert clip_vision.mean == CLIP_MEAN and clip_vision.std == CLIP_STD
    _check_pyramid(clip_vision(_rgb(1, 320)), 1, 320)
    _check_pyramid(clip_vision(_rgb(2, 64)), 2, 64)
    with pytest.raises(ValueError, match=r"\[N, 3, H, W\]"):
        clip_vision(torch.zeros(1, 6, 64, 64))


def test_clip_text_features_match_open_clip(clip_text):
    texts = ["pick up the red block and put it in the brown bowl", "pack the yoshi figure"]
    feats = clip_text.encode(texts)
    assert (clip_text.dim, clip_text.token_dim) == (1024, 512)
    assert feats.sentence.shape == (2, 1024) and feats.tokens.shape == (2, 77, 512) and feats.mask.shape == (2, 77)
    ids = clip_text.tokenize(texts)
    assert ids[0, 0] == 49406 and (ids.argmax(-1) == feats.mask.sum(-1) - 1).all()  # EOT is the last real token
    assert torch.equal(feats.mask, ids != 0) and feats.mask.dtype == torch.bool
    with torch.no_grad():
        expected = clip_text.shared.encode_text(ids)
    torch.testing.assert_close(feats.sentence, expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="context of 77"):
        clip_text.encode(["red " * 80])
    with pytest.raises(TypeError, match="list of instruction strings"):
        clip_text.encode("a single string")


def test_instruction_cache_encodes_each_string_once(clip_text, monkeypatch):
    other = TEXT_ENCODERS.build({"type": "clip_text", "weights": None})  # another stream, same weights
    assert other.shared is clip_text.shared
    clip_text.shared_entry.cache("clip_text").clear()
    seen = []
    original = ClipText._encode_uncached

    def counting(self, texts):
        seen.extend(texts)
        return original(self, texts)

    monkeypatch.setattr(ClipText, "_encode_uncached", counting)
    first = clip_text.encode(["a", "b", "a"])
    second = other.encode(["b", "c", "a"])
    third = clip_text.encode(["c", "c"])
    assert sorted(seen) == ["a", "b", "c"]
    torch.testing.assert_close(first.sentence[1], second.sentence[0])
    torch.testing.assert_close(first.sentence[0], first.sentence[2])
    assert third.sentence.shape == (2, 1024) and first.sentence.device == torch.device("cpu")
    # Rows handed out are fresh tensors: changing them does not change the cache.
    first.sentence.zero_()
    assert clip_text.encode(["a"]).sentence.abs().sum() > 0


def test_frozen_clip_is_shared_hidden_eval_and_gradient_free(clip_vision, clip_text):
    class Stream(nn.Module):
        def __init__(self):
            super().__init__()
            self.vision = VISION_ENCODERS.build({"type": "clip_rn50", "weights": None})
            self.text = TEXT_ENCODERS.build({"type": "clip_text", "weights": None})
            self.head = nn.Conv2d(2048, 1, 1)

        def forward(self, x, texts):
            out = self.head(self.vision(x)[-1])
            return out * self.text.encode(texts).sentence.mean()

    pick, place = Stream(), Stream()
    model = pick.vision.shared
    assert model is place.vision.shared is clip_vision.shared is clip_text.shared is pick.text.shared
    head_names = {"head.weight", "head.bias"}
    assert {n for n, _ in pick.named_parameters()} == head_names
    assert set(pick.state_dict()) == head_names
    assert all(p.requires_grad is False for p in model.parameters())
    pick.train()
    assert pick.vision.training and not model.training
    assert not any(m.training for m in model.modules())
    running = model.visual.bn1.running_mean.clone()
    loss = pick(_rgb(2, 64), ["go"]).sum()
    loss.backward()
    assert torch.equal(model.visual.bn1.running_mean, running)  # no BatchNorm drift
    assert pick.head.weight.grad is not None
    assert all(p.grad is None for p in model.parameters())
    # Copies of a module (an EMA, a policy cloned for evaluation) share, not duplicate.
    clone = copy.deepcopy(pick)
    assert clone.vision.shared is model


def test_spec_validation_of_weights(tmp_path):
    with pytest.raises(SpecError, match=r"vision\.weights.*neither an open_clip pretrained tag"):
        VISION_ENCODERS.validate({"type": "clip_rn50", "weights": "opanai"}, "vision")
    with pytest.raises(SpecError, match="neither a torchvision ResNet50 weights name"):
        VISION_ENCODERS.validate({"type": "imagenet_rn50", "weights": str(tmp_path / "missing.pth")})
    with pytest.raises(SpecError, match="precision"):
        VISION_ENCODERS.validate({"type": "clip_rn50", "precision": "fp8"})
    resolved = VISION_ENCODERS.validate({"type": "imagenet_rn50", "weights": "imagenet1k_v1"})
    assert resolved == {"type": "imagenet_rn50", "weights": "imagenet1k_v1", "frozen": True,
                        "normalization": None, "bn_stats": "frozen"}
    with pytest.raises(SpecError, match="bn_stats"):
        VISION_ENCODERS.validate({"type": "clip_rn50", "bn_stats": "drift"})
    with pytest.raises(SpecError, match="projection"):
        TEXT_ENCODERS.validate({"type": "distilbert", "projection": 0})


def test_clip_loads_local_state_dict(tmp_path):
    import open_clip
    from safetensors.torch import save_file

    # a random init of its own, unlike the frozen encoders' fixed-seed one
    reference = shared_mod.seeded_init(lambda: open_clip.create_model("RN50-quickgelu"), seed=1).eval()
    state = {k: v.contiguous() for k, v in reference.state_dict().items()}
    path = tmp_path / "clip_rn50.safetensors"
    save_file(state, str(path))
    vision = VISION_ENCODERS.build({"type": "clip_rn50", "weights": str(path)})
    text = TEXT_ENCODERS.build({"type": "clip_text", "weights": str(path)})
    assert vision.shared is text.shared
    x = _rgb(1, 64, seed=3)
    with torch.no_grad():
        expected = reference.visual.forward_intermediates(x, intermediates_only=True)["image_intermediates"]
        expected_text = reference.encode_text(text.tokenize(["put the blue block on the green one"]))
    for got, want in zip(vision(x), expected, strict=True):
        assert torch.equal(got, want)
    assert torch.equal(text.encode(["put the blue block on the green one"]).sentence, expected_text)

    # The same weights as a torch file, trainable: its own module with gradients.
    pt = tmp_path / "clip_rn50.pt"
    torch.save(state, str(pt))
    trainable = TEXT_ENCODERS.build({"type": "clip_text", "weights": str(pt), "frozen": False})
    assert trainable.shared_entry is None
    feats = trainable.encode(["put the blue block on the green one"])
    torch.testing.assert_close(feats.sentence, expected_text, rtol=1e-5, atol=1e-5)
    feats.sentence.sum().backward()
    assert trainable.text.token_embedding.weight.grad is not None
    assert any(n.startswith("text.transformer") for n in trainable.state_dict())

    os.remove(path)  # 400 MB each; pytest keeps recent temporary folders
    os.remove(pt)
    bad = tmp_path / "bad.safetensors"
    save_file({"visual.conv1.weight": torch.zeros(1)}, str(bad))
    with pytest.raises(ValueError, match="bad.safetensors"):
        VISION_ENCODERS.build({"type": "clip_rn50", "weights": str(bad)})


@pytest.mark.slow
def test_clip_loads_openai_torchscript_archive(tmp_path):
    import open_clip

    reference = shared_mod.seeded_init(lambda: open_clip.create_model("RN50-quickgelu"), seed=2).eval()
    ids = torch.zeros(1, 77, dtype=torch.long)
    ids[0, :2] = torch.tensor([49406, 49407])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        archive = torch.jit.trace_module(reference.half(), {"encode_text": ids}, check_trace=False)
        path = tmp_path / "RN50.pt"
        torch.jit.save(archive, str(path))
    reference.float()  # OpenAI's archive stores fp16 weights; the loader reads them back as float32
    vision = VISION_ENCODERS.build({"type": "clip_rn50", "weights": str(path)})
    x = _rgb(1, 64, seed=4)
    with torch.no_grad():
        expected = reference.visual.forward_intermediates(x, intermediates_only=True)["image_intermediates"]
    for got, want in zip(vision(x), expected, strict=True):
        torch.testing.assert_close(got, want)
    os.remove(path)


@pytest.mark.slow
def test_clip_half_precision_keeps_float32_outputs():
    vision = VISION_ENCODERS.build({"type": "clip_rn50", "weights": None, "precision": "fp16"})
    visual = vision.shared.visual
    assert visual.conv1.weight.dtype == torch.float16 and visual.bn1.weight.dtype == torch.float32
    fp32 = VISION_ENCODERS.build({"type": "clip_rn50", "weights": None})
    assert fp32.shared is not vision.shared
    x = _rgb(1, 32, seed=5)
    half, full = vision(x), fp32(x)
    for h, f in zip(half, full, strict=True):
        assert h.dtype == torch.float32
        assert (h - f).abs().max() <= 0.05 * f.abs().max() + 1e-3


def test_clip_named_weights_offline_give_clear_error(tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError) as info:
        VISION_ENCODERS.build({"type": "clip_rn50", "weights": "openai"}, "vision")
    message = str(info.value)
    assert "'openai'" in message and str(tmp_path) in message
    assert "vision.weights" in message and "RN50.pt" in message


# -- ImageNet ResNet50 ---------------------------------------------------------------------------


def _torchvision_trunk(net, x):
    x = net.maxpool(net.relu(net.bn1(net.conv1(x))))
    out = [x]
    for layer in (net.layer1, net.layer2, net.layer3, net.layer4):
        x = layer(x)
        out.append(x)
    return out


def test_imagenet_rn50_shapes_and_no_layer_overwrite():
    enc = VISION_ENCODERS.build({"type": "imagenet_rn50", "weights": None})
    assert enc.out_channels == CHANNELS and enc.mean == IMAGENET_MEAN
    _check_pyramid(enc(_rgb(1, 320)), 1, 320)

    class Decoder(nn.Module):  # names its stages like the backbone's, as the original decoder did
        def __init__(self):
            super().__init__()
            self.encoder = enc
            self.layer1 = nn.Conv2d(2048, 128, 1)
            self.layer2 = nn.Conv2d(128, 64, 1)
            self.layer3 = nn.Conv2d(64, 32, 1)

    Decoder()
    _check_pyramid(enc(_rgb(2, 64)), 2, 64)
    with pytest.warns(UserWarning, match="ignored"):
        legacy = VISION_ENCODERS.build({"type": "imagenet_rn50", "weights": None, "normalization": "clip"})
    assert legacy.mean == IMAGENET_MEAN and legacy.shared is enc.shared


def test_imagenet_rn50_loads_local_state_dict(tmp_path):
    from safetensors.torch import save_file
    from torchvision.models import resnet50

    reference = shared_mod.seeded_init(lambda: resnet50(weights=None), seed=3).eval()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # non-trivial BatchNorm statistics, so a skipped buffer would show
        for m in reference.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1, generator=g)
                m.running_var.uniform_(0.5, 1.5, generator=g)
    path = tmp_path / "resnet50.safetensors"
    save_file(reference.state_dict(), str(path))
    pth = tmp_path / "resnet50.pth"
    torch.save({"state_dict": reference.state_dict()}, str(pth))
    x = _rgb(2, 64, seed=1)
    with torch.no_grad():
        expected = _torchvision_trunk(reference, x)
    for spec in ({"weights": str(path)}, {"weights": str(pth), "frozen": False}):
        enc = VISION_ENCODERS.build({"type": "imagenet_rn50", **spec})
        enc.eval()
        for got, want in zip(enc(x), expected, strict=True):
            assert torch.equal(got, want)
    # trainable: an ordinary module, gradients reach the backbone, no classifier kept
    assert enc.shared_entry is None and "resnet.layer4.2.conv3.weight" in enc.state_dict()
    assert not any(k.startswith("resnet.fc") for k in enc.state_dict())
    enc.train()
    enc(x)[-1].mean().backward()
    assert enc.resnet.conv1.weight.grad is not None


def test_bn_stats_update_reproduces_the_original_drift():
    enc = VISION_ENCODERS.build({"type": "imagenet_rn50", "weights": None, "bn_stats": "update"})
    assert enc.shared_entry is None and enc.frozen
    assert not any(p.requires_grad for p in enc.parameters())
    assert "resnet.bn1.running_mean" in enc.state_dict()  # the drifted statistics are checkpointed
    before = enc.resnet.bn1.running_mean.clone()
    enc.eval()
    enc(_rgb(2, 32, seed=6))
    assert torch.equal(enc.resnet.bn1.running_mean, before)
    enc.train()
    out = enc(_rgb(2, 32, seed=6))
    assert not torch.equal(enc.resnet.bn1.running_mean, before)
    assert not out[-1].requires_grad


def test_imagenet_named_weights_offline_give_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")

    def no_download(*args, **kwargs):
        raise AssertionError("tried to download")

    monkeypatch.setattr(torch.hub, "download_url_to_file", no_download)
    with pytest.raises(WeightsNotFoundError) as info:
        VISION_ENCODERS.build({"type": "imagenet_rn50", "weights": "imagenet1k_v1"}, "semantic.vision")
    message = str(info.value)
    assert "resnet50-0676ba61.pth" in message and str(tmp_path) in message
    assert "semantic.vision.weights" in message


def test_frozen_random_init_is_reproducible_and_leaves_global_rng_alone():
    before = torch.get_rng_state()
    enc = ImageNetRN50(weights=None)
    assert torch.equal(torch.get_rng_state(), before)
    x = _rgb(1, 32, seed=2)
    first = enc(x)
    entry_id = id(enc.shared_entry)
    del enc
    gc.collect()  # the only holder is gone, so the copy is freed ...
    assert all(id(e) != entry_id for e in shared_mod.live_shared_models())
    again = ImageNetRN50(weights=None)  # ... and rebuilt with the same weights
    for a, b in zip(first, again(x), strict=True):
        assert torch.equal(a, b)


def test_to_moves_the_shared_model():
    a = ImageNetRN50(weights=None)
    b = ImageNetRN50(weights=None)
    cpu_model = a.shared
    a.to("meta")
    assert a.shared_entry.device == torch.device("meta") and a.shared.conv1.weight.is_meta
    assert b.shared is cpu_model and not cpu_model.conv1.weight.is_meta  # the other holder is untouched
    b.to("meta")
    assert b.shared is a.shared  # still one copy per device
    b.to_empty(device="cpu")  # leaving the meta device takes to_empty, as for any module
    assert b.shared.conv1.weight.device == torch.device("cpu")
    a.to_empty(device="cpu")
    assert a.shared is b.shared and not a.shared.training
    a.half()
    assert a.shared.conv1.weight.dtype == torch.float16 and b.shared.conv1.weight.dtype == torch.float32
    b.double()  # the move itself succeeds; the first use names what is wrong
    with pytest.raises(TypeError, match="float32, float16 and bfloat16"):
        _ = b.shared
    if torch.cuda.is_available():  # pragma: no cover - only on machines with a GPU
        b.cuda()
        assert b.shared.conv1.weight.is_cuda
        _check_pyramid(b(_rgb(1, 64).cuda()), 1, 64)


# -- DistilBERT ---------------------------------------------------------------------------------

WORDS = "put the red blue green brown yellow block blocks in on into bowl bowls a of . pack all".split()


@pytest.fixture(scope="module")
def bert_files(tmp_path_factory):
    transformers = pytest.importorskip("transformers")
    root = tmp_path_factory.mktemp("bert")
    vocab = root / "vocab.txt"
    vocab.write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *WORDS]) + "\n")
    config = transformers.DistilBertConfig(vocab_size=64, dim=48, n_layers=2, n_heads=4, hidden_dim=96,
                                           max_position_embeddings=64)
    model = shared_mod.seeded_init(lambda: transformers.DistilBertModel(config), seed=7).eval()
    model.save_pretrained(str(root / "model"))
    return {"vocab": str(vocab), "model": str(root / "model"), "reference": model}


def test_distilbert_matches_reference_and_trains_projection_only(bert_files):
    ref = bert_files["reference"]
    enc = TEXT_ENCODERS.build({"type": "distilbert", "weights": bert_files["model"],
                               "tokenizer": bert_files["vocab"], "projection": 32})
    assert (enc.dim, enc.token_dim) == (32, 48)
    texts = ["put the red block in the brown bowl.", "pack all blue blocks"]
    feats = enc.encode(texts)
    assert feats.sentence.shape == (2, 32) and feats.tokens.shape[0::2] == (2, 48)
    for i, text in enumerate(texts):
        ids = enc.tokenizer(text, return_tensors="pt")["input_ids"]  # one string, no padding: the original
        with torch.no_grad():
            hidden = ref(input_ids=ids).last_hidden_state[0]
        n = ids.shape[1]
        assert feats.mask[i].sum() == n and feats.mask[i, :n].all() and not feats.mask[i, n:].any()
        torch.testing.assert_close(feats.tokens[i, :n], hidden, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(feats.sentence[i], enc.projection(hidden.mean(0)), rtol=1e-4, atol=1e-5)
    # Only the projection is a parameter; it trains, the frozen model does not.
    assert {n for n, _ in enc.named_parameters()} == {"projection.weight", "projection.bias"}
    assert set(enc.state_dict()) == {"projection.weight", "projection.bias"}
    enc.train()
    assert not enc.shared.training
    enc.encode(texts).sentence.sum().backward()
    assert enc.projection.weight.grad is not None and enc.projection.weight.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in enc.shared.parameters())
    # A second encoder on the same weights shares the model (and the cache); the cache
    # returns the same features in a second call, the projection still applied afterwards.
    other = DistilBert(weights=bert_files["model"], tokenizer=bert_files["vocab"], projection=32)
    assert other.shared is enc.shared
    with torch.no_grad():
        other.projection.load_state_dict(enc.projection.state_dict())
    torch.testing.assert_close(other.encode(texts[::-1]).sentence, enc.encode(texts).sentence.flip(0).detach())


def test_distilbert_cache_and_trainable_variant(bert_files, monkeypatch):
    enc = DistilBert(weights=bert_files["model"], tokenizer=bert_files["vocab"], projection=16)
    enc.shared_entry.cache(enc._features_key()).clear()
    seen = []
    original = DistilBert._encode_uncached

    def counting(self, texts):
        seen.extend(texts)
        return original(self, texts)

    monkeypatch.setattr(DistilBert, "_encode_uncached", counting)
    for batch in (["put the red block", "pack all"], ["pack all", "put the red block"], ["a bowl", "pack all"]):
        enc.encode(batch)
    assert sorted(seen) == ["a bowl", "pack all", "put the red block"]

    trainable = DistilBert(weights=bert_files["model"], tokenizer=bert_files["vocab"], projection=16, frozen=False)
    assert trainable.shared_entry is None and any(n.startswith("bert.") for n, _ in trainable.named_parameters())
    trainable.eval()
    with torch.no_grad():
        trainable.projection.load_state_dict(enc.projection.state_dict())
    out = trainable.encode(["put the red block", "pack all"])
    torch.testing.assert_close(out.sentence, enc.encode(["put the red block", "pack all"]).sentence,
                               rtol=1e-4, atol=1e-5)
    trainable.train()
    trainable.encode(["put the red block"]).sentence.sum().backward()
    assert trainable.bert.embeddings.word_embeddings.weight.grad is not None


def test_distilbert_untrained_variant(bert_files):
    enc = TEXT_ENCODERS.build({"type": "distilbert", "weights": None, "tokenizer": bert_files["vocab"]})
    assert (enc.dim, enc.token_dim) == (1024, 768)
    feats = enc.encode(["put the red block in the brown bowl."])
    assert feats.sentence.shape == (1, 1024) and feats.tokens.shape == (1, 11, 768) and feats.mask.all()
    assert list(enc.parameters()) == [enc.projection.weight, enc.projection.bias]


def test_distilbert_named_weights_offline_give_clear_error(bert_files, tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError) as info:
        TEXT_ENCODERS.build({"type": "distilbert", "tokenizer": bert_files["vocab"]}, "text")
    message = str(info.value)
    assert "'distilbert-base-uncased'" in message and str(tmp_path) in message and "text.weights" in message
    with pytest.raises(WeightsNotFoundError, match=r"text\.tokenizer"):
        TEXT_ENCODERS.build({"type": "distilbert", "weights": None, "tokenizer": "no-such/tokenizer-xyz"}, "text")


def test_distilbert_is_hf_text_with_the_originals_choices(bert_files):
    from cliport.encoders.hf_text import HFText

    enc = TEXT_ENCODERS.build({"type": "distilbert", "weights": None, "tokenizer": bert_files["vocab"]})
    assert isinstance(enc, HFText) and enc.pooling == "mean" and enc.projection.in_features == 768
    # the same random DistilBERT as transformers' own default configuration
    import transformers

    ref = shared_mod.seeded_init(lambda: transformers.DistilBertModel(transformers.DistilBertConfig()))
    assert all(torch.equal(a, b) for a, b in zip(enc.shared.state_dict().values(), ref.state_dict().values()))
    with pytest.raises(SpecError, match=r"^text\.weights: .*must be a directory written by save_pretrained"):
        TEXT_ENCODERS.build({"type": "distilbert", "weights": bert_files["vocab"], "tokenizer": bert_files["vocab"]},
                            "text")


def test_distilbert_without_transformers_names_the_extra(bert_files, monkeypatch):
    monkeypatch.setitem(sys.modules, "transformers", None)  # as if not installed
    with pytest.raises(ImportError, match=r"pip install cliport\[bert\]"):
        DistilBert(weights=None, tokenizer=bert_files["vocab"])


# -- any encoder by spec: open_clip, timm, torchvision, Hugging Face ---------------------------------
#
# Every model below is built with random weights from a config the test names or writes; tiny
# open_clip configs are registered from JSON files written here, so nothing is downloaded.

TINY_TEXT_CFG = {"context_length": 16, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}


@pytest.fixture(scope="module")
def tiny_open_clip(tmp_path_factory):
    """Names of tiny open_clip models: a native ViT, a timm ViT with a register token, a timm
    ConvNeXt and a CustomTextCLIP (SigLIP-style, separate text tower)."""
    import json

    import open_clip

    root = tmp_path_factory.mktemp("open_clip_configs")
    configs = {
        "cliport-test-vit": {"embed_dim": 32, "vision_cfg": {"image_size": 64, "layers": 4, "width": 64,
                                                              "head_width": 32, "patch_size": 16}},
        "cliport-test-timm-vit": {"embed_dim": 32, "vision_cfg": {"timm_model_name": "test_vit2", "image_size": 64,
                                                                   "timm_model_pretrained": False, "timm_pool": "avg",
                                                                   "timm_proj": "linear"}},
        "cliport-test-convnext": {"embed_dim": 32, "vision_cfg": {"timm_model_name": "test_convnext", "image_size": 64,
                                                                   "timm_model_pretrained": False, "timm_pool": "",
                                                                   "timm_proj": "linear"}},
        "cliport-test-custom-text": {"embed_dim": 32, "custom_text": True,
                                     "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "head_width": 32,
                                                    "patch_size": 16}},
    }
    for name, cfg in configs.items():
        cfg["text_cfg"] = dict(TINY_TEXT_CFG)
        (root / f"{name}.json").write_text(json.dumps(cfg))
    open_clip.add_model_config(root)
    return list(configs)


def _pyramid_shapes(feats, n, h, w, channels):
    # the token grid is ceil(H/16) x ceil(W/16); the levels are x4, x2, x1 and x1/2 (rounded up) of it,
    # which is H/4 .. H/32 whenever the sides are multiples of 32 (the decoder pads to its skips otherwise)
    gh, gw = -(-h // 16), -(-w // 16)
    sizes = [(4 * gh, 4 * gw), (2 * gh, 2 * gw), (gh, gw), (-(-gh // 2), -(-gw // 2))]
    assert [tuple(f.shape) for f in feats] == [(n, c, *hw) for c, hw in zip(channels, sizes, strict=True)]
    if h % 32 == 0 and w % 32 == 0:
        assert sizes == [(h // s, w // s) for s in (4, 8, 16, 32)]


def test_open_clip_rn50_and_torchvision_resnet50_are_the_paper_encoders_bit_for_bit():
    x = _rgb(2, 64, seed=11)
    legacy = VISION_ENCODERS.build({"type": "clip_rn50", "weights": None})
    generic = VISION_ENCODERS.build({"type": "open_clip", "model": "RN50-quickgelu", "weights": None})
    assert generic.shared is legacy.shared  # one frozen copy serves both names
    assert generic.out_channels == CHANNELS and generic.strides == STRIDES and generic.mean == CLIP_MEAN
    for a, b in zip(legacy(x), generic(x), strict=True):
        assert torch.equal(a, b)
    old_text = TEXT_ENCODERS.build({"type": "clip_text", "weights": None})
    new_text = TEXT_ENCODERS.build({"type": "open_clip_text", "model": "RN50-quickgelu", "weights": None})
    assert new_text.shared is old_text.shared and (new_text.dim, new_text.token_dim) == (1024, 512)
    texts = ["put the red block in the brown bowl", "pack the yoshi figure"]
    a, b = old_text.encode(texts), new_text.encode(texts)
    assert torch.equal(a.sentence, b.sentence) and torch.equal(a.tokens, b.tokens) and torch.equal(a.mask, b.mask)

    imnet = VISION_ENCODERS.build({"type": "imagenet_rn50", "weights": None})
    tv = VISION_ENCODERS.build({"type": "torchvision", "model": "resnet50", "weights": None})
    assert tv.shared is imnet.shared and tv.out_channels == CHANNELS and tv.strides == STRIDES
    assert tv.mean == IMAGENET_MEAN  # torchvision's DEFAULT weights' transforms
    for a, b in zip(imnet(x), tv(x), strict=True):
        assert torch.equal(a, b)


def test_open_clip_vits_give_a_pyramid_at_any_input_size(tiny_open_clip):
    import open_clip

    for name in ("cliport-test-vit", "cliport-test-timm-vit"):
        enc = VISION_ENCODERS.build({"type": "open_clip", "model": name, "weights": None, "blocks": [0, 1, 2, -1]})
        assert enc.strides == [4, 8, 16, 32] and enc.pyramid is not None
        dim = 64
        assert enc.out_channels == [dim // 4, dim // 2, dim, dim]
        mean = tuple(open_clip.get_model_preprocess_cfg(enc.shared)["mean"])
        assert enc.mean == mean
        for h, w in ((320, 320), (64, 64), (320, 160), (72, 40)):  # pick (padded), place crop, unpadded, odd
            _pyramid_shapes(enc(_rgb(1, 8)[:, :, :1, :1].expand(1, 3, h, w).contiguous() + 0.1), 1, h, w,
                            enc.out_channels)
        # the adapter is trainable, the ViT is not
        params = dict(enc.named_parameters())
        assert params and all(k.startswith("pyramid.") for k in params)
        sum(f.sum() for f in enc(_rgb(1, 64))).backward()
        assert all(p.grad is not None for p in params.values())
        assert all(p.grad is None for p in enc.shared.parameters())
    # the tokens of the native ViT at its own size are open_clip's forward_intermediates
    enc = VISION_ENCODERS.build({"type": "open_clip", "model": "cliport-test-vit", "weights": None,
                                 "blocks": [1, 3, 3, 3], "pyramid": "interpolate"})
    x = _rgb(2, 64, seed=2)
    with torch.no_grad():
        want = enc.shared.visual.forward_intermediates(x, indices=[1, 3], intermediates_only=True)["image_intermediates"]
    got = enc(x)
    assert enc.out_channels == [64] * 4 and not list(enc.parameters())
    torch.testing.assert_close(got[2], want[1])
    torch.testing.assert_close(got[0], F_interp(want[0], 4))
    with pytest.raises(ValueError, match="blocks"):
        VISION_ENCODERS.build({"type": "open_clip", "model": "cliport-test-vit", "weights": None, "blocks": [9]})


def F_interp(x, scale):
    return torch.nn.functional.interpolate(x, scale_factor=scale, mode="bilinear", align_corners=False)


def test_open_clip_convnext_and_custom_text_towers(tiny_open_clip):
    enc = VISION_ENCODERS.build({"type": "open_clip", "model": "cliport-test-convnext", "weights": None})
    assert enc.kind == "timm_cnn" and enc.strides == [4, 8, 16, 32]
    feats = enc(_rgb(1, 64))
    assert [f.shape[1] for f in feats] == enc.out_channels
    assert [64 // f.shape[-1] for f in feats] == [4, 8, 16, 32]
    text = TEXT_ENCODERS.build({"type": "open_clip_text", "model": "cliport-test-custom-text", "weights": None})
    vision = VISION_ENCODERS.build({"type": "open_clip", "model": "cliport-test-custom-text", "weights": None})
    assert text.shared is vision.shared
    texts = ["put the red block in the bowl", "pack the box"]
    feats = text.encode(texts)
    ids = text.tokenize(texts)
    with torch.no_grad():
        want = text.shared.encode_text(ids)
    assert feats.sentence.shape == (2, 32) and feats.tokens.shape == (2, 16, 32)
    torch.testing.assert_close(feats.sentence, want)
    assert torch.equal(feats.mask, ids != 0)
    # trainable text tower: its own copy, without the vision tower
    trainable = TEXT_ENCODERS.build({"type": "open_clip_text", "model": "cliport-test-vit", "weights": None,
                                     "frozen": False})
    assert trainable.shared_entry is None and not any(".visual." in k for k in trainable.state_dict())
    trainable.encode(texts).sentence.sum().backward()
    assert trainable.text.model.token_embedding.weight.grad is not None


def test_timm_backbones_by_spec():
    cnn = VISION_ENCODERS.build({"type": "timm", "model": "test_resnet", "weights": None})
    assert cnn.kind == "cnn" and cnn.strides == [2, 4, 8, 16, 32]
    feats = cnn(_rgb(2, 64))
    assert [f.shape[1] for f in feats] == cnn.out_channels and [64 // f.shape[-1] for f in feats] == cnn.strides
    assert cnn.mean == tuple(cnn.shared.pretrained_cfg["mean"])
    picked = VISION_ENCODERS.build({"type": "timm", "model": "test_efficientnet", "weights": None,
                                    "out_indices": [1, 2, 3, 4]})
    assert picked.strides == [4, 8, 16, 32]
    # a plain ViT with a register token and no class token (DINOv2-with-registers style)
    vit = VISION_ENCODERS.build({"type": "timm", "model": "test_vit2", "weights": None})
    assert vit.kind == "vit" and vit.shared.num_prefix_tokens >= 1 and vit.strides == [4, 8, 16, 32]
    for h, w in ((320, 320), (64, 64)):
        _pyramid_shapes(vit(_rgb(1, 8)[:, :, :1, :1].expand(1, 3, h, w).contiguous()), 1, h, w, vit.out_channels)
    # trainable: the backbone is an ordinary module with gradients and state
    trainable = VISION_ENCODERS.build({"type": "timm", "model": "test_resnet", "weights": None, "frozen": False})
    assert trainable.shared_entry is None and any(k.startswith("net.") for k in trainable.state_dict())
    trainable(_rgb(1, 32))[-1].mean().backward()
    assert all(p.grad is not None for p in trainable.net.parameters() if p.requires_grad)
    with pytest.raises(SpecError, match=r"vision\.model.*did you mean 'test_resnet'"):
        VISION_ENCODERS.validate({"type": "timm", "model": "test_resnt"}, "vision")
    with pytest.raises(SpecError, match=r"vision\.out_indices"):
        VISION_ENCODERS.validate({"type": "timm", "model": "test_resnet", "out_indices": [7]}, "vision")


def test_timm_local_checkpoint_and_offline_error(tmp_path, monkeypatch):
    import timm
    from safetensors.torch import save_file

    reference = shared_mod.seeded_init(lambda: timm.create_model("test_resnet", features_only=True), seed=5).eval()
    plain = shared_mod.seeded_init(lambda: timm.create_model("test_resnet"), seed=5)
    path = tmp_path / "test_resnet.safetensors"
    save_file({k: v.contiguous() for k, v in plain.state_dict().items()}, str(path))
    reference.load_state_dict({k: v for k, v in plain.state_dict().items() if not k.startswith("fc.")}, strict=False)
    enc = VISION_ENCODERS.build({"type": "timm", "model": "test_resnet", "weights": str(path)})
    x = _rgb(1, 32, seed=6)
    with torch.no_grad():
        for got, want in zip(enc(x), reference(x), strict=True):
            assert torch.equal(got, want)
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "empty"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(WeightsNotFoundError, match=r"semantic\.vision\.weights"):
        VISION_ENCODERS.build({"type": "timm", "model": "resnet18.a1_in1k", "weights": "pretrained"}, "semantic.vision")


def test_torchvision_backbones_by_spec(tmp_path):
    from safetensors.torch import save_file
    from torchvision.models import mobilenet_v3_small

    enc = VISION_ENCODERS.build({"type": "torchvision", "model": "mobilenet_v3_small", "weights": None})
    assert enc.kind == "features" and enc.strides == [2, 4, 8, 16, 32]
    feats = enc(_rgb(1, 64))
    assert [f.shape[1] for f in feats] == enc.out_channels and [64 // f.shape[-1] for f in feats] == enc.strides
    # a local state dict loads into the same network (classifier entries ignored)
    reference = shared_mod.seeded_init(lambda: mobilenet_v3_small(weights=None), seed=8).eval()
    path = tmp_path / "mnv3.safetensors"
    save_file(reference.state_dict(), str(path))
    loaded = VISION_ENCODERS.build({"type": "torchvision", "model": "mobilenet_v3_small", "weights": str(path)})
    x = _rgb(1, 64, seed=9)
    with torch.no_grad():
        h = x
        want = []
        for i, layer in enumerate(reference.features):
            h = layer(h)
            if i in loaded._take:
                want.append(h)
    for got, ref in zip(loaded(x), want, strict=True):
        assert torch.equal(got, ref)
    nodes = VISION_ENCODERS.build({"type": "torchvision", "model": "regnet_x_400mf", "weights": None,
                                   "return_nodes": ["trunk_output.block1", "trunk_output.block2",
                                                    "trunk_output.block3", "trunk_output.block4"]})
    assert nodes.strides == [4, 8, 16, 32] and not list(nodes.parameters())
    assert [f.shape[1] for f in nodes(_rgb(1, 64))] == nodes.out_channels
    with pytest.raises(SpecError, match=r"vision\.return_nodes.*return_nodes"):
        VISION_ENCODERS.validate({"type": "torchvision", "model": "regnet_x_400mf"}, "vision")
    with pytest.raises(SpecError, match=r"vision\.weights.*IMAGENET1K_V1"):
        VISION_ENCODERS.validate({"type": "torchvision", "model": "resnet18", "weights": "IMAGENET9K"}, "vision")


def test_imagenet_rn50_normalization_is_a_legacy_no_op():
    with pytest.warns(UserWarning, match="normalize"):
        enc = VISION_ENCODERS.build({"type": "imagenet_rn50", "weights": None, "normalization": "clip"})
    assert enc.mean == IMAGENET_MEAN  # what the stream's normalize: encoder would use


@pytest.fixture(scope="module")
def tiny_bert_dir(tmp_path_factory):
    transformers = pytest.importorskip("transformers")
    root = tmp_path_factory.mktemp("hf_bert")
    vocab = root / "vocab.txt"
    vocab.write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *WORDS]) + "\n")
    tok = transformers.BertTokenizer(str(vocab), do_lower_case=True)
    config = transformers.BertConfig(vocab_size=64, hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
                                     intermediate_size=64, max_position_embeddings=64)
    model = shared_mod.seeded_init(lambda: transformers.BertModel(config), seed=4).eval()
    model.save_pretrained(str(root / "model"))
    tok.save_pretrained(str(root / "model"))
    return {"dir": str(root / "model"), "reference": model, "tokenizer": tok}


@pytest.mark.parametrize("pooling", ["cls", "mean", "eos"])
def test_hf_text_pooling_from_a_local_directory(tiny_bert_dir, pooling):
    enc = TEXT_ENCODERS.build({"type": "hf_text", "model": tiny_bert_dir["dir"], "pooling": pooling,
                               "projection": 16})
    texts = ["put the red block in the brown bowl.", "pack all blue blocks"]
    feats = enc.encode(texts)
    assert (enc.dim, enc.token_dim) == (16, 32) and feats.sentence.shape == (2, 16)
    for i, text in enumerate(texts):
        ids = tiny_bert_dir["tokenizer"](text, return_tensors="pt")["input_ids"]
        with torch.no_grad():
            hidden = tiny_bert_dir["reference"](input_ids=ids).last_hidden_state[0]
        pooled = {"cls": hidden[0], "mean": hidden.mean(0), "eos": hidden[-1]}[pooling]
        n = ids.shape[1]
        torch.testing.assert_close(feats.tokens[i, :n], hidden, rtol=1e-5, atol=1e-5)
        assert feats.mask[i, :n].all() and not feats.mask[i, n:].any()
        with torch.no_grad():
            torch.testing.assert_close(feats.sentence[i], enc.projection(pooled), rtol=1e-5, atol=1e-5)
    # frozen: hidden from the optimizer, shared, encodings cached; the projection trains
    assert {n for n, _ in enc.named_parameters()} == {"projection.weight", "projection.bias"}
    other = TEXT_ENCODERS.build({"type": "hf_text", "model": tiny_bert_dir["dir"], "pooling": pooling})
    assert other.shared is enc.shared and other.dim == 32
    cache = enc.shared_entry.cache(f"hf_text:{pooling}:{shared_mod.source_id(tiny_bert_dir['dir'])}")
    misses = cache.misses
    enc.encode(texts).sentence.sum().backward()
    assert cache.misses == misses and enc.projection.weight.grad is not None
    assert all(p.grad is None for p in enc.shared.parameters())


def test_hf_text_t5_encoder_from_a_config_and_offline_errors(tiny_bert_dir, tmp_path, monkeypatch):
    t5 = TEXT_ENCODERS.build({"type": "hf_text", "model": "t5-tiny-test", "weights": None,
                              "tokenizer": tiny_bert_dir["dir"], "pooling": "eos",
                              "config": {"model_type": "t5", "vocab_size": 64, "d_model": 32, "d_kv": 8,
                                         "d_ff": 64, "num_layers": 2, "num_heads": 4}})
    assert type(t5.shared).__name__ == "T5Stack" and t5.token_dim == 32  # the encoder only
    assert t5.encode(["put the block in the bowl"]).sentence.shape == (1, 32)
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    with pytest.raises(WeightsNotFoundError) as info:
        TEXT_ENCODERS.build({"type": "hf_text", "model": "cliport-no-such/model", "weights": None}, "semantic.text")
    assert "semantic.text.model" in str(info.value) and "model_type" in str(info.value)
    lazy = TEXT_ENCODERS.build({"type": "hf_text", "model": tiny_bert_dir["dir"], "tokenizer": "cliport-no-such/tok"})
    with pytest.raises(WeightsNotFoundError, match="save_pretrained"):
        lazy.encode(["put the block"])  # the tokenizer is loaded on first use, with a clear error


def test_open_clip_spec_errors_name_the_path():
    with pytest.raises(SpecError, match=r"vision\.model.*did you mean.*'ViT-B-16'"):
        VISION_ENCODERS.validate({"type": "open_clip", "model": "ViT-B-61"}, "vision")
    with pytest.raises(SpecError, match=r"vision\.weights.*webli"):
        VISION_ENCODERS.validate({"type": "open_clip", "model": "ViT-B-16-SigLIP2", "weights": "openai"}, "vision")
    with pytest.raises(SpecError, match=r"text\.weights"):
        TEXT_ENCODERS.validate({"type": "open_clip_text", "model": "RN101", "weights": "laion"}, "text")
