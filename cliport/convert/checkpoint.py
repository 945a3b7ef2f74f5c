"""Convert a released CLIPort checkpoint (PyTorch Lightning ``.ckpt``) into this library's format.

The released agents (``multi-language-conditioned`` models and the single-task ones) are
LightningModules with two submodules, ``attention`` (pick) and ``transport`` (place), whose
FCNs are called ``attn_stream_one``/``attn_stream_two``, ``key_stream_one``/``key_stream_two``,
``query_stream_one``/``query_stream_two`` (and ``fusion_key``/``fusion_query`` for the place
output fusion). Each semantic stream owns a full CLIP RN50 (``clip_rn50``, conv/linear weights
in float16). :func:`convert_checkpoint`:

1. reads the file with ``torch.load(weights_only=True, mmap=True)`` and inert placeholders for
   Lightning's classes (nothing pickled is ever run; tensors stay memory-mapped);
2. maps every ``state_dict`` key onto this library's policy modules (:func:`map_key`), checks
   its shape, and fails naming the keys it cannot place;
3. checks that the CLIP copies are the same model: their weights must be identical (they were
   frozen); their BatchNorm running statistics may differ, because the original's ``.train()``
   reached CLIP's BatchNorm layers (``docs/deviations.md``). Identical copies are stored once
   (``clip_rn50.safetensors``, loaded as the frozen shared encoder); drifted ones keep one
   private copy per stream (``bn_stats: update``) so the converted policy computes what the
   released one computed;
4. turns on the switches that reproduce the original's numerics (:data:`ORIGINAL_SWITCHES`,
   CLIP in ``precision: fp16``) and writes a run folder that ``cliport eval --run`` and
   ``cliport.load`` read::

       OUT/run.json, OUT/conversion.json
       OUT/checkpoints/step-NNNNNNN/{weights.safetensors, spec.json, clip_rn50.safetensors, manifest.json}
       OUT/checkpoints/last
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from cliport.errors import CliportError
from cliport.io import file_sha256
from cliport.convert.unpickle import Checkpoint, DamagedFileError, UnsafePickleError, read_torch_checkpoint, to_plain

__all__ = [
    "ConversionError",
    "AGENT_PRESETS",
    "ORIGINAL_SWITCHES",
    "Layout",
    "LAYOUTS",
    "detect_preset",
    "map_key",
    "clip_encoder_key",
    "convert_checkpoint",
    "main",
]

CLIP_FILE = "clip_rn50.safetensors"


class ConversionError(CliportError, ValueError):
    """The checkpoint cannot be converted; the message names the file and the keys."""


#: Original agent names (``train.agent``) -> this library's preset.
AGENT_PRESETS = {
    "cliport": "cliport",
    "two_stream_clip_lingunet_lat_transporter": "cliport",
    "two_stream_clip_unet_lat_transporter": "cliport_nolang",
    "clip_lingunet_transporter": "clip_only",
}

#: Spec switches that make the converted policy compute what the original computed
#: (``docs/deviations.md``, Heads); CLIP's precision is set per encoder (see ``_spec_overrides``).
ORIGINAL_SWITCHES = ("place.resample=original", "place.rotation=kornia")


# ----------------------------------------------------------------------------- key mapping


@dataclass(frozen=True)
class Layout:
    """How one released agent's FCNs map onto a preset's modules."""

    preset: str
    #: original FCN prefix -> (our module prefix, stream kind)
    fcns: dict[str, tuple[str, str]]
    #: dotted spec path of the CLIP vision / text encoder nodes (text None without language)
    vision_spec: str
    text_spec: str | None


_TWO_STREAM = {
    "attention.attn_stream_one": ("pick.fcn.spatial", "spatial"),
    "attention.attn_stream_two": ("pick.fcn.semantic", "semantic"),
    "transport.key_stream_one": ("place.key.spatial", "spatial"),
    "transport.key_stream_two": ("place.key.semantic", "semantic"),
    "transport.query_stream_one": ("place.query.spatial", "spatial"),
    "transport.query_stream_two": ("place.query.semantic", "semantic"),
    "transport.fusion_key": ("place.key.fusion", "fusion"),
    "transport.fusion_query": ("place.query.fusion", "fusion"),
}
_ONE_STREAM = {
    "attention.attn_stream_one": ("pick.fcn.net", "semantic"),
    "transport.key_stream_one": ("place.key.net", "semantic"),
    "transport.query_stream_one": ("place.query.net", "semantic"),
}

LAYOUTS = {
    "cliport": Layout("cliport", _TWO_STREAM, "streams.semantic.vision", "streams.semantic.text"),
    "cliport_nolang": Layout("cliport_nolang", _TWO_STREAM, "streams.semantic.vision", None),
    "clip_only": Layout("clip_only", _ONE_STREAM, "streams.net.vision", "streams.net.text"),
}


def _spatial(rest: str) -> str | None:
    """ResNet45_10s (``plain_resnet_lat``): conv1, layer1-5 (encoder), layer6-10 (decoder), conv2."""
    if m := re.fullmatch(r"conv1\.0\.(weight|bias)", rest):
        return f"encoder.0.0.{m[1]}"
    if m := re.fullmatch(r"layer(\d+)\.([01])\.(.+)", rest):
        n, i = int(m[1]), int(m[2])
        if 1 <= n <= 5:
            return f"encoder.{2 * (n - 1) + 1 + i}.{m[3]}"
        if 6 <= n <= 10:
            return f"decoder.{n - 6}.{i}.{m[3]}"
        return None
    if m := re.fullmatch(r"conv2\.([01])\.(.+)", rest):
        return f"head.{m[1]}.{m[2]}"
    return None


def _semantic(rest: str) -> str | None:
    """The CLIP LingUNet decoder (``clip_lingunet[_lat]``, ``clip_unet_lat``)."""
    if rest == "conv1.0.weight":
        return "conv1.0.weight"
    if m := re.fullmatch(r"lang_proj([123])\.(weight|bias)", rest):
        return f"lang_fusions.{int(m[1]) - 1}.proj.{m[2]}"
    if m := re.fullmatch(r"up([123])\.conv\.double_conv\.(\d+)\.(.+)", rest):
        return f"ups.{int(m[1]) - 1}.conv.net.{m[2]}.{m[3]}"
    if m := re.fullmatch(r"lat_fusion([1-6])\.conv\.1\.weight", rest):
        return f"lateral_fusions.{int(m[1]) - 1}.conv.weight"
    if m := re.fullmatch(r"layer([123])\.([01])\.(.+)", rest):
        return f"tail.{int(m[1]) - 1}.{m[2]}.{m[3]}"
    if m := re.fullmatch(r"conv2\.0\.(weight|bias)", rest):
        return f"conv2.{m[1]}"
    return None


def _fusion(rest: str) -> str | None:
    """``FusionConv``: ReLU then a 1x1 conv (``conv.1``); ours holds the conv as ``conv``."""
    return "conv.weight" if rest == "conv.1.weight" else None


_INNER: dict[str, Callable[[str], str | None]] = {"spatial": _spatial, "semantic": _semantic, "fusion": _fusion}


def map_key(layout: Layout, key: str) -> tuple[str, str] | None:
    """Where an original ``state_dict`` key goes.

    Returns ``("policy", our_key)`` for a policy tensor, ``("clip", fcn_prefix + "|" + suffix)``
    for a tensor of a stream's CLIP copy (``suffix`` in open_clip's naming), or None when the key
    is not part of the layout.
    """
    for prefix, (ours, kind) in layout.fcns.items():
        if key.startswith(prefix + "."):
            rest = key[len(prefix) + 1:]
            if kind == "semantic" and rest.startswith("clip_rn50."):
                return ("clip", f"{ours}|{rest[len('clip_rn50.'):]}")
            inner = _INNER[kind](rest)
            return ("policy", f"{ours}.{inner}") if inner is not None else None
    return None


def clip_encoder_key(suffix: str) -> str:
    """A key of the original's ``clip_rn50`` (OpenAI's CLIP ``state_dict``) as a key of the
    open_clip model the CLIP encoders load. The one place to adapt when the encoder's module
    names change; today open_clip's ``RN50-quickgelu`` uses OpenAI's names unchanged."""
    return suffix


def _private_visual_prefix(policy: torch.nn.Module, fcn_prefix: str, layout: Layout) -> str:
    """State-dict prefix of the private CLIP visual trunk of one stream (``bn_stats: update``):
    found by looking for the encoder module's ``visual`` tensors, not assumed."""
    leaf = layout.vision_spec.rsplit(".", 1)[1]  # "vision"
    module_name = f"{fcn_prefix}.{leaf}"
    names = {k for k in policy.state_dict() if k.startswith(module_name + ".")}
    probe = f"{module_name}.{clip_encoder_key('visual.conv1.weight')}"
    if probe not in names:
        raise ConversionError(
            f"the converted policy has no private CLIP trunk at {module_name} (expected {probe}); "
            f"the CLIP encoder's module layout changed, adapt clip_encoder_key()")
    return module_name + "."


_BN_BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def _is_bn_buffer(suffix: str) -> bool:
    return suffix.rsplit(".", 1)[-1] in _BN_BUFFERS


# ----------------------------------------------------------------------------- detection


def _agent_name(hparams: Any) -> str | None:
    """``train.agent`` from the hyper-parameters, if they say (plain dicts, or OmegaConf objects
    read as placeholders, whose values sit in ``AnyNode`` states as ``_val``)."""

    def value(node):
        if isinstance(node, str):
            return node
        if isinstance(node, dict) and isinstance(node.get("state"), dict):
            val = node["state"].get("_val")
            return val if isinstance(val, str) else None
        return None

    def find(node, depth=0):
        if depth > 12:
            return None
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        if isinstance(node, dict) and value(node.get("agent")):
            return value(node["agent"])
        for child in children:
            if (found := find(child, depth + 1)) is not None:
                return found
        return None

    return find(to_plain(hparams))


def detect_preset(keys: list[str], hparams: Any = None) -> str:
    """The preset a released agent corresponds to, from its hyper-parameters or its keys."""
    agent = _agent_name(hparams) if hparams is not None else None
    if agent in AGENT_PRESETS:
        return AGENT_PRESETS[agent]
    keyset = set(keys)
    has = lambda frag: any(frag in k for k in keyset)  # noqa: E731
    if has(".text_encoder.") or has(".text_fc."):
        raise ConversionError(
            "this is an RN50-BERT agent; its released state_dict lacks the ImageNet ResNet50's stages 1-3 "
            "(the original decoder's layer1-3 replaced them, docs/deviations.md), so it cannot be converted")
    if has("attention.attn_stream_two.clip_rn50."):
        return "cliport" if has("attention.attn_stream_two.lang_proj1.") else "cliport_nolang"
    if has("attention.attn_stream_one.clip_rn50."):
        return "clip_only"
    found = "no agent name in its hyper-parameters" if agent is None else f"its hyper-parameters name agent {agent!r}"
    raise ConversionError(
        f"cannot tell which agent this is ({found}, and its state_dict keys match no released layout); "
        f"known agents: {', '.join(sorted(AGENT_PRESETS))}")


# ----------------------------------------------------------------------------- conversion


@dataclass
class Report:
    source: str
    preset: str
    mapped: int = 0
    clip_keys: int = 0
    clip_copies: int = 0
    clip_bn_drift: list[str] = field(default_factory=list)
    not_converted: dict[str, Any] = field(default_factory=dict)
    placeholders: list[str] = field(default_factory=list)
    switches: list[str] = field(default_factory=list)




def _shape(t: torch.Tensor) -> str:
    return "x".join(map(str, t.shape)) or "scalar"


def _split_keys(ckpt: Checkpoint, layout: Layout) -> tuple[dict, dict, list[str]]:
    state = ckpt.obj.get("state_dict") if isinstance(ckpt.obj, dict) else None
    if not isinstance(state, dict):
        raise ConversionError(f"{ckpt.path}: no 'state_dict' mapping at the top level "
                              f"(found {sorted(map(str, ckpt.obj))[:8] if isinstance(ckpt.obj, dict) else type(ckpt.obj).__name__})")
    policy_keys: dict[str, tuple[str, torch.Tensor]] = {}
    clip: dict[str, dict[str, torch.Tensor]] = {}
    unknown = []
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ConversionError(f"{ckpt.path}: state_dict[{key!r}] is not a tensor ({type(value).__name__})")
        where = map_key(layout, key)
        if where is None:
            unknown.append(key)
        elif where[0] == "policy":
            policy_keys[where[1]] = (key, value)
        else:
            fcn, suffix = where[1].split("|", 1)
            clip.setdefault(fcn, {})[suffix] = value
    return policy_keys, clip, unknown


def _compare_clip_copies(path: Path, clip: dict[str, dict[str, torch.Tensor]]) -> tuple[list[str], list[str]]:
    """Check the streams' CLIP copies: same keys and shapes, identical weights. Returns the sorted
    keys and the BatchNorm buffers that differ between copies."""
    fcns = sorted(clip)
    first = clip[fcns[0]]
    keys = sorted(first)
    for fcn in fcns[1:]:
        if set(clip[fcn]) != set(first):
            missing = sorted(set(first) ^ set(clip[fcn]))[:5]
            raise ConversionError(f"{path}: the CLIP copies of {fcns[0]} and {fcn} have different keys ({missing})")
    drift = []
    for key in keys:
        ref = first[key]
        for fcn in fcns[1:]:
            other = clip[fcn][key]
            if other.shape != tuple(ref.shape) or other.dtype != ref.dtype:
                raise ConversionError(f"{path}: CLIP key {key}: {fcn} has {_shape(other)} {other.dtype}, "
                                      f"{fcns[0]} has {tuple(ref.shape)} {ref.dtype}")
            if not torch.equal(other, ref):
                if _is_bn_buffer(key):
                    drift.append(key)
                    break
                raise ConversionError(
                    f"{path}: CLIP key {key} differs between the copies of {fcns[0]} and {fcn}; the copies were "
                    f"frozen and must hold the same weights")
    return keys, drift


def _spec_overrides(layout: Layout, clip_path: str, precision: str, drift: bool) -> list[str]:
    out = list(ORIGINAL_SWITCHES)
    out += [f"{layout.vision_spec}.weights={clip_path}", f"{layout.vision_spec}.precision={precision}"]
    if drift:
        out.append(f"{layout.vision_spec}.bn_stats=update")
    if layout.text_spec:
        out += [f"{layout.text_spec}.weights={clip_path}", f"{layout.text_spec}.precision={precision}"]
    return out


def _replace_strings(node: Any, old: str, new: str) -> Any:
    if isinstance(node, dict):
        return {k: _replace_strings(v, old, new) for k, v in node.items()}
    if isinstance(node, list):
        return [_replace_strings(v, old, new) for v in node]
    return new if node == old else node


def _write_manifest(folder: Path, step: int) -> None:
    from cliport.checkpoint import file_records
    from cliport.io import atomic_write_json

    atomic_write_json(folder / "manifest.json", {"step": int(step), "files": file_records(folder)})


def convert_checkpoint(path: str | os.PathLike, out: str | os.PathLike, *, preset: str | None = None,
                       precision: str = "fp16", data_dir: str | None = None, step: int | None = None,
                       allow_unknown: bool = False, force: bool = False) -> Path:
    """Convert a released ``.ckpt`` into a run folder ``out`` (see the module docstring).

    An ``out`` holding anything the converter did not write (a training run) is refused unless
    ``force``; even then no checkpoint the converter did not write is deleted.

    ``precision``: CLIP's precision in the converted spec (``fp16`` is the original's numerics;
    ``fp32`` is faster on most CPUs). ``allow_unknown``: report state_dict keys outside the
    layout instead of failing. Returns the checkpoint folder.
    """
    import cliport
    from cliport import checkpoint as ckpt_mod
    from cliport.io import atomic_write_json
    from safetensors.torch import save_file

    path, out = Path(path), Path(out)
    owned = _check_output_folder(out, force)
    ckpt = read_torch_checkpoint(path)
    obj = ckpt.obj
    if not isinstance(obj, dict):
        raise ConversionError(f"{path}: top level is {type(obj).__name__}, expected a Lightning checkpoint dict")
    state = obj.get("state_dict")
    keys = list(state) if isinstance(state, dict) else []
    if not preset:
        try:
            preset = detect_preset(keys, obj.get("hyper_parameters"))
        except ConversionError as err:
            raise ConversionError(f"{path}: {err}; name the agent with --preset "
                                  f"({', '.join(sorted(LAYOUTS))})") from None
    if preset not in LAYOUTS:
        raise ConversionError(f"preset {preset!r} has no released layout; supported: {', '.join(LAYOUTS)}")
    layout = LAYOUTS[preset]
    report = Report(source=str(path), preset=preset, placeholders=ckpt.placeholders)
    policy_keys, clip, unknown = _split_keys(ckpt, layout)
    if unknown and not allow_unknown:
        raise ConversionError(f"{path}: {len(unknown)} state_dict keys do not belong to the {preset} layout: "
                              f"{unknown[:8]}")
    if not clip:
        raise ConversionError(f"{path}: no CLIP weights (…clip_rn50.*) in the state_dict")
    clip_keys, drift = _compare_clip_copies(path, clip)
    report.clip_keys, report.clip_copies, report.clip_bn_drift = len(clip_keys), len(clip), drift
    for name in obj:
        if name != "state_dict":
            report.not_converted[str(name)] = to_plain(obj[name]) if name not in (
                "optimizer_states", "callbacks") else f"{type(obj[name]).__name__} (not needed to act)"
    if unknown:
        report.not_converted["state_dict keys outside the layout"] = unknown
    step = int(step if step is not None else obj.get("global_step", 0) or 0)

    ckdir = out / "checkpoints"
    final = ckdir / ckpt_mod.step_dirname(step)
    tmp = ckdir / f".tmp-{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        first = clip[sorted(clip)[0]]
        # an owned contiguous copy of each tensor (the file's tensors are views of its mapping)
        save_file({clip_encoder_key(k): first[k].clone(memory_format=torch.contiguous_format) for k in clip_keys},
                  str(tmp / CLIP_FILE), metadata={"source": path.name})
        overrides = _spec_overrides(layout, str(tmp / CLIP_FILE), precision, bool(drift))
        report.switches = [o for o in overrides if ".weights=" not in o]
        policy = cliport.create_policy(preset, overrides)
        target = policy.state_dict()  # shares storage with the policy: filled in place
        filled: set[str] = set()
        with torch.no_grad():
            for ours, (orig, tensor) in policy_keys.items():
                if ours not in target:
                    raise ConversionError(f"{path}: {orig} maps to {ours}, which the {preset} policy does not have")
                if target[ours].shape != tensor.shape:
                    raise ConversionError(f"{path}: {orig} has shape {_shape(tensor)}, {ours} needs "
                                          f"{'x'.join(map(str, target[ours].shape)) or 'scalar'}")
                target[ours].copy_(tensor)
                filled.add(ours)
            if drift:
                for fcn, tensors in clip.items():
                    prefix = _private_visual_prefix(policy, fcn, layout)
                    for suffix, tensor in tensors.items():
                        ours = prefix + clip_encoder_key(suffix)
                        if suffix.startswith("visual.") and ours in target:  # the attention pool is not kept
                            target[ours].copy_(tensor)
                            filled.add(ours)
        missing = sorted(set(target) - filled)
        if missing:
            raise ConversionError(f"{path}: the checkpoint has nothing for {len(missing)} tensors of the "
                                  f"{preset} policy: {missing[:8]}")
        report.mapped = len(policy_keys)
        del target
        cliport.save(policy, tmp)
        del policy
        spec_meta = json.loads((tmp / "spec.json").read_text())
        spec_meta = _replace_strings(spec_meta, str(tmp / CLIP_FILE), str((final / CLIP_FILE).resolve()))
        atomic_write_json(tmp / "spec.json", spec_meta)
        _write_manifest(tmp, step)
        if final.exists():
            if final.name not in owned:  # never delete a checkpoint the converter did not write
                raise ConversionError(f"{final}: a checkpoint this converter did not write is in the way; "
                                      f"give another --step or another --out")
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    from cliport.io import atomic_write_bytes

    atomic_write_bytes(ckdir / "last", (final.name + "\n").encode())
    run_json = {"converted_from": str(path.resolve()), "sha256": file_sha256(path), "preset": preset,
                "data_dir": data_dir, "step": step}
    atomic_write_json(out / "run.json", run_json)
    atomic_write_json(out / "conversion.json", {
        "source": report.source, "preset": report.preset, "checkpoint": final.name,
        "policy_tensors": report.mapped, "clip": {
            "keys": report.clip_keys, "copies": report.clip_copies, "stored": CLIP_FILE,
            "batchnorm_statistics": "one private copy per stream (bn_stats: update)" if drift else "identical, stored once",
            "drifted_buffers": report.clip_bn_drift},
        "switches": report.switches, "placeholders": report.placeholders,
        "not_converted": report.not_converted,
    })
    return final


def _check_output_folder(out: Path, force: bool) -> set[str]:
    """Refuse an ``--out`` that holds something the converter did not write (a training run, say)
    unless ``force``; returns the checkpoint names it wrote there before (those it may replace)."""
    if not out.exists():
        return set()
    if not out.is_dir():
        raise ConversionError(f"--out {out}: exists and is not a folder")
    conversion = out / "conversion.json"
    ours = set()
    if conversion.is_file():
        try:
            ours = {str(json.loads(conversion.read_text()).get("checkpoint"))}
        except (json.JSONDecodeError, AttributeError):
            ours = set()
    run_json = out / "run.json"
    converted = False
    if run_json.is_file():
        try:
            converted = "converted_from" in json.loads(run_json.read_text())
        except (json.JSONDecodeError, TypeError):
            converted = False
    foreign = any(out.iterdir()) and not (converted and ours)
    if foreign and not force:
        raise ConversionError(f"--out {out}: holds a run this converter did not write (its run.json, checkpoints); "
                              f"choose an empty or new folder, or pass --force to add the converted checkpoint to it "
                              f"(no checkpoint it did not write is ever deleted)")
    return ours


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    from cliport.cli_util import add_data_root, add_output, command_parser

    p = command_parser("cliport convert original-checkpoint",
                       "convert a released CLIPort .ckpt into a run folder for cliport eval",
                       ["cliport convert original-checkpoint steps=400000.ckpt --out runs/released-cliport --data data"])
    p.add_argument("path", help="the released .ckpt file")
    add_output(p, "run folder to write", required=True)
    p.add_argument("--preset", default=None, choices=sorted(LAYOUTS), help="default: detected from the file")
    p.add_argument("--precision", default="fp16", choices=("fp16", "fp32"),
                   help="CLIP precision in the converted spec (fp16: the original's numerics)")
    add_data_root(p, "recorded in run.json, where cliport eval finds the scenes", default=None)
    p.add_argument("--step", type=int, default=None, help="step number of the checkpoint folder (default: global_step)")
    p.add_argument("--allow-unknown", action="store_true", help="report keys outside the layout instead of failing")
    p.add_argument("--force", action="store_true",
                   help="write into an --out that holds a run the converter did not write (never deleting its "
                        "checkpoints)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        folder = convert_checkpoint(args.path, args.out, preset=args.preset, precision=args.precision,
                                    data_dir=args.data, step=args.step, allow_unknown=args.allow_unknown,
                                    force=args.force)
    except (ConversionError, DamagedFileError, UnsafePickleError, FileNotFoundError) as err:
        print(f"cliport convert: {err}", file=sys.stderr)
        return 1
    report = json.loads((Path(args.out) / "conversion.json").read_text())
    print(f"converted {args.path} -> {folder} (preset {report['preset']}, {report['policy_tensors']} policy tensors, "
          f"CLIP {report['clip']['copies']} copies: {report['clip']['batchnorm_statistics']})")
    return 0
