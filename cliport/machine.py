"""The name of the machine a figure was measured on (bench scripts, table headers).

``cpu_name()`` gives the CPU model with the instruction-set extensions that decide which kernels
are fastest (and whether bf16 pays); ``machine_description()`` adds the CPU count, or names the
GPU when one is used.
"""
from __future__ import annotations

import os
import platform

__all__ = ["cpu_name", "device_name", "machine_description"]

#: Instruction-set extensions that change which CPU kernels are fastest (and whether bf16 pays).
_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_name() -> str:
    """CPU model with its relevant ISA extensions, e.g. 'AMD EPYC [avx2]'."""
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


def device_name(device) -> str:
    """The GPU's name for a CUDA device, else :func:`cpu_name`."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return cpu_name()


def machine_description() -> str:
    """'AMD EPYC [avx2], 2 CPUs' on a CPU; the GPU's name first when CUDA is available."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    text = f"{cpu_name()}, {cpus} CPU{'s' if cpus != 1 else ''}"
    try:
        import torch

        if torch.cuda.is_available():
            n = torch.cuda.device_count()
            text = f"{n} x {torch.cuda.get_device_name(0)} GPU{'s' if n != 1 else ''}; {text}"
    except ImportError:
        pass
    return text
