"""The memory of a local run's master and workers, with the noise table shared or not.

    python docs/results/bench/noise_memory.py off 16   # each process draws its own table
    python docs/results/bench/noise_memory.py on 16    # one file, mapped by all of them

Starts ``nsres run --workers N`` of the quickstart preset with the frostbite presets' noise
table (2**25 floats) and 1,000 generations, so that it is still going when sampled: every
service's /proc/<pid>/smaps_rollup every 3 s from 60 s to 150 s, when the run is stopped.
Prints the highest summed PSS of the master and workers (a page shared by n processes
counts 1/n in each), with its anonymous and file parts, then each process's.
Memory only: the run's speed does not matter, so it may run beside other work.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FIELDS = ("Rss", "Pss", "Pss_Anon", "Pss_File")


def services(run_id: str) -> dict[str, str]:
    """pid -> role of the services of run_id."""
    found = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"services.cli" in args and any(run_id.encode() in a for a in args):
            found[pid] = args[args.index(b"services.cli") + 1].decode()
    return found


def memory(pid: str) -> dict[str, int]:
    """The FIELDS of pid's smaps_rollup, in MB ({} if it is gone)."""
    values = {}
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            key, *rest = line.split()
            if key.rstrip(":") in FIELDS:
                values[key.rstrip(":")] = int(rest[0]) // 1024
    except OSError:
        return {}
    return values


def main(mode: str, workers: int) -> None:
    """Run, sample, print."""
    out = tempfile.mkdtemp(prefix="noise-memory-")
    run_id = f"noise-memory-{mode}"
    env = dict(os.environ, NSRES_NOISE_CACHE="off" if mode == "off" else f"{out}/cache")
    argv = ["nsres", "run", "--preset", "quickstart", "--run-id", run_id, "--out-dir", out,
            "--workers", str(workers), "--set", "run.generations=1000",
            "--set", "strategy.noise_table_size=33554432"]  # fmt: skip
    run = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    best: tuple[dict[str, int], list[tuple[str, dict[str, int]]]] | None = None
    start = time.time()
    try:
        while run.poll() is None and time.time() - start < 150:
            rows = [(role, memory(pid)) for pid, role in services(run_id).items()]
            rows = [(role, m) for role, m in rows if role in ("master", "worker") and m]
            if len(rows) == workers + 1 and time.time() - start > 60:
                total = {k: sum(m[k] for _, m in rows) for k in FIELDS}
                if best is None or total["Pss"] > best[0]["Pss"]:
                    best = (total, rows)
            time.sleep(3)
    finally:
        run.terminate()
        run.wait()
        shutil.rmtree(out, ignore_errors=True)
    if best is None:
        sys.exit("the run's master and workers were never all up after 60 s")
    print(f"{mode}: master + {workers} workers (MB): {best[0]}")
    for role, m in sorted(best[1], key=lambda r: r[0]):
        print(f"    {role}: {m}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
