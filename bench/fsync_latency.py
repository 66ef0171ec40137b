"""fsync latency of the data home's disk: the archiver's durability step, timed alone (issue 14's stall hunt).

Appends ``--kb`` kB to a file in a temporary folder under ``--dir`` (default: the system's temporary folder,
usually /tmp; give the data home to measure its disk) and fsyncs it, ``--n`` times at 20 Hz, as the archiver does per batch; prints p50/p99/max and how many took over
50 ms (a Kafka stall, bench/kafka.py). Run it on a quiet machine and again while something else writes (a
training run recording its rollouts, say): the tail is what the archiver's fsync thread keeps off the receive
path. No baseline: it measures the disk. The last line is JSON.

    python bench/fsync_latency.py                 # 400 fsyncs of 30 kB at 20 Hz (20 s)
    python bench/fsync_latency.py --dir ~/.local/share/drivelog --n 1200
    python bench/fsync_latency.py --quick         # CI: 20 fsyncs
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

STALL_MS = 50.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", type=Path, default=None, help="where the file goes (default: a temporary folder)")
    parser.add_argument("--n", type=int, default=400, help="fsyncs (default 400)")
    parser.add_argument("--kb", type=int, default=30, help="kB appended before each fsync (default 30)")
    parser.add_argument("--quick", action="store_true", help="CI: 20 fsyncs")
    args = parser.parse_args()
    n = 20 if args.quick else args.n
    data = os.urandom(1024 * args.kb)
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="drivelog-fsync-") as tmp:
        ms = []
        with open(Path(tmp) / "probe.spool", "ab") as f:
            for _ in range(n):
                f.write(data)
                f.flush()
                began = time.perf_counter()
                os.fsync(f.fileno())
                ms.append((time.perf_counter() - began) * 1e3)
                time.sleep(0.05)
    p50, p99 = np.percentile(ms, [50, 99])
    over = sum(x > STALL_MS for x in ms)
    print(f"{n} fsyncs of {args.kb} kB at 20 Hz: p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {max(ms):.2f} ms, "
          f"{over} over {STALL_MS:.0f} ms")
    print(json.dumps({"bench": "fsync_latency", "quick": args.quick, "n": n, "kb": args.kb,
                      "p50_ms": round(float(p50), 3), "p99_ms": round(float(p99), 3), "max_ms": round(max(ms), 3),
                      "over_stall": over}))


if __name__ == "__main__":
    main()
