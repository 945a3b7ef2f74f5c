"""Atomic file writes: whole file or old file, no leftovers, the permissions open() would give."""
from __future__ import annotations

import os
import stat

import pytest

from cliport import io, saving


def test_atomic_write_has_the_mode_of_a_plain_write_and_leaves_no_temp_file(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    target = tmp_path / "sub" / "atomic.json"
    io.atomic_write_json(target, {"a": 1})
    assert io.read_json(target) == {"a": 1}
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    assert [p.name for p in target.parent.iterdir()] == ["atomic.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "f.bin"
    io.atomic_write_bytes(target, b"old")

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        io.atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


def test_weights_are_checked_against_the_recorded_checksum(tmp_path):
    """A flipped bit in a weights file is refused, whether the checksum comes from spec.json
    (cliport.save) or from a training checkpoint's manifest.json (older spec files)."""
    folder = tmp_path / "model"
    folder.mkdir()
    weights = folder / saving.WEIGHTS_FILE
    weights.write_bytes(bytes(range(256)) * 64)
    record = {"file": saving.WEIGHTS_FILE, "size": weights.stat().st_size, "sha256": io.file_sha256(weights)}
    saving.check_weights_file(folder, {"spec": {}, "weights": record})
    raw = bytearray(weights.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    weights.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"model/weights.safetensors: damaged weights file \(SHA-256 .* spec.json\)"):
        saving.check_weights_file(folder, {"spec": {}, "weights": record})
    io.atomic_write_json(folder / "manifest.json", {"files": {saving.WEIGHTS_FILE: record}})
    with pytest.raises(ValueError, match=r"SHA-256 does not match manifest.json"):
        saving.check_weights_file(folder, {"spec": {}})
    weights.write_bytes(bytes(raw[:-3]))
    with pytest.raises(ValueError, match=r"size 16381 bytes, manifest.json says 16384"):
        saving.check_weights_file(folder, {"spec": {}})


@pytest.mark.slow
def test_load_refuses_a_flipped_bit(tmp_path):
    import cliport

    policy = cliport.create_policy("transporter", ["place.n_rotations=4"])
    folder = cliport.save(policy, tmp_path / "model")
    meta = io.read_json(folder / saving.SPEC_FILE)
    assert meta["weights"] == {"file": saving.WEIGHTS_FILE, "size": (folder / saving.WEIGHTS_FILE).stat().st_size,
                               "sha256": io.file_sha256(folder / saving.WEIGHTS_FILE)}
    cliport.load(folder)
    raw = bytearray((folder / saving.WEIGHTS_FILE).read_bytes())
    raw[len(raw) - 1000] ^= 0x10  # inside a tensor: safetensors itself would not notice
    (folder / saving.WEIGHTS_FILE).write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="weights.safetensors: damaged weights file"):
        cliport.load(folder)


def test_quiet_native_output_silences_c_level_writes_and_restores_them(capfd):
    import ctypes

    libc = ctypes.CDLL(None)
    with io.quiet_native_output():
        libc.printf(b"from C on stdout, buffered\n")
        os.write(2, b"from C on stderr\n")
    libc.printf(b"visible again\n")
    libc.fflush(None)
    out, err = capfd.readouterr()
    assert "from C" not in out + err
    assert "visible again" in out


def test_saved_tensors_get_the_mode_of_a_plain_write(tmp_path):
    import torch
    from safetensors.torch import load_file

    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    target = tmp_path / "t.safetensors"
    record = io.atomic_save_tensors(target, {"a": torch.arange(6.0)}, {"format": "test"})
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    assert record == {"size": target.stat().st_size, "sha256": io.file_sha256(target)}
    assert torch.equal(load_file(str(target))["a"], torch.arange(6.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.txt", "t.safetensors"]


def test_the_modules_under_the_package_root_never_import_it_back():
    """``cliport/__init__.py`` re-exports its API from submodules; none of the modules it imports
    (transitively, function-level imports included) may reach back up for the package root."""
    import ast
    from pathlib import Path

    root = Path(io.__file__).resolve().parent
    submodules = {p.stem for p in root.glob("*.py")} | {p.name for p in root.iterdir() if (p / "__init__.py").is_file()}

    def cliport_imports(path):
        found = []
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found += [(a.name, None) for a in node.names if a.name.split(".")[0] == "cliport"]
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "cliport":
                found += [(node.module, a.name) for a in node.names]
        return found

    def module_file(name):
        parts = name.split(".")[1:]
        path = root.joinpath(*parts)
        return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")

    todo = [m for m, _ in cliport_imports(root / "__init__.py") if m != "cliport"]
    seen, back = set(), []
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for module, attr in cliport_imports(module_file(name)):
            if module == "cliport" and (attr is None or attr not in submodules):
                back.append(f"{name} imports cliport{'' if attr is None else '.' + attr}")
            elif module != "cliport":
                todo.append(module)
            elif attr in submodules:
                todo.append(f"cliport.{attr}")
    assert {"cliport.build", "cliport.saving", "cliport.io", "cliport.registry", "cliport.specs"} <= seen
    assert back == []


def test_one_file_record_check_behind_checkpoints_and_saved_policies(tmp_path):
    from cliport import checkpoint as ckpt

    path = tmp_path / "a.bin"
    path.write_bytes(b"x" * 100)
    record = {"size": 100, "sha256": io.file_sha256(path)}
    assert io.file_record_mismatch(path, record) is None
    assert io.file_record_mismatch(tmp_path / "b.bin", record) == "missing"
    assert io.file_record_mismatch(path, {**record, "size": 99}, "x.json") == "size 100 bytes, x.json says 99"
    assert io.file_record_mismatch(path, {"sha256": "0" * 64}, "x.json") == "SHA-256 does not match x.json"
    # A checkpoint folder's manifest goes through the same check, with its own words.
    folder = tmp_path / "step-0000001"
    folder.mkdir()
    (folder / "weights.safetensors").write_bytes(b"w" * 64)
    io.atomic_write_json(folder / "manifest.json", {"files": ckpt.file_records(folder)})
    ckpt.verify(folder)
    (folder / "weights.safetensors").write_bytes(b"w" * 63)
    with pytest.raises(ckpt.CheckpointError, match=r"weights.safetensors: damaged checkpoint file "
                                                   r"\(size 63 bytes, the manifest says 64\)"):
        ckpt.verify(folder)
    (folder / "weights.safetensors").write_bytes(b"v" * 64)
    with pytest.raises(ckpt.CheckpointError, match=r"SHA-256 does not match the manifest"):
        ckpt.verify(folder)
    (folder / "weights.safetensors").unlink()
    with pytest.raises(ckpt.CheckpointError, match="file listed in the manifest is missing"):
        ckpt.verify(folder)
    io.atomic_write_json(folder / "manifest.json", {"files": {"weights.safetensors": {"sha256": "0" * 64}}})
    with pytest.raises(ckpt.CheckpointError, match=r"entry 'files.weights.safetensors' needs an integer 'size'"):
        ckpt.verify(folder)
