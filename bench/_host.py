"""What machine a bench ran on, in its JSON: the same figure on another CPU (or the same VM rebooted onto another
host) is another measurement, and the ratios of one run are what compare across them."""
from __future__ import annotations

import os
import time
from pathlib import Path


def host() -> dict:
    """CPU model, family and model number (x86: family 23 model 1 is a first-generation Zen, which splits every
    256-bit AVX operation into two 128-bit halves), the vector flags the kernels' paths depend on, the cores, when
    the machine booted (a rebooted VM may sit on another host) and its load."""
    info: dict = {"cores": os.cpu_count()}
    try:
        text = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
        fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        flags = set(fields.get("flags", "").split())
        info.update(cpu=fields.get("model name"), family=fields.get("cpu family"), model=fields.get("model"),
                    flags=sorted(flags & {"avx", "avx2", "fma", "avx512f"}))
        btime = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                     if line.startswith("btime"))
        info["booted_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(btime))
        info["load1"] = os.getloadavg()[0]
    except (OSError, StopIteration, ValueError):
        pass
    return info
