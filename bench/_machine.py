"""The name of the machine a figure was measured on, for the JSON lines of every bench script."""
from __future__ import annotations

import platform

import torch

#: Instruction-set extensions that change which CPU kernels are fastest (and whether bf16 pays).
_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_name() -> str:
    """CPU model with its relevant ISA extensions, e.g. 'Intel(R) Xeon(R) Processor [avx2 avx512f amx_bf16]'."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    present = [f for f in _FLAGS if f in flags]
    return f"{model} [{' '.join(present)}]" if present else model


def device_name(device: torch.device | str) -> str:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return cpu_name()
