"""Line-protocol worker shared by the two sides of ``offline_speed.py``.

A side (d3rlpy in its own venv, or ours in the project venv) is a long-lived
subprocess that builds one model per algorithm and runs gradient steps on
request, so that both sides are measured the same way: the driver sends one JSON
command per line on stdin; the worker answers one line ``@@RESULT {json}`` on
stdout (anything else a library prints is ignored by the driver).

Commands: ``prepare`` (build + warm-up + calibration), ``measure`` (time n
steps), ``flops`` (count the matmul FLOPs of a few steps with
``torch.utils.flop_counter``), ``profile`` (torch.profiler table of a few steps),
``release``, ``quit``.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

RESULT_PREFIX = "@@RESULT "


def _reply(obj: dict[str, Any]) -> None:
    sys.stdout.write(RESULT_PREFIX + json.dumps(obj) + "\n")
    sys.stdout.flush()


def serve(
    build: Callable[[str, dict[str, Any]], Any],
    run: Callable[[Any, int], None],
    describe: Callable[[Any], dict[str, Any]] | None = None,
) -> None:
    """Answer commands until ``quit`` or end of input.

    :param build: ``build(algo, options) -> state`` makes a ready-to-train model for ``algo``
    :param run: ``run(state, n)`` performs exactly ``n`` gradient steps (sampling included)
    :param describe: ``describe(state) -> dict`` (batch size, parameter counts, ...) for the report
    """
    import torch

    if os.environ.get("OFFLINE_BENCH_THREADS"):
        torch.set_num_threads(int(os.environ["OFFLINE_BENCH_THREADS"]))
    states: dict[str, Any] = {}
    for line in sys.stdin:
        if not line.strip():
            continue
        cmd = json.loads(line)
        try:
            kind = cmd["cmd"]
            if kind == "quit":
                _reply({"ok": True})
                return
            algo = cmd.get("algo", "")
            if kind == "prepare":
                t0 = time.perf_counter()
                states[algo] = build(algo, cmd.get("options", {}))
                build_s = time.perf_counter() - t0
                run(states[algo], int(cmd["warmup_steps"]))  # warm-up, not timed
                n, elapsed = 2, 0.0
                while True:  # calibration: double n until one call lasts calibrate_seconds
                    t0 = time.perf_counter()
                    run(states[algo], n)
                    elapsed = time.perf_counter() - t0
                    if elapsed >= float(cmd["calibrate_seconds"]) or n >= 100_000:
                        break
                    n *= 2
                _reply(
                    {
                        "ok": True,
                        "rate": n / elapsed,
                        "build_seconds": build_s,
                        "torch_threads": torch.get_num_threads(),
                        "torch_version": torch.__version__,
                        "model": describe(states[algo]) if describe else {},
                    }
                )
            elif kind == "measure":
                n = int(cmd["steps"])
                load_before = os.getloadavg()
                c0, t0 = time.process_time(), time.perf_counter()
                run(states[algo], n)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                _reply(
                    {
                        "ok": True,
                        "steps": n,
                        "wall_seconds": wall,
                        "cpu_seconds": cpu,
                        "steps_per_second": n / wall,
                        "load_before": load_before,
                        "load_after": os.getloadavg(),
                    }
                )
            elif kind == "flops":
                from torch.utils.flop_counter import FlopCounterMode

                n = int(cmd["steps"])
                counter = FlopCounterMode(display=False)
                with counter:
                    run(states[algo], n)
                by_op = {str(k): v / n for k, v in counter.get_flop_counts().get("Global", {}).items()}
                _reply({"ok": True, "flops_per_step": counter.get_total_flops() / n, "by_op": by_op})
            elif kind == "profile":
                from torch.profiler import ProfilerActivity, profile

                n = int(cmd["steps"])
                with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
                    run(states[algo], n)
                table = prof.key_averages().table(
                    sort_by="self_cpu_time_total", row_limit=int(cmd.get("rows", 25))
                )
                _reply({"ok": True, "table": table})
            elif kind == "release":
                states.pop(algo, None)
                _reply({"ok": True})
            else:
                _reply({"ok": False, "error": f"unknown command {kind!r}"})
        except Exception as exc:  # noqa: BLE001 (report, keep serving: one broken algorithm must not end the run)
            _reply(
                {"ok": False, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
            )
