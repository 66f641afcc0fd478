"""What every benchmark result file records about the machine that produced it."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

VECTOR_ISA = ("avx512f", "avx512bw", "avx512vl", "avx2", "fma", "avx", "sse4_2")


def machine() -> dict:
    """The CPU model, its vector ISA flags, threads, torch and compiler versions, and the
    build of the native kernels loaded in this process (None when they are not)."""
    import torch

    from orca_torch.functional import native_info

    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model in ("", platform.machine(), "x86_64"):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    try:
        cc = subprocess.run(["cc", "--version"], capture_output=True, text=True).stdout
        compiler = cc.splitlines()[0] if cc else None
    except OSError:
        compiler = None
    info = native_info()
    return {
        "cpu": model,
        "isa": [f for f in VECTOR_ISA if f in flags],
        "cores": len(os.sched_getaffinity(0)),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "compiler": compiler,
        "native_build": info.build,
    }
