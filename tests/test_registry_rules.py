"""The registry's declared rules: constraints with the schema, one dotted-path helper, schema
inheritance for variants, head kinds read from class attributes, and one validation per build."""
from __future__ import annotations

from typing import Annotated, ClassVar

import pytest

import cliport
from cliport.heads import Attention, Transport
from cliport.registry import DERIVED, HEADS, Child, MultipleOf, Range, Registry, SpecError, join_path

ITEMS = Registry("test_rule_items")
OWNERS = Registry("test_rule_owners")


@ITEMS.register("sized")
class Sized:
    def __init__(self, *, size: Annotated[int, Range(min=16), MultipleOf(16, reason="a test reason")] = 32,
                 scale: Annotated[float | None, Range(min=0.0, max=1.0)] = None,
                 channels: Annotated[int, DERIVED, Range(min=1)]):
        self.size, self.scale, self.channels = size, scale, channels


@ITEMS.register("sized_small")
class SizedSmall(Sized):
    def __init__(self, *, size: Annotated[int, Range(min=16), MultipleOf(16)] = 16, **options):
        super().__init__(size=size, **options)


@OWNERS.register("owner")
class Owner:
    calls = 0

    def __init__(self, *, width: int = 2, items: list[int] = (1,), item: Annotated[dict, Child("test_rule_items")]):
        self.item = ITEMS.build(item, "item", channels=width)

    @classmethod
    def validate_spec(cls, node, path):
        Owner.calls += 1


def test_join_path_builds_every_form():
    assert join_path("", "goal") == "goal"
    assert join_path("place", "crop_size") == "place.crop_size"
    assert join_path("sizes", 1) == "sizes[1]"
    assert join_path(join_path("streams", "semantic"), "vision") == "streams.semantic.vision"


@pytest.mark.parametrize("item, path, words", [
    ({"type": "sized", "size": 8}, "item.size", "must be at least 16, got 8"),
    ({"type": "sized", "size": 40}, "item.size", "must be a multiple of 16 (a test reason), got 40"),
    ({"type": "sized", "scale": 1.5}, "item.scale", "must be at most 1.0, got 1.5"),
    ({"type": "sized", "size": "big"}, "item.size", "expected"),
])
def test_declared_constraints_are_checked_at_the_option_path(item, path, words):
    with pytest.raises(SpecError) as info:
        OWNERS.validate({"type": "owner", "item": item})
    assert info.value.path == path and words in info.value.message


def test_null_passes_an_optional_constraint_and_the_schema_describes_constraints():
    assert OWNERS.validate({"type": "owner", "item": {"type": "sized"}})["item"]["scale"] is None
    from cliport.schema import type_name as _type_name

    assert _type_name(ITEMS.options("sized")["size"].annotation) == "int (>= 16, multiple of 16)"


def test_a_derived_value_outside_its_constraint_is_an_error_naming_the_parent():
    with pytest.raises(SpecError) as info:
        OWNERS.build({"type": "owner", "width": 0, "item": {"type": "sized"}})
    assert info.value.path == "item.channels"
    assert "must be at least 1" in info.value.message and "the parent of 'sized' derives" in info.value.message


def test_a_variant_inherits_its_parents_schema_with_its_own_defaults():
    parent, child = ITEMS.options("sized"), ITEMS.options("sized_small")
    assert list(child) == list(parent)
    assert child["size"].default == 16 and parent["size"].default == 32
    built = OWNERS.build({"type": "owner", "item": {"type": "sized_small", "scale": 0.5}})
    assert (built.item.size, built.item.scale, built.item.channels) == (16, 0.5, 2)
    with pytest.raises(SpecError, match="has no option 'colour'"):
        OWNERS.validate({"type": "owner", "item": {"type": "sized_small", "colour": 1}})


def test_the_image_goal_heads_are_their_parents_schema_with_output_fusion_null():
    for variant, parent in (("attention_image_goal", "attention"), ("transport_image_goal", "transport")):
        got, want = HEADS.options(variant), HEADS.options(parent)
        assert list(got) == list(want)
        assert got["output_fusion"].default is None and want["output_fusion"].default is not None
        assert {n: o.default for n, o in got.items() if n != "output_fusion"} == \
               {n: o.default for n, o in want.items() if n != "output_fusion"}


def test_one_build_validates_its_tree_once(monkeypatch):
    Owner.calls = 0
    OWNERS.build({"type": "owner", "item": {"type": "sized"}})
    assert Owner.calls == 1
    calls = []
    original = Transport.validate_spec.__func__
    monkeypatch.setattr(Transport, "validate_spec", classmethod(lambda cls, n, p: (calls.append(p), original(cls, n, p))))
    cliport.create_policy(cliport.load_spec("transporter", ["place.n_rotations=4"]))
    assert calls == ["place"]


def test_the_policy_reads_a_heads_kind_and_goal_image_from_its_class():
    spec = cliport.load_spec("transporter")
    with pytest.raises(SpecError) as info:
        cliport.validate({**spec, "pick": {**spec["place"]}})
    assert info.value.path == "pick.type" and "the pick slot needs a pick head" in info.value.message

    @HEADS.register("test_renamed_goal_pick")
    class GoalPick(Attention):  # a goal-image pick head whose name says nothing about it
        goal_image: ClassVar[bool] = True

        def __init__(self, *, output_fusion: Annotated[dict | None, Child("fusions")] = None, **options):
            super().__init__(output_fusion=output_fusion, **options)

    try:
        image_goal = cliport.load_spec("image_goal")
        assert cliport.validate({**image_goal, "pick": {"type": "test_renamed_goal_pick"}})["pick"]["type"] == \
            "test_renamed_goal_pick"
        with pytest.raises(SpecError, match="goal is 'none', which needs a head without image goal"):
            cliport.validate({**spec, "pick": {"type": "test_renamed_goal_pick", "output_fusion": None}})
    finally:
        HEADS._entries.pop("test_renamed_goal_pick")
