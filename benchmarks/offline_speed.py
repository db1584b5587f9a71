"""Pretraining speed of ``sb3_active.offline`` against d3rlpy 2.8.1, side by side in one run.

Issue 3, "Benchmarks / Speed": gradient steps per second of ``pretrain`` for
IQL, CQL, Cal-QL, ReBRAC, AWAC and TD3+BC at d3rlpy's default batch sizes
(AWAC/ReBRAC 1024, others 256) with 2×256 networks on one fixed synthetic
dataset (obs 11, act 3, seeded), target >= 2× d3rlpy for every algorithm.

How it measures
---------------
* d3rlpy runs in its own venv ``benchmarks/.venv-d3rlpy`` (created here on first
  use: ``torch==2.13.0`` first, by that exact pin, so pip takes the CPU wheel on
  disk, then ``d3rlpy==2.8.1`` with the gymnasium it pins), ours in the project
  venv. Each side is one long-lived worker process holding one model per
  algorithm (``_offline_d3rlpy_side.py`` / ``_offline_ours_side.py``).
* Per algorithm and side: build, warm-up steps (not timed), a calibration that
  sizes one measurement to ``--seconds``; then ``--repeats`` timed measurements,
  the two sides alternating (which side goes first alternates too), so that both
  see the same load of the shared machine. Reported: median steps/s per side, the
  ratio of medians, and the median of the paired (adjacent in time) ratios.
* A step includes sampling the batch from the dataset, as in both libraries'
  own training loops.
* FLOP bound: the FLOPs of one gradient step are counted analytically (every
  network evaluation of the step, forward and backward; see ``step_flops``) and
  also counted by ``torch.utils.flop_counter`` on both implementations; the
  machine's matmul throughput is measured on the layer shapes of these networks at
  each batch size, in every repeat (same load as the steps). Best-possible steps/s
  = 1 / sum(FLOPs of each part / throughput at that part's batch).

Usage::

    .venv/bin/python benchmarks/offline_speed.py                 # all six, both sides
    .venv/bin/python benchmarks/offline_speed.py --algos iql,cql --repeats 5 --seconds 6
    .venv/bin/python benchmarks/offline_speed.py --threads 1     # one torch thread per side
    .venv/bin/python benchmarks/offline_speed.py --profile cql   # + torch.profiler table of ours

Writes ``benchmarks/results/offline_speed[_SUFFIX].json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
RESULTS = BENCH_DIR / "results"
WORK = BENCH_DIR / "work"
D3RLPY_VENV = BENCH_DIR / ".venv-d3rlpy"
D3RLPY_PIN = "d3rlpy==2.8.1"
TORCH_PIN = "torch==2.13.0"

sys.path.insert(0, str(BENCH_DIR))
import itertools

from _offline_synthetic import ACT_DIM, OBS_DIM, save_npz, synthetic_transitions
from _offline_worker import RESULT_PREFIX

ALGOS = ("iql", "cql", "calql", "rebrac", "awac", "td3bc")
LABELS = {
    "iql": "IQL",
    "cql": "CQL",
    "calql": "Cal-QL",
    "rebrac": "ReBRAC",
    "awac": "AWAC",
    "td3bc": "TD3+BC",
}
BATCH_SIZE = {"iql": 256, "cql": 256, "calql": 256, "rebrac": 1024, "awac": 1024, "td3bc": 256}
# d3rlpy steps/s measured on this machine before this benchmark existed (issue 3)
ISSUE_REFERENCE = {"iql": 77.0, "cql": 11.5, "calql": 8.6, "rebrac": 29.7, "awac": 27.2, "td3bc": 101.0}
HIDDEN = (256, 256)
N_ACTION_SAMPLES = 10  # CQL / Cal-QL, d3rlpy default
TARGET_RATIO = 2.0


# ----------------------------------------------------------------------------- d3rlpy venv
def ensure_d3rlpy_venv(venv: Path = D3RLPY_VENV) -> Path:
    """Create ``venv`` with d3rlpy 2.8.1 unless it already imports; return its python.

    torch is installed first, by its exact pin, so that pip takes the CPU wheel on
    this machine's disk instead of resolving a plain ``torch`` (a multi-GB CUDA build).
    """
    python = venv / "bin" / "python"
    check = [
        str(python),
        "-c",
        "import d3rlpy, torch; assert d3rlpy.__version__ == '2.8.1', d3rlpy.__version__",
    ]
    if python.exists() and subprocess.run(check, check=False, capture_output=True).returncode == 0:
        return python
    print(f"creating {venv} ({TORCH_PIN}, {D3RLPY_PIN}) ...", flush=True)
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(python), "-m", "pip", "install", "--quiet"]
    subprocess.run([*pip, TORCH_PIN], check=True)
    subprocess.run([*pip, D3RLPY_PIN], check=True)
    subprocess.run(check, check=True)
    return python


# ----------------------------------------------------------------------------- FLOP model
def mlp_flops(d_in: int, d_out: int, hidden: tuple[int, ...] | None = None) -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass of an MLP, per sample (``hidden``: ``HIDDEN``)."""
    dims = (d_in, *(HIDDEN if hidden is None else hidden), d_out)
    return sum(2 * a * b for a, b in itertools.pairwise(dims))


@dataclass(frozen=True)
class Part:
    """``count`` evaluations of one network on ``batch`` samples; ``passes`` in units of one forward.

    passes: 1 = forward only (no_grad: targets, weights); 2 = forward + backward to the
    input only (a frozen critic the actor loss differentiates through); 3 = forward +
    backward to input and weights (a network being trained).
    """

    what: str
    flops_per_sample: int
    batch: int
    passes: int
    count: float = 1.0

    @property
    def flops(self) -> float:
        return self.flops_per_sample * self.batch * self.passes * self.count


def step_flops(algo: str, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM) -> list[Part]:
    """The network evaluations of one gradient step of ``algo`` (its minimal form: shared forwards reused).

    Q: (s, a) -> 1 (two critics + two targets); Gaussian actor: s -> (mu, log_std);
    deterministic actor: s -> a; V: s -> 1. TD3-style methods update the actor every
    2nd step (count 0.5).
    """
    b = BATCH_SIZE[algo]
    q = mlp_flops(obs_dim + act_dim, 1)
    pi_gauss = mlp_flops(obs_dim, 2 * act_dim)
    pi_det = mlp_flops(obs_dim, act_dim)
    v = mlp_flops(obs_dim, 1)
    critic = [Part("Q1,Q2(s,a) train", q, b, 3, 2)]
    if algo == "iql":
        return [
            Part("V(s') target", v, b, 1),
            *critic,
            Part("Q_targ1,2(s,a) for V loss + advantage", q, b, 1, 2),
            Part("V(s) train (also advantage)", v, b, 3),
            Part("pi(s) train (log-prob of data action)", pi_gauss, b, 3),
        ]
    if algo in ("cql", "calql"):
        n = N_ACTION_SAMPLES
        return [
            Part("pi(s') target action (reused for s' samples)", pi_gauss, b, 1),
            Part("Q_targ1,2(s',a') target", q, b, 1, 2),
            *critic,
            Part(f"Q1,Q2 on {n} pi(s) + {n} pi(s') + {n} uniform actions per s, train", q, 3 * n * b, 3, 2),
            Part("pi(s) train (also the s samples)", pi_gauss, b, 3),
            Part("Q1,Q2(s, a~pi) actor loss, backward to action", q, b, 2, 2),
        ]
    if algo == "awac":
        return [
            Part("pi(s') target action", pi_gauss, b, 1),
            Part("Q_targ1,2(s',a') target", q, b, 1, 2),
            *critic,
            Part("pi(s) train (log-prob; also the V sample)", pi_gauss, b, 3),
            Part("Q1,2(s,a) + Q1,2(s,a~pi) advantage", q, b, 1, 4),
        ]
    if algo in ("rebrac", "td3bc"):
        n_q_actor = 2 if algo == "rebrac" else 1  # ReBRAC: min of both critics; TD3+BC: Q1
        return [
            Part("pi_targ(s') target action", pi_det, b, 1),
            Part("Q_targ1,2(s',a') target", q, b, 1, 2),
            *critic,
            Part("pi(s) train, every 2nd step", pi_det, b, 3, 0.5),
            Part(f"Q(s,pi(s)) x{n_q_actor} actor loss, every 2nd step", q, b, 2, 0.5 * n_q_actor),
        ]
    raise KeyError(algo)


def measure_matmul_gflops(
    batches: list[int], seconds: float = 0.4, dtype: str = "float32"
) -> dict[int, float]:
    """GFLOP/s of the matmuls of one training pass of a 2×256 critic, per batch size.

    Per layer (d_in -> d_out) at batch B: forward ``X @ W``, backward ``dY @ W.T`` and
    ``X.T @ dY``, on the shapes of the critic (14 -> 256 -> 256 -> 1), with torch's
    current thread count.
    """
    import torch

    dims = (OBS_DIM + ACT_DIM, *HIDDEN, 1)
    out: dict[int, float] = {}
    for batch in batches:
        layers = []
        for a, b in itertools.pairwise(dims):
            dt = getattr(torch, dtype)
            layers.append(
                (
                    torch.randn(batch, a, dtype=dt),
                    torch.randn(a, b, dtype=dt),
                    torch.randn(batch, b, dtype=dt),
                    torch.randn(b, dtype=dt),
                )
            )
        flops_per_pass = sum(3 * 2 * batch * a * b for a, b in itertools.pairwise(dims))

        def one_pass(layers: list = layers) -> None:
            for x, w, dy, bias in layers:
                torch.addmm(bias, x, w)
                torch.mm(dy, w.T)
                torch.mm(x.T, dy)

        for _ in range(5):
            one_pass()
        n, elapsed = 0, 0.0
        t0 = time.perf_counter()
        while elapsed < seconds:
            one_pass()
            n += 1
            elapsed = time.perf_counter() - t0
        out[batch] = n * flops_per_pass / elapsed / 1e9
    return out


def bound_steps_per_second(
    parts: list[Part], gflops: dict[int, float], critic_gflops: dict[int, float] | None = None
) -> float:
    """Best-possible steps/s: the step's FLOPs at the measured matmul throughput of each part's batch.

    :param critic_gflops: throughput for the critic (Q) parts, e.g. bfloat16 matmuls; default ``gflops``
    """
    critic_gflops = critic_gflops or gflops
    seconds = sum(
        p.flops / ((critic_gflops if p.what.startswith("Q") else gflops)[p.batch] * 1e9) for p in parts
    )
    return 1.0 / seconds


# ----------------------------------------------------------------------------- workers
class Worker:
    """One side's long-lived worker process (see ``_offline_worker.py``)."""

    def __init__(
        self, name: str, python: str, script: Path, dataset: Path, threads: int | None, log: Path
    ) -> None:
        env = dict(os.environ)
        if threads:
            env.update(
                OFFLINE_BENCH_THREADS=str(threads), OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads)
            )
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        self.name = name
        self._log = open(log, "w")  # noqa: SIM115 (lives as long as the worker)
        self._proc = subprocess.Popen(
            [python, str(script), str(dataset)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            cwd=str(ROOT),
            env=env,
        )

    def ask(self, **cmd: Any) -> dict[str, Any]:
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.write(json.dumps(cmd) + "\n")
        self._proc.stdin.flush()
        for line in self._proc.stdout:
            if line.startswith(RESULT_PREFIX):
                return json.loads(line[len(RESULT_PREFIX) :])
            self._log.write(line)
        raise RuntimeError(f"{self.name} worker exited (rc={self._proc.wait()}); see {self._log.name}")

    def close(self) -> None:
        try:
            self.ask(cmd="quit")
        except (RuntimeError, BrokenPipeError, OSError):
            pass
        self._proc.wait(timeout=30)
        self._log.close()


# ----------------------------------------------------------------------------- the run
def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    WORK.mkdir(parents=True, exist_ok=True)
    dataset = WORK / f"offline_speed_synthetic_{args.n_transitions}_seed{args.seed}.npz"
    if not dataset.exists():
        save_npz(str(dataset), synthetic_transitions(args.n_transitions, seed=args.seed))
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    unknown = sorted(set(algos) - set(ALGOS))
    if unknown:
        raise SystemExit(f"unknown algorithm(s) {unknown}; choose from {', '.join(ALGOS)}")

    sides: dict[str, Worker] = {}
    if not args.skip_d3rlpy:
        python = ensure_d3rlpy_venv()
        sides["d3rlpy"] = Worker(
            "d3rlpy",
            str(python),
            BENCH_DIR / "_offline_d3rlpy_side.py",
            dataset,
            args.threads,
            WORK / "speed_d3rlpy.log",
        )
    if not args.skip_ours:
        sides["ours"] = Worker(
            "ours",
            sys.executable,
            BENCH_DIR / "_offline_ours_side.py",
            dataset,
            args.threads,
            WORK / "speed_ours.log",
        )

    result: dict[str, Any] = {
        "command": shlex.join([".venv/bin/python", *sys.argv]),  # run from the repository root
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": {
            "cpu": _cpu_model(),
            "logical_cpus": os.cpu_count(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
        },
        "settings": {
            "n_transitions": args.n_transitions,
            "seed": args.seed,
            "repeats": args.repeats,
            "seconds_per_measurement": args.seconds,
            "warmup_steps": args.warmup,
            "obs_dim": OBS_DIM,
            "act_dim": ACT_DIM,
            "hidden": list(HIDDEN),
            "ours_policy_kwargs": args.ours_policy_kwargs or None,
        },
        "load_start": os.getloadavg(),
        "algorithms": {},
        "matmul_gflops": [],
    }
    batches = sorted({p.batch for a in algos for p in step_flops(a)})
    per_algo: dict[str, dict[str, Any]] = {}
    for i, algo in enumerate(algos):
        entry: dict[str, Any] = {
            "label": LABELS[algo],
            "batch_size": BATCH_SIZE[algo],
            "analytic_flops_per_step": sum(p.flops for p in step_flops(algo)),
            "analytic_parts": [p.__dict__ | {"flops": p.flops} for p in step_flops(algo)],
            "issue_reference_d3rlpy": ISSUE_REFERENCE[algo],
            "sides": {},
        }
        order = list(sides) if i % 2 == 0 else list(reversed(sides))
        for name in order:
            ours = {"net_arch": list(HIDDEN), **(json.loads(args.ours_policy_kwargs) if args.ours_policy_kwargs else {})}
            options = {"policy_kwargs": ours} if name == "ours" else {"hidden_units": list(HIDDEN)}
            reply = sides[name].ask(
                cmd="prepare",
                algo=algo,
                warmup_steps=args.warmup,
                calibrate_seconds=min(1.0, args.seconds),
                options=options,
            )
            side: dict[str, Any] = {"prepare": reply, "measurements": []}
            if reply.get("ok"):
                flops = sides[name].ask(cmd="flops", algo=algo, steps=4)
                side["counted_flops_per_step"] = flops.get("flops_per_step")
                side["counted_flops_by_op"] = flops.get("by_op")
            else:
                print(f"{name} {algo}: n/a ({reply.get('error')})", flush=True)
            entry["sides"][name] = side
        per_algo[algo] = entry
        result["algorithms"][algo] = entry

    for r in range(args.repeats):
        result["matmul_gflops"].append({str(b): g for b, g in measure_matmul_gflops(batches).items()})
        result.setdefault("matmul_gflops_bf16", []).append(
            {str(b): g for b, g in measure_matmul_gflops(batches, dtype="bfloat16").items()}
        )
        for i, algo in enumerate(algos):
            entry = per_algo[algo]
            names = [n for n in sides if entry["sides"][n]["prepare"].get("ok")]
            if (r + i) % 2:
                names.reverse()
            for name in names:
                side = entry["sides"][name]
                steps = max(3, round(side["prepare"]["rate"] * args.seconds))
                reply = sides[name].ask(cmd="measure", algo=algo, steps=steps)
                if reply.get("ok"):
                    side["measurements"].append(reply)
                    print(
                        f"repeat {r + 1}/{args.repeats} {LABELS[algo]:7s} {name:6s} {reply['steps_per_second']:8.1f} steps/s"
                        f"  (load {reply['load_before'][0]:.1f})",
                        flush=True,
                    )
                else:
                    print(f"{name} {algo}: measurement failed: {reply.get('error')}", flush=True)
    for algo in args.profile.split(",") if args.profile else []:
        if "ours" in sides and algo in per_algo and per_algo[algo]["sides"]["ours"]["prepare"].get("ok"):
            reply = sides["ours"].ask(cmd="profile", algo=algo, steps=args.profile_steps, rows=30)
            per_algo[algo]["sides"]["ours"]["profile"] = reply.get("table", reply.get("error"))
        if "d3rlpy" in sides and algo in per_algo and per_algo[algo]["sides"]["d3rlpy"]["prepare"].get("ok"):
            reply = sides["d3rlpy"].ask(cmd="profile", algo=algo, steps=args.profile_steps, rows=30)
            per_algo[algo]["sides"]["d3rlpy"]["profile"] = reply.get("table", reply.get("error"))
    for worker in sides.values():
        worker.close()
    result["load_end"] = os.getloadavg()
    _summarise(result)
    return result


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _summarise(result: dict[str, Any]) -> None:
    """Medians, ratios and FLOP bounds (in place)."""
    keys = result["matmul_gflops"][0].keys() if result["matmul_gflops"] else []
    gflops = {int(k): statistics.median(m[k] for m in result["matmul_gflops"]) for k in keys}
    result["matmul_gflops_median"] = {str(k): v for k, v in gflops.items()}
    bf16_runs = result.get("matmul_gflops_bf16", [])
    gflops_bf16 = {
        int(k): statistics.median(m[k] for m in bf16_runs) for k in (bf16_runs[0] if bf16_runs else [])
    }
    result["matmul_gflops_bf16_median"] = {str(k): v for k, v in gflops_bf16.items()}
    for algo, entry in result["algorithms"].items():
        medians = {}
        for name, side in entry["sides"].items():
            rates = [m["steps_per_second"] for m in side["measurements"]]
            side["median_steps_per_second"] = statistics.median(rates) if rates else None
            cpu_rates = [m["steps"] / m["cpu_seconds"] for m in side["measurements"] if m["cpu_seconds"] > 0]
            side["median_steps_per_cpu_second"] = statistics.median(cpu_rates) if cpu_rates else None
            medians[name] = side["median_steps_per_second"]
        ours, theirs = medians.get("ours"), medians.get("d3rlpy")
        entry["ratio_of_medians"] = ours / theirs if ours and theirs else None
        ours_cpu = entry["sides"].get("ours", {}).get("median_steps_per_cpu_second")
        theirs_cpu = entry["sides"].get("d3rlpy", {}).get("median_steps_per_cpu_second")
        entry["cpu_time_ratio"] = ours_cpu / theirs_cpu if ours_cpu and theirs_cpu else None
        paired = [
            a["steps_per_second"] / b["steps_per_second"]
            for a, b in zip(
                entry["sides"].get("ours", {}).get("measurements", []),
                entry["sides"].get("d3rlpy", {}).get("measurements", []),
                strict=False,
            )
        ]
        entry["paired_ratio_median"] = statistics.median(paired) if paired else None
        entry["meets_target"] = (
            entry["paired_ratio_median"] is not None and entry["paired_ratio_median"] >= TARGET_RATIO
        )
        if gflops:
            bound = bound_steps_per_second(step_flops(algo), gflops)
            entry["bound_steps_per_second"] = bound
            entry["ours_fraction_of_bound"] = ours / bound if ours else None
            entry["d3rlpy_fraction_of_bound"] = theirs / bound if theirs else None
            if gflops_bf16:
                entry["bound_bf16_critic_steps_per_second"] = bound_steps_per_second(
                    step_flops(algo), gflops, gflops_bf16
                )


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "n/a" if x is None else format(x, spec)


def to_markdown(result: dict[str, Any]) -> str:
    s = result["settings"]
    lines = [
        "# Offline pretraining speed: sb3_active.offline vs d3rlpy 2.8.1",
        "",
        f"Command: `{result['command']}`",
        "",
        (
            f"Date {result['date']}; CPU {result['machine']['cpu']} ({result['machine']['logical_cpus']} logical CPUs, "
            f"shared with other jobs); torch {result['machine']['torch']}, {result['machine']['torch_threads']} thread(s) "
            f"per side; load average (1/5/15 min) at start {_load(result['load_start'])}, at end {_load(result['load_end'])}."
        ),
        "",
        (
            f"Synthetic dataset: {s['n_transitions']:,} transitions, obs {s['obs_dim']}, act {s['act_dim']}, seed "
            f"{s['seed']}; networks {'x'.join(map(str, s['hidden']))}; {s['warmup_steps']} warm-up steps + calibration "
            f"excluded; {s['repeats']} repeats of ~{s['seconds_per_measurement']} s per side, sides alternating; "
            "steps/s = median over repeats; ratio = median of the paired (adjacent in time) ours/d3rlpy ratios; "
            "'per CPU-second' = ratio of the medians of steps per process CPU-second (less sensitive to other jobs "
            "with 1 thread; with 2 threads it counts OpenMP spin-waiting too)."
        ),
        "",
        (
            "| algorithm | batch | d3rlpy steps/s | ours steps/s | ours / d3rlpy | target 2× | ours / d3rlpy per CPU-second "
            "| GFLOP/step (analytic) "
            "| GFLOP/step counted d3rlpy / ours | FLOP bound steps/s | d3rlpy % of bound | ours % of bound "
            "| d3rlpy in issue |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    if s.get("ours_policy_kwargs"):
        lines[-2:-2] = [
            (
                f"**Ours with non-default `policy_kwargs={s['ours_policy_kwargs']}`** (the FLOP bound below is the "
                "float32 one)."
            ),
            "",
        ]
    for entry in result["algorithms"].values():
        d3 = entry["sides"].get("d3rlpy", {})
        ours = entry["sides"].get("ours", {})
        ratio = entry.get("paired_ratio_median")
        target = (
            "n/a"
            if ratio is None
            else ("yes" if ratio >= TARGET_RATIO else f"no ({ratio / TARGET_RATIO:.0%} of it)")
        )
        counted = "{} / {}".format(
            _fmt(d3.get("counted_flops_per_step") and d3["counted_flops_per_step"] / 1e9, ".2f"),
            _fmt(ours.get("counted_flops_per_step") and ours["counted_flops_per_step"] / 1e9, ".2f"),
        )
        frac_d3 = entry.get("d3rlpy_fraction_of_bound")
        frac_ours = entry.get("ours_fraction_of_bound")
        lines.append(
            f"| {entry['label']} | {entry['batch_size']} | {_fmt(d3.get('median_steps_per_second'))} "
            f"| {_fmt(ours.get('median_steps_per_second'))} | {_fmt(ratio, '.2f')} | {target} "
            f"| {_fmt(entry.get('cpu_time_ratio'), '.2f')} "
            f"| {entry['analytic_flops_per_step'] / 1e9:.2f} | {counted} | {_fmt(entry.get('bound_steps_per_second'))} "
            f"| {_fmt(frac_d3 and 100 * frac_d3, '.0f')} | {_fmt(frac_ours and 100 * frac_ours, '.0f')} "
            f"| {entry['issue_reference_d3rlpy']} |"
        )
    g = result.get("matmul_gflops_median", {})
    lines += [
        "",
        "Measured matmul throughput (median over repeats; the forward and both backward matmuls of a "
        f"14→{'→'.join(map(str, s['hidden']))}→1 critic): " + ", ".join(f"batch {b}: {v:.0f} GFLOP/s" for b, v in g.items()) + ".",
        "",
        "Same in bfloat16: "
        + (
            ", ".join(
                f"batch {b}: {v:.0f} GFLOP/s" for b, v in result.get("matmul_gflops_bf16_median", {}).items()
            )
            or "n/a"
        )
        + "; FLOP bound with the critic parts in bfloat16 (steps/s): "
        + (
            ", ".join(
                f"{e['label']} {e['bound_bf16_critic_steps_per_second']:.1f}"
                for e in result["algorithms"].values()
                if e.get("bound_bf16_critic_steps_per_second")
            )
            or "n/a"
        )
        + ".",
        "",
        (
            "FLOP bound = 1 / Σ_parts (FLOPs of the part / throughput at the part's batch); the parts (analytic, "
            "minimal form: a forward shared by two losses is counted once; forward = 1, forward+backward to input = 2, "
            "forward+backward to input and weights = 3 forward passes):"
        ),
        "",
    ]
    for entry in result["algorithms"].values():
        parts = "; ".join(
            f"{p['what']} (batch {p['batch']}, ×{p['count']:g}, {p['passes']} passes)"
            for p in entry["analytic_parts"]
        )
        lines.append(f"- **{entry['label']}**: {parts}.")
    missing = [
        f"{e['label']} {n}: {side['prepare'].get('error')}"
        for e in result["algorithms"].values()
        for n, side in e["sides"].items()
        if not side["prepare"].get("ok")
    ]
    if missing:
        lines += ["", "Not measured (n/a): " + "; ".join(missing)]
    models = [
        f"{e['label']} {n}: {side['prepare'].get('model')}"
        for e in result["algorithms"].values()
        for n, side in e["sides"].items()
        if side["prepare"].get("ok")
    ]
    lines += ["", "<details><summary>model sizes (parameters per module)</summary>", ""]
    lines += [f"- {m}" for m in models] + ["", "</details>"]
    if result.get("notes"):
        lines += ["", "## Notes", "", result["notes"]]
    return "\n".join(lines) + "\n"


def _load(load: Any) -> str:
    return "/".join(f"{x:.1f}" for x in load)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--algos", default=",".join(ALGOS), help="comma-separated subset of " + ",".join(ALGOS)
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=4.0, help="length of one timed measurement per side")
    parser.add_argument("--warmup", type=int, default=20, help="untimed gradient steps before calibration")
    parser.add_argument("--n-transitions", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads per side (default: torch's)")
    parser.add_argument("--skip-d3rlpy", action="store_true")
    parser.add_argument("--skip-ours", action="store_true")
    parser.add_argument(
        "--profile", default="", help="comma-separated algorithms to torch.profile on both sides"
    )
    parser.add_argument("--profile-steps", type=int, default=20)
    parser.add_argument(
        "--ours-policy-kwargs",
        default="",
        help='JSON policy_kwargs for our models, e.g. \'{"critic_precision": "bfloat16"}\' (default: none)',
    )
    parser.add_argument("--hidden", default="256,256",
                        help="hidden layer sizes of every network on both sides (default 256,256: both libraries' default)")
    parser.add_argument("--suffix", default="", help="result file name suffix, e.g. _1thread")
    parser.add_argument("--notes", default="", help="free text appended to the markdown (Notes section)")
    parser.add_argument(
        "--render", default="", help="only re-summarise an existing result JSON and rewrite its .md"
    )
    args = parser.parse_args(argv)
    global HIDDEN
    HIDDEN = tuple(int(x) for x in args.hidden.split(","))
    if args.render:
        path = Path(args.render)
        result = json.loads(path.read_text())
        _summarise(result)
        if args.notes:
            result["notes"] = args.notes
        path.write_text(json.dumps(result, indent=1) + "\n")
        path.with_suffix(".md").write_text(to_markdown(result))
        return
    result = run(args)
    result["notes"] = args.notes
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = RESULTS / f"offline_speed{args.suffix}"
    stem.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    stem.with_suffix(".md").write_text(to_markdown(result))
    profiles = [
        f"## {LABELS[a]}, {n}\n\n```\n{side['profile']}\n```\n"
        for a, e in result["algorithms"].items()
        for n, side in e["sides"].items()
        if side.get("profile")
    ]
    if profiles:
        (RESULTS / f"offline_speed{args.suffix}_profile.md").write_text(
            "# torch.profiler tables (self CPU time)\n\n" + "\n".join(profiles)
        )
    print(to_markdown(result))


if __name__ == "__main__":
    main()
