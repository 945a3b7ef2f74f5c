"""The glibc allocator setting of the ``cliport`` command: large blocks from the heap, kept for
reuse. Checked in a fresh interpreter, since it changes the process it runs in."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from cliport import allocator

PROBE = r"""
import os, resource, sys
import numpy as np
if sys.argv[1] == "retain":
    from cliport.allocator import retain_freed_memory
    assert retain_freed_memory() is True
    assert os.environ["MALLOC_MMAP_MAX_"] == "0"
if sys.argv[1] == "retain-then-return":
    from cliport.allocator import retain_freed_memory, return_freed_memory
    assert retain_freed_memory() is True and return_freed_memory() is True
    assert os.environ["MALLOC_MMAP_THRESHOLD_"] == "131072" and "MALLOC_MMAP_MAX_" not in os.environ
size = int(sys.argv[2])
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    a = np.ones(size, dtype=np.uint8)
    del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str, size: int = 64 << 20) -> int:
    # numpy asks for transparent huge pages on large arrays where the kernel allows it; whether it
    # gets them depends on the machine's memory state, and a 2 MiB page counts one fault for 512
    # small ones. Without the request both runs count small pages, which is what is compared.
    # The probe starts from glibc's defaults: an earlier ``cliport`` command run in this process
    # (cli.main) puts its MALLOC_* settings in os.environ for child processes.
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env["NUMPY_MADVISE_HUGEPAGE"] = "0"
    out = subprocess.run([sys.executable, "-c", PROBE, mode, str(size)], capture_output=True, text=True, check=True, env=env)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_retained_blocks_are_reused_instead_of_faulted_in_again():
    default, retained = _faults("default"), _faults("retain")
    # By default each of the 20 blocks is a fresh mapping whose pages fault in again; retained,
    # the first block's pages are reused by the other 19.
    assert retained * 4 < default, (default, retained)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_returned_blocks_go_back_to_the_os_even_below_the_dynamic_threshold():
    # 8 MiB: glibc maps the first block, raises its threshold above 8 MiB when it is freed and
    # serves the other 19 from the heap, keeping the memory; with the threshold fixed at 128 KiB
    # (after retain_freed_memory, which it undoes) every block is mapped and unmapped again.
    size = 8 << 20
    default, returned = _faults("default", size), _faults("retain-then-return", size)
    assert default * 4 < returned, (default, returned)


def test_the_command_applies_it_unless_opted_out(monkeypatch):
    from cliport import cli

    calls = []
    monkeypatch.setattr(cli, "retain_freed_memory", lambda: calls.append(1) or True)
    monkeypatch.setenv(allocator.ENV_OPT_OUT, "0")
    assert cli.main(["tasks"]) == 0
    assert calls == []
    monkeypatch.delenv(allocator.ENV_OPT_OUT)
    assert cli.main(["tasks"]) == 0
    assert calls == [1]
