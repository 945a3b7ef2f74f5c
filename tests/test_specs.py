"""Registry schemas, validation errors, the merge rule, extends and dotted overrides.

These tests use small components registered here, so they do not depend on the model library.
"""
from typing import Annotated, Literal

import pytest

from cliport.registry import DERIVED, Child, Registry, SpecError
from cliport.specs import apply_overrides, load_spec, merge, parse_override

PARTS = Registry("test_parts")
WHOLES = Registry("test_wholes")


@PARTS.register("linear")
class Linear:
    def __init__(self, *, width: int = 4, scale: float = 1.0, channels: Annotated[int, DERIVED]):
        self.width, self.scale, self.channels = width, scale, channels


@PARTS.register("gate")
class Gate:
    def __init__(self, *, mode: Literal["soft", "hard"] = "soft", channels: Annotated[int, DERIVED]):
        self.mode, self.channels = mode, channels


@WHOLES.register("model")
class Model:
    def __init__(
        self,
        *,
        depth: int,
        name: str = "m",
        sizes: list[int] = (1, 2),
        head: Annotated[dict, Child("test_parts")],
        extra: Annotated[dict | None, Child("test_parts")] = None,
        tag: str | None = None,
    ):
        self.depth = depth
        self.head = PARTS.build(head, "head", channels=depth * 2)
        self.extra = PARTS.build(extra, "extra", channels=1)
        self.tag = tag

    @classmethod
    def validate_spec(cls, node, path):
        if node["depth"] > 100:
            raise SpecError(f"{path}.depth" if path else "depth", "depth must be at most 100")


GOOD = {"type": "model", "depth": 3, "head": {"type": "linear", "width": 8}}


def test_validate_fills_defaults_and_children():
    resolved = WHOLES.validate(GOOD)
    assert resolved == {
        "type": "model", "depth": 3, "name": "m", "sizes": [1, 2],
        "head": {"type": "linear", "width": 8, "scale": 1.0}, "extra": None, "tag": None,
    }


def test_build_passes_derived_values_and_keeps_spec():
    model = WHOLES.build(GOOD)
    assert model.head.channels == 6 and model.head.width == 8
    assert model.spec["head"]["scale"] == 1.0
    prebuilt = Linear(channels=3)
    assert PARTS.build(prebuilt) is prebuilt  # already-built objects pass through


@pytest.mark.parametrize(
    "spec, path, words",
    [
        ({**GOOD, "type": "modle"}, "type", ["unknown", "did you mean 'model'", "Valid choices"]),
        ({**GOOD, "dpth": 3}, "dpth", ["has no option 'dpth'", "did you mean 'depth'"]),
        ({**GOOD, "depth": "3"}, "depth", ["expected int"]),
        ({**GOOD, "depth": True}, "depth", ["expected int"]),
        ({**GOOD, "sizes": [1, "x"]}, "sizes[1]", ["expected int"]),
        ({k: v for k, v in GOOD.items() if k != "depth"}, "depth", ["requires option 'depth'"]),
        ({**GOOD, "head": None}, "head", ["spec is required"]),
        ({**GOOD, "head": {"type": "linear", "channels": 4}}, "head.channels", ["derived", "must not be written"]),
        ({**GOOD, "head": {"type": "lineer"}}, "head.type", ["did you mean 'linear'"]),
        ({**GOOD, "head": {"type": "gate", "mode": "sofft"}}, "head.mode", ["did you mean 'soft'", "hard"]),
        ({**GOOD, "head": {"width": 3}}, "head", ["missing 'type'", "gate", "linear"]),
        ({**GOOD, "head": {"type": "linear", "widht": 3}}, "head.widht", ["did you mean 'width'"]),
        ({**GOOD, "depth": 1000}, "depth", ["at most 100"]),
    ],
)
def test_spec_errors_name_the_path(spec, path, words):
    with pytest.raises(SpecError) as info:
        WHOLES.validate(spec)
    assert info.value.path == path
    for word in words:
        assert word in str(info.value)


def test_int_widens_to_float_and_optional_accepts_null():
    resolved = WHOLES.validate({**GOOD, "head": {"type": "linear", "scale": 2}, "tag": None})
    assert resolved["head"]["scale"] == 2.0 and isinstance(resolved["head"]["scale"], float)


def test_merge_rule():
    base = {"a": {"type": "x", "p": 1, "q": 2}, "b": {"type": "y", "r": 1}, "c": 5}
    # same type merges
    assert merge(base, {"a": {"type": "x", "p": 9}})["a"] == {"type": "x", "p": 9, "q": 2}
    # no type in the diff merges too
    assert merge(base, {"a": {"q": 3}})["a"] == {"type": "x", "p": 1, "q": 3}
    # a changed type replaces the node
    assert merge(base, {"a": {"type": "z", "s": 1}})["a"] == {"type": "z", "s": 1}
    # null removes the node
    assert merge(base, {"b": None})["b"] is None
    assert base["a"]["p"] == 1  # inputs are not modified


def test_extends_chain_from_files(tmp_path):
    (tmp_path / "base.yaml").write_text("type: model\ndepth: 2\nhead: {type: linear, width: 5}\n")
    (tmp_path / "mid.yaml").write_text("extends: base.yaml\nhead: {width: 7}\nname: mid\n")
    (tmp_path / "top.json").write_text('{"extends": "mid.yaml", "head": {"type": "gate"}}')
    spec = load_spec(tmp_path / "top.json")
    assert spec == {"type": "model", "depth": 2, "head": {"type": "gate"}, "name": "mid"}
    assert WHOLES.build(spec).head.mode == "soft"


def test_circular_extends_is_an_error(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\ndepth: 1\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\ndepth: 2\n")
    with pytest.raises(SpecError, match="circular extends"):
        load_spec(tmp_path / "a.yaml")


def test_bad_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("type: [unclosed\n")
    with pytest.raises(SpecError) as info:
        load_spec(bad)
    assert str(bad) in str(info.value)
    with pytest.raises(SpecError, match="not found"):
        load_spec(tmp_path / "missing.yaml")
    with pytest.raises(SpecError, match="unknown preset"):
        load_spec("clipport")


def test_dotted_overrides():
    spec = dict(GOOD)
    assert parse_override("head.width=12") == (["head", "width"], 12)
    assert parse_override("tag=null") == (["tag"], None)
    assert parse_override("sizes=[3, 4]") == (["sizes"], [3, 4])
    out = apply_overrides(spec, ["head.width=12", "name=big", "extra={type: gate, mode: hard}"])
    assert out["head"] == {"type": "linear", "width": 12}
    assert out["extra"] == {"type": "gate", "mode": "hard"}
    # setting a type through an override replaces the node (merge rule)
    out = apply_overrides(spec, ["head.type=gate"])
    assert out["head"] == {"type": "gate"}
    # mapping form
    assert apply_overrides(spec, {"head.width": 2})["head"]["width"] == 2
    with pytest.raises(SpecError):
        parse_override("no-equals-sign")
    with pytest.raises(SpecError, match="not a spec node"):
        apply_overrides(spec, ["depth.x=1"])
    # a misspelt override is caught by validation with its path
    with pytest.raises(SpecError) as info:
        WHOLES.validate(apply_overrides(spec, ["head.widht=3"]))
    assert info.value.path == "head.widht"


def test_registering_twice_under_one_name_is_refused():
    with pytest.raises(ValueError, match="already registered"):
        @PARTS.register("linear")
        class Other:  # noqa: F841
            def __init__(self, *, channels: Annotated[int, DERIVED]):
                pass


def test_positional_constructor_arguments_are_refused():
    with pytest.raises(TypeError, match="keyword-only"):
        @PARTS.register("positional")
        class Positional:  # noqa: F841
            def __init__(self, width: int = 3):
                pass


def test_syntax_errors_give_line_and_column_on_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("extends: cliport\nplace:\n  crop_size: 48\n   bad: [1\n")
    with pytest.raises(SpecError) as info:
        load_spec(bad)
    msg = str(info.value)
    assert msg.startswith(f"{bad}: not valid YAML at line 4, column 7: ")
    assert "\n" not in msg and "<unicode string>" not in msg
    js = tmp_path / "bad.json"
    js.write_text('{"a": 1,\n "b": }')
    with pytest.raises(SpecError, match=r"bad.json: not valid JSON at line 2, column 7"):
        load_spec(js)
    with pytest.raises(SpecError, match=r"head.width: cannot parse the value '\[1' at line 1, column 3"):
        parse_override("head.width=[1")


HOLDERS = Registry("test_holders")


@PARTS.register("needs_file")
class NeedsFile:
    def __init__(self, *, weights: str | None = None, channels: Annotated[int, DERIVED]):
        if weights == "missing":
            from cliport import registry

            raise FileNotFoundError(f"{registry.current_path()}.weights: file not available")


@HOLDERS.register("holder")
class Holder:
    def __init__(self, *, template: Annotated[dict, DERIVED], channels: Annotated[int, DERIVED]):
        self.inner = PARTS.build(template, "inner", channels=channels)


@WHOLES.register("shared_template")
class SharedTemplate:
    def __init__(self, *, template: Annotated[dict, Child("test_parts")], left: Annotated[dict, Child("test_holders")]):
        self.left = HOLDERS.build(left, "left", template=template, channels=2)


def test_a_template_built_by_a_child_names_the_path_the_spec_writes():
    """The policy hands its ``streams`` to both heads, which build them: an error raised while
    they do names ``streams...`` (what a user can set), not ``pick.fcn...``."""
    spec = {"type": "shared_template", "template": {"type": "needs_file", "weights": "missing"},
            "left": {"type": "holder"}}
    with pytest.raises(FileNotFoundError) as info:
        WHOLES.build(spec)
    assert str(info.value).startswith("template.weights:")
    built = WHOLES.build({**spec, "template": {"type": "needs_file"}})
    assert isinstance(built.left.inner, NeedsFile)


def test_a_derived_value_the_child_does_not_declare_is_an_error():
    with pytest.raises(SpecError, match=r"^head: 'linear' does not declare \['depth'\], which its parent derives"):
        PARTS.build({"type": "linear"}, "head", channels=2, depth=3)


def test_a_parent_may_not_override_an_option_the_spec_sets():
    # Passing a settable option the spec leaves at its default is the parent's choice ...
    assert PARTS.build({"type": "linear"}, "head", channels=2, width=16).width == 16
    # ... and the same value as the spec's is no conflict; a different one is refused.
    assert PARTS.build({"type": "linear", "width": 16}, "head", channels=2, width=16).width == 16
    with pytest.raises(SpecError, match=r"^head\.width: the spec sets width=8, but the parent of 'linear' "
                                        r"builds it with width=16"):
        PARTS.build({"type": "linear", "width": 8}, "head", channels=2, width=16)


def test_a_key_given_twice_is_an_error_naming_both_lines(tmp_path):
    import cliport

    spec = tmp_path / "dup.yaml"
    spec.write_text("extends: transporter\nplace:\n  crop_size: 64\n  crop_size: 48\n")
    with pytest.raises(SpecError, match=r"dup.yaml: not valid YAML at line 4, column 3: duplicate key 'crop_size' "
                                        r"\(first given at line 3\)"):
        cliport.load_spec(str(spec))
    as_json = tmp_path / "dup.json"
    as_json.write_text('{"extends": "transporter", "pick": {"n_rotations": 1, "n_rotations": 2}}')
    with pytest.raises(SpecError, match="dup.json: not valid JSON: duplicate key 'n_rotations'"):
        cliport.load_spec(str(as_json))
    # The same key in two different mappings is fine.
    ok = tmp_path / "ok.yaml"
    ok.write_text("extends: transporter\npick: {n_rotations: 1}\nplace: {n_rotations: 36}\n")
    assert cliport.load_spec(str(ok))["place"]["n_rotations"] == 36


def test_a_table_file_with_a_key_given_twice_names_the_line(tmp_path):
    from cliport import ablate

    table = tmp_path / "t.yaml"
    table.write_text("rows: [{preset: transporter}]\ntasks: [block-insertion]\ndemos: [1]\n"
                     "train: {steps: 2}\ndemos: [2]\n")
    with pytest.raises(ablate.TableError, match=r"t.yaml: not valid YAML at line 5, column 1: duplicate key 'demos' "
                                                r"\(first given at line 3\)"):
        ablate.load_table(table)


def test_errors_from_a_spec_file_name_the_file_and_its_extends_chain(tmp_path, monkeypatch):
    import cliport

    monkeypatch.chdir(tmp_path)
    (tmp_path / "mid.yaml").write_text("extends: transporter\n")
    (tmp_path / "top.yaml").write_text("extends: mid.yaml\nplace: {crop_size: -8}\n")
    chain = r"\[in top.yaml \(extends mid.yaml -> preset transporter -> preset cliport\)\]"
    for call in (cliport.validate, cliport.create_policy):
        with pytest.raises(SpecError, match=r"place.crop_size: must be at least 16, got -8 " + chain):
            call("top.yaml")
    (tmp_path / "typo.yaml").write_text("extends: transportr\n")
    with pytest.raises(SpecError, match=r"typo.yaml: extends: 'transportr': unknown preset; did you mean 'transporter'"):
        cliport.validate("typo.yaml")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "gone.yaml").write_text("extends: nothere.yaml\n")
    with pytest.raises(SpecError, match=r"extends: 'nothere.yaml': spec file not found \(looked for "
                                        + str(tmp_path / "sub" / "nothere.yaml")):
        cliport.load_spec("sub/gone.yaml")
    # A preset with a bad override names the override's path and no file.
    with pytest.raises(SpecError, match=r"^place.crop_size: must be at least 16, got -8$"):
        cliport.create_policy("transporter", ["place.crop_size=-8"])
