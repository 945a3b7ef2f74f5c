"""``cliport describe PRESET``: the resolved spec and parameter counts per head, offline."""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from torch import nn


def frozen_models(module: nn.Module) -> list[nn.Module]:
    """The distinct frozen pretrained models a module uses (they are hidden from parameters())."""
    from cliport.encoders.shared import FrozenHolder

    seen: dict[int, nn.Module] = {}
    for sub in module.modules():
        entry = sub.shared_entry if isinstance(sub, FrozenHolder) else None
        if entry is not None:
            seen.setdefault(id(entry.model), entry.model)
    return list(seen.values())


def _typed_nodes(node):
    if isinstance(node, dict):
        if "type" in node:
            yield node
        for value in node.values():
            yield from _typed_nodes(value)


def parameter_counts(module: nn.Module) -> dict[str, int]:
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    fixed = sum(p.numel() for p in module.parameters() if not p.requires_grad)
    frozen = sum(p.numel() for m in frozen_models(module) for p in m.parameters())
    return {"trainable": trainable, "frozen": frozen + fixed}


def describe(source, overrides=None) -> dict:
    """Resolved spec and parameter counts of a preset or spec (built with random weights)."""
    import cliport
    from cliport.specs import load_spec, without_pretrained

    spec = load_spec(source, overrides)
    resolved = cliport.validate(spec)
    with tempfile.TemporaryDirectory() as folder:
        # A tokenizer has no parameters: counting uses a minimal vocabulary so that it needs no
        # download, while the printed spec keeps the real one.
        vocab = Path(folder) / "vocab.txt"
        vocab.write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "the", "a"]) + "\n")
        # Weights are cleared in the resolved spec, so encoders whose weights are only a default
        # (``text: {type: distilbert}``) are counted offline too. Tokenizers of the other text
        # encoders are loaded on first use, so counting needs none.
        offline = without_pretrained(resolved)
        for node in _typed_nodes(offline):
            if node.get("type") == "distilbert":
                node["tokenizer"] = str(vocab)
        policy = cliport.create_policy(offline)
    counts = {name: parameter_counts(getattr(policy, name)) for name in ("pick", "place")}
    distinct_frozen = sum(p.numel() for m in frozen_models(policy) for p in m.parameters())
    counts["total"] = {
        "trainable": sum(p.numel() for p in policy.trainable_parameters()),
        "frozen": distinct_frozen,
    }
    return {"spec": resolved, "parameters": counts, "frozen_models": len(frozen_models(policy))}


def format_table(counts: dict[str, dict[str, int]]) -> str:
    rows = [("head", "trainable", "frozen")]
    rows += [(name, f"{c['trainable']:,}", f"{c['frozen']:,}") for name, c in counts.items()]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [f"{r[0]:<{widths[0]}}  {r[1]:>{widths[1]}}  {r[2]:>{widths[2]}}" for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    from cliport.registry import SpecError
    from cliport.specs import dump_spec

    from cliport.cli_util import command_parser

    parser = command_parser("cliport describe", __doc__, ["cliport describe cliport --set place.crop_size=48"])
    parser.add_argument("preset", help="preset name or spec file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override, e.g. place.crop_size=48 (repeatable)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of YAML and a table")
    args = parser.parse_args(argv)
    try:
        info = describe(args.preset, args.overrides)
    except SpecError as err:
        print(f"cliport describe: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(dump_spec(info["spec"]).rstrip())
    print()
    print(format_table(info["parameters"]))
    print(f"(frozen pretrained models in memory: {info['frozen_models']}, shared by both heads; "
          "the total counts each once)")
    return 0


def presets_main(argv: list[str]) -> int:
    import cliport

    from cliport.cli_util import command_parser

    parser = command_parser("cliport presets", "list presets and components", ["cliport presets"])
    parser.parse_args(argv)
    print("presets:")
    for name in cliport.list_presets():
        print(f"  {name}")
    print("\ncomponents:")
    for role, names in cliport.list_components().items():
        if role.startswith("test_"):
            continue
        print(f"  {role}: {', '.join(names)}")
    return 0
