"""cliport convert original-checkpoint: the restricted unpickler and the key mapping.

The synthetic checkpoints are written in the released agents' exact layout (keys, shapes and
dtypes from ``tests/data/original_checkpoints/*.tsv.gz``) with a Lightning-like top level.
"""
from __future__ import annotations

import gzip
import json
import shutil
import os
import pickle
import sys
import types
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from cliport.convert.checkpoint import (
    LAYOUTS,
    ConversionError,
    clip_encoder_key,
    detect_preset,
    map_key,
)
from cliport.convert.unpickle import (
    DamagedFileError,
    Placeholder,
    UnsafePickleError,
    read_torch_checkpoint,
    restricted_loads,
    to_plain,
)

DATA = Path(__file__).parent / "data" / "original_checkpoints"


def read_layout(name: str) -> list[tuple[str, tuple[int, ...], torch.dtype]]:
    rows = []
    with gzip.open(DATA / f"{name}.tsv.gz", "rt") as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            key, shape, dtype = line.rstrip("\n").split("\t")
            dims = () if shape == "scalar" else tuple(int(x) for x in shape.split("x"))
            rows.append((key, dims, getattr(torch, dtype)))
    return rows


# ----------------------------------------------------------------------------- fake foreign classes


def _fake_module(name: str) -> types.ModuleType:
    """A module that exists only while a test pickles its classes (the reader must never need it)."""
    mod = types.ModuleType(name)
    sys.modules[name] = mod
    return mod


@pytest.fixture
def foreign_classes():
    names = ["pytorch_lightning", "pytorch_lightning.callbacks", "pytorch_lightning.callbacks.model_checkpoint",
             "pytorch_lightning.utilities", "pytorch_lightning.utilities.parsing", "omegaconf", "omegaconf.dictconfig", "omegaconf.nodes", "somepkg", "somepkg.things"]
    saved = {n: sys.modules.get(n) for n in names}
    mods = {n: _fake_module(n) for n in names}

    class ModelCheckpoint:
        pass

    class DictConfig:
        def __init__(self, content):
            self.__dict__["_content"] = content
            self.__dict__["_metadata"] = {"flags": None}

    class AnyNode:
        def __init__(self, val):
            self._val = val

    class Thing:
        def __init__(self):
            self.x = 3

    class AttributeDict(dict):
        pass

    for cls, mod in ((ModelCheckpoint, "pytorch_lightning.callbacks.model_checkpoint"),
                     (AttributeDict, "pytorch_lightning.utilities.parsing"),
                     (DictConfig, "omegaconf.dictconfig"), (AnyNode, "omegaconf.nodes"), (Thing, "somepkg.things")):
        cls.__module__ = mod
        cls.__qualname__ = cls.__name__
        setattr(mods[mod], cls.__name__, cls)
    yield types.SimpleNamespace(ModelCheckpoint=ModelCheckpoint, DictConfig=DictConfig, AnyNode=AnyNode, Thing=Thing,
                                AttributeDict=AttributeDict)
    for n, m in saved.items():
        if m is None:
            sys.modules.pop(n, None)
        else:
            sys.modules[n] = m


def _forget(names=("pytorch_lightning", "omegaconf", "somepkg")):
    for n in list(sys.modules):
        if n.split(".")[0] in names:
            del sys.modules[n]


def lightning_top_level(state_dict, fc, agent="cliport"):
    return {
        "epoch": 3,
        "global_step": 1000,
        "pytorch-lightning_version": "1.0.3",
        "state_dict": state_dict,
        "callbacks": {fc.ModelCheckpoint: {"best_model_score": torch.tensor(0.25), "dirpath": "/x/checkpoints"}},
        "optimizer_states": [{"state": {0: {"step": 1000, "exp_avg": torch.zeros(3)}},
                              "param_groups": [{"lr": 1e-4, "params": [0]}]}],
        "lr_schedulers": [],
        "hyper_parameters": fc.DictConfig({"train": fc.DictConfig({"agent": fc.AnyNode(agent)})}),
    }


# ----------------------------------------------------------------------------- the unpickler


def test_tensors_views_dtypes_and_placeholders(tmp_path, foreign_classes):
    fc = foreign_classes
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    obj = {
        "state_dict": OrderedDict([
            ("w", base), ("view", base[1:, ::2]), ("t", base.t()), ("half", torch.randn(5, generator=torch.Generator().manual_seed(0)).half()),
            ("long", torch.tensor(7)), ("flag", torch.tensor([True, False])),
            ("param", torch.nn.Parameter(torch.ones(2, 2))), ("bf", torch.full((3,), 1.5, dtype=torch.bfloat16)),
        ]),
        "callbacks": {fc.ModelCheckpoint: {"k": 1}},
        "thing": fc.Thing(),
        "hp": fc.DictConfig({"lr": 1e-4}),
        "hparams": fc.AttributeDict(lr=1e-4, agent="cliport"),
        "misc": {"s": {1, 2}, "fs": frozenset({3}), "c": 1 + 2j, "b": b"\x00\x01", "t": (1, "a", None),
                 "sl": slice(1, 5, 2)},
        "numpy": {"f": np.float64(2.5), "i": np.int32(-4), "a": np.arange(6, dtype=np.float32).reshape(2, 3),
                  "fortran": np.asfortranarray(np.ones((2, 3), np.uint8)), "dtype": np.dtype(">i4")},
    }
    path = tmp_path / "small.ckpt"
    torch.save(obj, path)
    _forget()
    ck = read_torch_checkpoint(path)
    sd = ck.obj["state_dict"]
    for key, value in obj["state_dict"].items():
        got = sd[key]
        assert isinstance(got, torch.Tensor), key
        assert got.dtype == value.dtype and tuple(got.shape) == tuple(value.shape), key
        assert torch.equal(got, value.detach()), key
    # The tensors are views of the memory-mapped file: a storage shared by several tensors is one
    # mapping, not a copy per tensor.
    assert sd["view"].untyped_storage().data_ptr() == sd["w"].untyped_storage().data_ptr()
    assert sd["t"].untyped_storage().data_ptr() == sd["w"].untyped_storage().data_ptr()
    if Path("/proc/self/maps").is_file():
        assert _mapped_from(sd["w"], path) and _mapped_from(sd["half"], path)
    (cb_key,) = ck.obj["callbacks"]
    assert isinstance(cb_key, type) and issubclass(cb_key, Placeholder)
    assert cb_key._qualified == "pytorch_lightning.callbacks.model_checkpoint.ModelCheckpoint"
    thing = ck.obj["thing"]
    assert isinstance(thing, Placeholder) and thing._state == {"x": 3}
    assert to_plain(ck.obj["hp"])["state"]["_content"] == {"lr": 1e-4}
    # Lightning's AttributeDict of hyper-parameters is read as the plain dict it is.
    assert type(ck.obj["hparams"]) is dict and ck.obj["hparams"] == {"lr": 1e-4, "agent": "cliport"}
    assert ck.obj["misc"] == obj["misc"]
    got_np = ck.obj["numpy"]
    for key, value in obj["numpy"].items():
        assert type(got_np[key]) is type(value), key
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(got_np[key], value)
            assert got_np[key].dtype == value.dtype and got_np[key].flags.f_contiguous == value.flags.f_contiguous
        else:
            assert got_np[key] == value, key
    assert "somepkg.things.Thing" in ck.placeholders
    assert "pytorch_lightning.utilities.parsing.AttributeDict" not in ck.placeholders
    # Reading imported none of the foreign modules.
    assert not any(n.split(".")[0] in ("pytorch_lightning", "omegaconf", "somepkg") for n in sys.modules)


def _mapped_from(tensor: torch.Tensor, path: Path) -> bool:
    """Whether the tensor's bytes lie in a memory mapping of the file ``path`` (Linux)."""
    ptr, real = tensor.untyped_storage().data_ptr(), os.path.realpath(path)
    for line in Path("/proc/self/maps").read_text().splitlines():
        fields = line.split(maxsplit=5)
        if len(fields) == 6 and fields[5] == real:
            lo, hi = (int(x, 16) for x in fields[0].split("-"))
            if lo <= ptr < hi:
                return True
    return False


class _CallsSystem:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _CallsEval:
    def __reduce__(self):
        return (eval, ("1 + 1",))


class _CallsPopen:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import subprocess

        return (subprocess.Popen, (["touch", str(self.marker)],))


@pytest.mark.parametrize("make, name", [
    (lambda m: _CallsSystem(m), "system"), (lambda m: _CallsEval(), "builtins.eval"),
    (lambda m: _CallsPopen(m), "subprocess.Popen"),
])
def test_a_pickle_that_calls_code_is_refused(tmp_path, make, name):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(2)}, "hyper_parameters": make(marker)}, path)
    with pytest.raises(UnsafePickleError) as err:
        read_torch_checkpoint(path)
    assert name in str(err.value) and str(path) in str(err.value) and "refused" in str(err.value)
    assert not marker.exists()
    # The same through the conversion command: a clear error, exit code 1.
    from cliport.convert.checkpoint import main

    assert main([str(path), "--out", str(tmp_path / "out")]) == 1
    assert not (tmp_path / "out" / "checkpoints").exists()


def test_a_pickle_torch_cannot_scan_is_refused(tmp_path):
    """Protocol 4 (``STACK_GLOBAL``, framing): torch's weights-only reader neither lists nor reads
    it, so the call to os.system is neither found as a global nor run."""
    marker = tmp_path / "ran"
    path = tmp_path / "evil4.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(2)}, "x": _CallsSystem(marker)}, path, pickle_protocol=4)
    with pytest.raises(UnsafePickleError) as err:
        read_torch_checkpoint(path)
    assert str(path) in str(err.value) and "refused" in str(err.value)
    assert not marker.exists()


def test_plain_pickles_of_numpy_data():
    arr = np.arange(12, dtype=np.float32).reshape(3, 4)
    data = {"a": arr, "f": np.asfortranarray(arr), "u": np.zeros((2, 2), np.uint8), "s": np.float64(2.5),
            "i": np.int32(4), "l": [1, "x", (2.0, None)], "big": np.dtype(">i4").type(5)}
    for protocol in (2, 4, 5):
        got = restricted_loads(pickle.dumps(data, protocol=protocol))
        for k in ("a", "f", "u"):
            np.testing.assert_array_equal(got[k], data[k])
            assert got[k].dtype == data[k].dtype
        assert got["s"] == 2.5 and got["i"] == 4 and got["l"] == [1, "x", (2.0, None)] and got["big"] == 5
    with pytest.raises(UnsafePickleError, match="posix.system|nt.system"):
        restricted_loads(pickle.dumps(_CallsSystem("/nonexistent/x")))


def test_data_only_pickles(tmp_path, foreign_classes):
    """``data_only`` (the original datasets): numpy data in both module spellings (numpy 1.x
    wrote ``numpy.core``, numpy 2 writes ``numpy._core``); any other global is refused, called
    or not, and no placeholder is made."""
    from cliport.convert.unpickle import restricted_load

    data = [np.zeros((2, 3), np.float32), np.asfortranarray(np.ones((2, 2))), np.float64(2.5), np.int64(-3),
            np.bool_(True), {3: ((0.1, 0.2, 0.3), (0, 0, 0, 1)), "lang_goal": "x"}, None, b"ab", [1.5, "s"]]
    for protocol in range(6):
        raw = pickle.dumps(data, protocol=protocol)
        for spelling in ((b"numpy._core", b"numpy.core") if protocol < 3 else (b"", b"")):
            path = tmp_path / f"p{protocol}.pkl"  # text GLOBALs below protocol 3: respelled in place
            path.write_bytes(raw.replace(b"numpy._core", spelling) if spelling else raw)
            got = restricted_load(path, data_only=True)
            for a, b in zip(got[:2], data[:2]):
                np.testing.assert_array_equal(a, b)
                assert a.dtype == b.dtype and a.flags.f_contiguous == b.flags.f_contiguous
            assert got[2:] == data[2:]
    marker = tmp_path / "ran"
    for obj, name in ((_CallsSystem(marker), "system"), (OrderedDict(a=1), "collections.OrderedDict"),
                      (foreign_classes.Thing(), "somepkg.things.Thing"), ({"t": torch.zeros(2)}, "torch")):
        with pytest.raises(UnsafePickleError, match=name) as err:
            restricted_loads(pickle.dumps(obj), source="ep.pkl", data_only=True)
        assert str(err.value).startswith("ep.pkl: ") and "refused" in str(err.value)
    assert not marker.exists()
    # without data_only the same foreign instance still becomes an inert placeholder
    assert isinstance(restricted_loads(pickle.dumps(foreign_classes.Thing())), Placeholder)


@pytest.mark.parametrize("keep", [0.5, 0.98, 20])
def test_a_truncated_file_names_itself(tmp_path, keep):
    path = tmp_path / "model.ckpt"
    torch.save({"state_dict": {"w": torch.randn(64, 64, generator=torch.Generator().manual_seed(1))}}, path)
    data = path.read_bytes()
    cut = int(len(data) * keep) if keep < 1 else keep
    path.write_bytes(data[:cut])
    with pytest.raises(DamagedFileError) as err:
        read_torch_checkpoint(path)
    assert str(path) in str(err.value)
    assert "truncated" in str(err.value) or "damaged" in str(err.value)


def test_a_flipped_byte_inside_a_tensor_is_caught(tmp_path):
    path = tmp_path / "model.ckpt"
    weights = torch.arange(4096, dtype=torch.float32)
    torch.save({"state_dict": {"w": weights}}, path)
    data = bytearray(path.read_bytes())
    at = bytes(data).find(weights[1000:1004].numpy().tobytes())  # the tensor's bytes, stored uncompressed
    assert at > 0
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedFileError, match="CRC") as err:
        read_torch_checkpoint(path)
    assert str(path) in str(err.value)


def test_not_a_checkpoint(tmp_path):
    path = tmp_path / "notes.ckpt"
    path.write_text("hello")
    with pytest.raises(DamagedFileError, match="not a PyTorch zip checkpoint"):
        read_torch_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        read_torch_checkpoint(tmp_path / "missing.ckpt")


# ----------------------------------------------------------------------------- the key mapping


@pytest.mark.parametrize("preset", ["cliport", "cliport_nolang", "clip_only"])
def test_every_released_key_has_one_place(preset):
    rows = read_layout(preset)
    layout = LAYOUTS[preset]
    assert detect_preset([k for k, _, _ in rows]) == preset
    targets, clip = {}, {}
    for key, _, _ in rows:
        where = map_key(layout, key)
        assert where is not None, key
        if where[0] == "policy":
            assert where[1] not in targets, f"{key} and {targets.get(where[1])} both map to {where[1]}"
            targets[where[1]] = key
        else:
            fcn, suffix = where[1].split("|")
            clip.setdefault(fcn, set()).add(clip_encoder_key(suffix))
    assert len(clip) == 3 and all(len(s) == 489 for s in clip.values())
    assert len({frozenset(s) for s in clip.values()}) == 1


def test_rn50_bert_is_refused_with_the_reason():
    keys = [k for k, _, _ in read_layout("rn50_bert")]
    with pytest.raises(ConversionError, match="stages 1-3"):
        detect_preset(keys)


def test_an_unknown_agent_names_the_file_and_suggests_preset(tmp_path, foreign_classes):
    from cliport.convert.checkpoint import convert_checkpoint

    path = tmp_path / "mystery.ckpt"
    torch.save(lightning_top_level({"some.other.weight": torch.zeros(2)}, foreign_classes, agent="my_agent"), path)
    _forget()
    with pytest.raises(ConversionError) as err:
        convert_checkpoint(path, tmp_path / "out")
    text = str(err.value)
    assert str(path) in text and "agent 'my_agent'" in text and "--preset" in text and "cliport" in text
    assert not (tmp_path / "out").exists()


def test_converting_into_a_training_run_is_refused_without_force(tmp_path):
    from cliport.convert.checkpoint import convert_checkpoint, main

    run = tmp_path / "runs" / "mine"
    (run / "checkpoints" / "step-0000100").mkdir(parents=True)
    (run / "checkpoints" / "last").write_text("step-0000100\n")
    (run / "run.json").write_text(json.dumps({"preset": "transporter", "steps": 100}))
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    with pytest.raises(ConversionError, match=r"holds a run this converter did not write.*--force"):
        convert_checkpoint(tmp_path / "released.ckpt", run)
    assert main([str(tmp_path / "released.ckpt"), "--out", str(run)]) == 1
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before
    assert (run / "checkpoints" / "last").read_text() == "step-0000100\n"
    with pytest.raises(ConversionError, match="is not a folder"):
        (tmp_path / "a-file").write_text("x")
        convert_checkpoint(tmp_path / "released.ckpt", tmp_path / "a-file")


def test_agent_name_from_omegaconf_hyper_parameters(tmp_path, foreign_classes):
    fc = foreign_classes
    path = tmp_path / "hp.ckpt"
    torch.save(lightning_top_level({}, fc, agent="clip_lingunet_transporter"), path)
    _forget()
    ck = read_torch_checkpoint(path)
    # The keys would say cliport; the recorded agent name wins.
    assert detect_preset(["attention.attn_stream_two.clip_rn50.x", "attention.attn_stream_two.lang_proj1.weight"],
                         ck.obj["hyper_parameters"]) == "clip_only"


# ----------------------------------------------------------------------------- full layouts (slow)


def _make(shape, dtype, g, key):
    if dtype == torch.int64:
        return torch.randint(0, 1000, shape, generator=g, dtype=torch.int64)
    if key.endswith("running_var"):
        return (torch.rand(shape, generator=g) + 0.5).to(dtype)
    return (torch.randn(shape, generator=g) * 0.02).to(dtype)


def write_synthetic(path: Path, preset: str, fc, *, drift_fcn: str | None = None, seed: int = 0) -> None:
    """A checkpoint in the released layout; with ``drift_fcn`` that stream's CLIP copy has other
    BatchNorm running means (as the original's training left them)."""
    g = torch.Generator().manual_seed(seed)
    clip_values: dict[str, torch.Tensor] = {}
    state = OrderedDict()
    for key, shape, dtype in read_layout(preset):
        if ".clip_rn50." in key:
            fcn, suffix = key.split(".clip_rn50.")
            if suffix not in clip_values:
                clip_values[suffix] = _make(shape, dtype, g, key)
            value = clip_values[suffix].clone()
            if fcn == drift_fcn and suffix.endswith("running_mean"):
                value += 0.125
        else:
            value = _make(shape, dtype, g, key)
        state[key] = value
    torch.save(lightning_top_level(state, fc, agent={"cliport": "cliport", "clip_only": "clip_lingunet_transporter",
                                                     "cliport_nolang": "two_stream_clip_unet_lat_transporter"}[preset]),
               path)
    del state, clip_values


def _check_converted(src: Path, folder: Path, preset: str, drift_fcn: str | None) -> None:
    import cliport
    from safetensors.torch import load_file

    layout = LAYOUTS[preset]
    policy = cliport.load(folder)
    ours = policy.state_dict()
    clip_file = load_file(str(folder / "clip_rn50.safetensors"))
    checked = set()
    first_copy = sorted(p for p, kind in layout.fcns.values() if kind == "semantic")[0]
    for key, written in read_torch_checkpoint(src).obj["state_dict"].items():
        kind, where = map_key(layout, key)
        if kind == "policy":
            assert torch.equal(ours[where], written), key
            checked.add(where)
            continue
        fcn, suffix = where.split("|")
        if fcn == first_copy:  # the CLIP file holds the first stream's copy, in its precision
            stored = clip_file[clip_encoder_key(suffix)]
            assert torch.equal(stored, written.to(stored.dtype)), key
        if drift_fcn is not None and suffix.startswith("visual."):
            target = f"{fcn}.vision.{clip_encoder_key(suffix)}"
            assert torch.equal(ours[target], written.to(ours[target].dtype)), key
            checked.add(target)
    assert checked == set(ours)  # every tensor of the converted policy came from the file


@pytest.mark.slow
def test_full_cliport_layout_with_drifted_batchnorm(tmp_path, foreign_classes):
    """The cliport layout (three CLIP copies, one with drifted BatchNorm statistics) through the
    CLI; every tensor of the converted policy equals the one written."""
    from cliport.cli import main

    src = tmp_path / "multi-language-conditioned-cliport-n1000-train" / "last.ckpt"
    src.parent.mkdir()
    write_synthetic(src, "cliport", foreign_classes, drift_fcn="transport.query_stream_two")
    _forget()
    out = tmp_path / "run"
    assert main(["convert", "original-checkpoint", str(src), "--out", str(out), "--data", "/data"]) == 0
    report = json.loads((out / "conversion.json").read_text())
    assert report["preset"] == "cliport" and report["clip"]["copies"] == 3
    assert report["clip"]["drifted_buffers"] and all(k.endswith("running_mean") for k in report["clip"]["drifted_buffers"])
    assert "place.resample=original" in report["switches"] and "place.rotation=kornia" in report["switches"]
    assert "streams.semantic.vision.bn_stats=update" in report["switches"]
    assert set(report["not_converted"]) >= {"epoch", "global_step", "callbacks", "optimizer_states", "lr_schedulers",
                                            "hyper_parameters", "pytorch-lightning_version"}
    folder = out / "checkpoints" / "step-0001000"
    from cliport import checkpoint as ckpt

    ckpt.verify(folder)
    assert ckpt.resolve(out, "last") == [(1000, folder)]
    spec = json.loads((folder / "spec.json").read_text())["spec"]
    assert spec["place"]["resample"] == "original" and spec["place"]["rotation"] == "kornia"
    assert spec["streams"]["semantic"]["vision"]["precision"] == "fp16"
    assert json.loads((out / "run.json").read_text())["data_dir"] == "/data"
    _check_converted(src, folder, "cliport", "transport.query_stream_two")


@pytest.mark.slow
@pytest.mark.parametrize("drift_fcn", [None, "transport.query_stream_one"])
def test_full_clip_only_layout(tmp_path, foreign_classes, drift_fcn):
    """Identical CLIP copies are stored once (one shared frozen encoder from the file); drifted
    BatchNorm statistics give each stream its private copy."""
    from cliport.convert.checkpoint import convert_checkpoint

    src = tmp_path / "clip_only.ckpt"
    write_synthetic(src, "clip_only", foreign_classes, drift_fcn=drift_fcn, seed=1)
    _forget()
    folder = convert_checkpoint(src, tmp_path / "run", precision="fp32")
    report = json.loads((tmp_path / "run" / "conversion.json").read_text())
    assert report["preset"] == "clip_only"
    assert bool(report["clip"]["drifted_buffers"]) == (drift_fcn is not None)
    assert any("bn_stats=update" in s for s in report["switches"]) == (drift_fcn is not None)
    from safetensors import safe_open

    with safe_open(str(folder / "weights.safetensors"), "pt") as f:
        assert any(".vision.visual." in k for k in f.keys()) == (drift_fcn is not None)
    _check_converted(src, folder, "clip_only", drift_fcn)
    if drift_fcn is None:
        # Converting again into the converter's own folder replaces its own checkpoint ...
        assert convert_checkpoint(src, tmp_path / "run", precision="fp32") == folder
        # ... but a training run's checkpoint of the same step is never deleted, even with force.
        train = tmp_path / "train-run"
        shutil.copytree(tmp_path / "run" / "checkpoints", train / "checkpoints")
        (train / "run.json").write_text(json.dumps({"preset": "clip_only", "steps": 1000}))
        with pytest.raises(ConversionError, match="a checkpoint this converter did not write is in the way"):
            convert_checkpoint(src, train, precision="fp32", force=True)
        assert (train / "checkpoints" / folder.name / "weights.safetensors").is_file()
        assert json.loads((train / "run.json").read_text()) == {"preset": "clip_only", "steps": 1000}


@pytest.mark.slow
def test_cliport_nolang_layout_maps_onto_the_preset():
    import cliport

    policy = cliport.create_policy("cliport_nolang", ["streams.semantic.vision.weights=null"])
    ours = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    layout = LAYOUTS["cliport_nolang"]
    mapped = {}
    for key, shape, _ in read_layout("cliport_nolang"):
        kind, where = map_key(layout, key)
        if kind == "policy":
            assert ours.get(where) == shape, (key, where)
            mapped[where] = key
    assert set(mapped) == set(ours)
