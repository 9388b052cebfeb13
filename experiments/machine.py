"""The machine line every experiment script records beside its numbers."""

from __future__ import annotations

import platform
from pathlib import Path

UNITS = ("avx2", "avx512f", "avx512_bf16", "amx_tile")


def cpu() -> str:
    """The CPU's model name and the vector units that decide the update's speed: the same
    model name ("Intel(R) Xeon(R) Processor") hides machines with and without AVX-512."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux
        text = ""
    pairs = (line.split(":", 1) for line in text.splitlines() if ":" in line)
    fields = {key.strip(): value.strip() for key, value in pairs}  # the last core's
    model = fields.get("model name") or platform.processor() or platform.machine() or "unknown"
    if "flags" not in fields:  # not x86 (an ARM cpuinfo has "Features")
        return model
    units = [unit for unit in UNITS if unit in fields["flags"].split()]
    return f"{model} ({', '.join(units) or 'no AVX2'})"
