"""The CPU a benchmark ran on, for its header line.

The 2-core VMs this project runs on are not all one machine: some sessions get an Intel Xeon with
AVX-512 and AMX-BF16, others an AMD EPYC with AVX2 only (session 15), and bf16 matmuls, which the
training and inference defaults lean on, run several times faster with AMX. So every timing records
the CPU model and the vector extensions that matter (docs/cpu_stack.md, "Which CPU").
"""

from __future__ import annotations

import os
import platform

# the extensions XLA:CPU's dot kernels pick between, in /proc/cpuinfo's spelling
FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu() -> dict:
    """{'model', 'cores', 'flags'}; model 'unknown' where /proc/cpuinfo is absent (macOS)."""
    model, flags = "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and model == "unknown":
                    model = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        model = platform.processor() or "unknown"
    return {"model": model, "cores": os.cpu_count(), "flags": [f for f in FLAGS if f in flags]}


def describe() -> str:
    """One line, e.g. 'AMD EPYC, 2 cores, avx2 (no avx512f/avx512_bf16/amx_bf16)'."""
    c = cpu()
    missing = [f for f in FLAGS if f not in c["flags"]]
    has = "/".join(c["flags"]) or "none of " + "/".join(FLAGS)
    return f"{c['model']}, {c['cores']} cores, {has}" + (f" (no {'/'.join(missing)})" if missing and c["flags"] else "")
