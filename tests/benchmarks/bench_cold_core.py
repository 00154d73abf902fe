"""Why a prediction in the app is slower than in a loop: the same layer, warm and after a pause.

Run by hand (not collected by pytest)::

    .venv/bin/python tests/benchmarks/bench_cold_core.py [--calls 100]

The layer is of the shape of the shipped branches' first fully connected layer (1984 -> 1024,
int8 weights, batch 1: ``core.nets.Int8Linear``), randomly initialised (the time does not depend on
the values), timed:

- back to back;
- after a 30 ms sleep (what a stroke's prediction follows in the app);
- after 30 ms in which the weights are read every 5 ms (data kept in the caches);
- after a 30 ms sleep, with the weights on transparent huge pages (no TLB misses);
- after 30 ms of spinning in Python (the core kept busy).

Prints one JSON object: p50 and p90 in microseconds for each.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import mmap
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.nets import Int8Linear, int8_linear_available  # noqa: E402

HUGE_PAGE = 2 << 20


def _on_huge_pages(t: torch.Tensor) -> tuple[torch.Tensor, mmap.mmap]:
    """A copy of ``t`` in an anonymous mapping advised for transparent huge pages (2 MiB aligned)."""
    buf = mmap.mmap(-1, t.numel() * t.element_size() + 2 * HUGE_PAGE, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    if hasattr(buf, "madvise") and hasattr(mmap, "MADV_HUGEPAGE"):
        buf.madvise(mmap.MADV_HUGEPAGE)
    offset = (-ctypes.addressof(ctypes.c_char.from_buffer(buf))) % HUGE_PAGE
    out = torch.frombuffer(buf, dtype=t.dtype, count=t.numel(), offset=offset).view_as(t)
    out.copy_(t)
    return out, buf


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=100)
    args = ap.parse_args(argv)
    if not int8_linear_available():
        print(json.dumps({"error": "the int8 weight op is not available on this CPU/torch"}))
        return 1
    torch.set_num_threads(1)
    torch.manual_seed(0)
    layer = Int8Linear(torch.nn.Linear(1984, 1024).eval())
    huge = Int8Linear(torch.nn.Linear(1984, 1024).eval())
    huge.weight_int8, _keep = _on_huge_pages(huge.weight_int8)
    x = torch.randn(1, 1984)

    def touch_every_5ms(total_s=0.03):
        for _ in range(int(round(total_s / 0.005))):
            time.sleep(0.005)
            layer.weight_int8.sum(dtype=torch.int32)

    def spin(total_s=0.03):
        t_end = time.perf_counter() + total_s
        while time.perf_counter() < t_end:
            pass

    cases = {
        "back_to_back": (layer, lambda: None),
        "after_30ms_sleep": (layer, lambda: time.sleep(0.03)),
        "after_30ms_reading_the_weights_every_5ms": (layer, touch_every_5ms),
        "after_30ms_sleep_huge_pages": (huge, lambda: time.sleep(0.03)),
        "after_30ms_spinning": (layer, spin),
    }
    out = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}",
           "layer": "Int8Linear 1984 -> 1024, batch 1, one thread"}
    with torch.inference_mode():
        for name, (lin, pause) in cases.items():
            for _ in range(20):
                lin(x)
            us = []
            for _ in range(args.calls):
                pause()
                t0 = time.perf_counter()
                lin(x)
                us.append((time.perf_counter() - t0) * 1e6)
            out[name] = {"p50_us": round(float(np.percentile(us, 50)), 1), "p90_us": round(float(np.percentile(us, 90)), 1)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
