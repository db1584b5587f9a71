"""How long `make demo` takes: `sb3-active run zoo_configs/demo.yml` from scratch in a fresh folder.

    .venv/bin/python benchmarks/demo_time.py [--cores 0,1]

Runs the demo as a subprocess with an empty Minari root and run directory (so the dataset, the
behaviour policy and the candidates are all built), pinned to the given CPU cores, and writes the
wall time, the CPU time, the machine's load average and the chosen policy to
``benchmarks/results/demo_time.json`` and ``demo_time.md``. A second run on the finished run
directory is timed too (it must train nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results"


def timed_run(command: list[str], cwd: Path, env: dict[str, str]) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"demo failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    chosen = [line for line in proc.stdout.splitlines() if line.startswith("Chosen policy:")]
    return {
        "wall_s": round(wall, 1),
        "cpu_s": round((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), 1),
        "load_average_at_start": round(load, 2),
        "chosen_policy": chosen[0].split(":", 1)[1].strip() if chosen else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cores", default="0,1", help="CPU cores to pin the demo to (taskset list)")
    args = parser.parse_args()
    script = Path(sys.executable).parent / "sb3-active"
    work = Path(tempfile.mkdtemp(prefix="sb3-active-demo-"))
    env = dict(os.environ, MINARI_DATASETS_PATH=str(work / "minari"), SB3_ACTIVE_CACHE=str(work / "cache"),
               MPLBACKEND="Agg")
    command = ["taskset", "-c", args.cores, str(script), "run", str(REPO / "zoo_configs" / "demo.yml"), "--no-progress"]
    fresh = timed_run(command, work, env)
    again = timed_run(command, work, env)
    record = {
        "command": f".venv/bin/python benchmarks/demo_time.py --cores {args.cores}",
        # as run from the repository root: no absolute path of this machine in the results
        "demo_command": " ".join(os.path.relpath(c, REPO) if c.startswith(str(REPO)) else c for c in command[3:]),
        "cores": args.cores,
        "cpu_count": os.cpu_count(),
        "machine": platform.platform(),
        "fresh": fresh,
        "rerun_on_finished_run_dir": again,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "demo_time.json").write_text(json.dumps(record, indent=2))
    md = [
        "# `make demo` timing",
        "",
        (f"Command: `{record['command']}` (runs `{record['demo_command']}` in a fresh folder, pinned to cores "
        f"{args.cores})."),
        "",
        "| run | wall s | CPU s | load average at start |",
        "|---|---|---|---|",
        (f"| fresh (dataset + behaviour policy + 4 candidates + online) | {fresh['wall_s']} | {fresh['cpu_s']} | "
        f"{fresh['load_average_at_start']} |"),
        f"| re-run on the finished run dir | {again['wall_s']} | {again['cpu_s']} | {again['load_average_at_start']} |",
        "",
        (f"Chosen policy: `{fresh['chosen_policy']}`. Machine: {record['machine']}, {record['cpu_count']} CPUs. "
        "A load average above the core count means other work shared the cores: wall time is then longer "
        "than on an idle machine, CPU time is not."),
        "",
    ]
    (RESULTS / "demo_time.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
