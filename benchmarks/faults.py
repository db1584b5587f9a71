"""Fault injection: every fault and bad input the run-dir safety suite injects, with its outcome (issue 13).

Writes ``benchmarks/results/faults.md`` and ``faults.json``: one row per injected fault (kills at each
stage, concurrent starts, corrupt and missing files, planted pickles, bad config values) and the
figures *kills survived*, *inputs tried* and *transitions unaccounted for* (must be 0).

Transitions are counted independently of the library: every env step of every process goes
through a counting wrapper that writes its own per-process tally to disk, so after a kill and a
resume ``unaccounted = real env steps - ledger.spent`` (the ledger may over-count by the journal
rounding: an interrupted iteration is charged up to ``journal_every`` more than it took, never less).

Tiny configs (Pendulum, 8-unit networks, budgets of a few hundred transitions): a few minutes on
one core. Run with ``nice .venv/bin/python benchmarks/faults.py``.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PY = sys.executable
ROWS: list[dict[str, Any]] = []
WORK: list[str] = []  # the scratch folder, replaced by <work> in the table

# ------------------------------------------------------------------------------------------ online driver
DRIVER = textwrap.dedent(
    """
    import os, sys
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC, TD3
    from sb3_active import ActiveO2O

    torch.set_num_threads(1)
    TRAIN, EVAL, N = 100, 50, 8
    BUDGET = N * (TRAIN + EVAL)
    COUNTER = os.path.join(sys.argv[2], f"steps-{os.getpid()}")
    _fd = os.open(COUNTER, os.O_RDWR | os.O_CREAT, 0o644)
    _count = [0]


    class Counting(gym.Wrapper):
        def step(self, action):
            _count[0] += 1
            os.pwrite(_fd, str(_count[0]).encode().ljust(20), 0)
            return self.env.step(action)


    def pendulum():
        return Counting(gym.make("Pendulum-v1", max_episode_steps=50))


    def models():
        def kw():  # a fresh policy_kwargs per model: SB3 adds its own keys to the dict
            return dict(policy_kwargs={"net_arch": [8]}, learning_starts=0, batch_size=16, buffer_size=2000)
        return {"sac": SAC("MlpPolicy", pendulum(), seed=0, **kw()), "td3": TD3("MlpPolicy", pendulum(), seed=1, **kw())}


    if __name__ == "__main__":
        selector = ActiveO2O(models(), env=pendulum, rule="fta", train_steps=TRAIN, eval_steps=EVAL,
                             run_dir=sys.argv[1], seed=0, journal_every=10, pseudo_value=-1200.0)
        print("started", flush=True)
        if len(sys.argv) > 3 and sys.argv[3] == "hold":
            import time
            time.sleep(60)
        selector.learn(BUDGET)
        print("finished", flush=True)
    """
)


def _real_steps(counter_dir: Path) -> int:
    total = 0
    for path in counter_dir.glob("steps-*"):
        text = path.read_text().strip()
        total += int(text) if text else 0
    return total


def _read(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return None


def _record(kind: str, fault: str, where: str, expected: str, ok: bool, outcome: str, **extra: Any) -> None:
    for folder in WORK:
        outcome = outcome.replace(folder, "<work>")
    outcome = " ".join(outcome.split())
    ROWS.append({"kind": kind, "fault": fault, "where": where, "expected": expected, "ok": bool(ok),
                 "outcome": outcome[:260], **extra})
    print(f"[{'ok' if ok else 'FAIL'}] {kind}: {fault} @ {where}: {outcome[:140]}", flush=True)


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))


def _kill_online(work: Path, driver: Path, name: str, condition, sig: int = signal.SIGKILL) -> None:
    """Start the online driver, kill it when ``condition(state, journal)`` holds, resume, check the ledger."""
    run_dir, counters = work / name / "run", work / name / "steps"
    counters.mkdir(parents=True)
    proc = subprocess.Popen([PY, str(driver), str(run_dir), str(counters)], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline, killed = time.monotonic() + 300, False
    while time.monotonic() < deadline and proc.poll() is None:
        if condition(_read(run_dir / "state.json"), _read(run_dir / "inflight.json")):
            proc.send_signal(sig)
            killed = True
            break
        time.sleep(0.005)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    if not killed:
        _record("kill", name, "online", "resumes to completion", False, "the kill point was never reached")
        return
    before = _read(run_dir / "state.json")
    resume = subprocess.run([PY, str(driver), str(run_dir), str(counters)], env=_env(), capture_output=True,
                            text=True, timeout=600, check=False)
    state = _read(run_dir / "state.json")
    real = _real_steps(counters)
    if resume.returncode != 0 or state is None or not state.get("complete"):
        _record("kill", name, "online", "resumes to completion", False,
                f"resume failed (rc {resume.returncode}): {resume.stderr[-300:]}", kills=1, survived=0)
        return
    ledger = state["ledger"]
    counts = ledger.get("counts", ledger)
    totals = {k: sum(int(x) for x in v) for k, v in counts.items() if isinstance(v, list)}
    spent = sum(totals.values())
    history = state["history"]
    per_lineage = [[h["iteration"] for h in history if h["lineage"] == i] for i in range(2)]
    no_repeat = all(its == list(range(1, len(its) + 1)) for its in per_lineage)
    committed_before = 0 if before is None else len(before["history"])
    unaccounted = max(0, real - spent)
    ok = no_repeat and unaccounted == 0 and history[:committed_before] == (before or {}).get("history", [])[:committed_before]
    _record("kill", name, "online", "resumes to completion; no iteration repeated; every transition charged", ok,
            f"{'SIGKILL' if sig == signal.SIGKILL else 'SIGINT'}; resumed, {len(history)} iterations, ledger "
            f"{totals}, real env steps {real}, over-charged {spent - real}",
            kills=1, survived=int(ok), real_steps=real, ledger_spent=spent, unaccounted=unaccounted)


def online_kills(work: Path, driver: Path) -> None:
    def first_training(state, journal):
        return journal is not None and state is not None and not state["history"] and journal["spent"] >= 20

    def mid_training(state, journal):
        return (journal is not None and state is not None and len(state["history"]) >= 2
                and journal["base_commit"] == state["commits"] and 30 <= journal["spent"] < 100)

    def mid_evaluation(state, journal):
        return (journal is not None and state is not None and len(state["history"]) >= 3
                and journal["base_commit"] == state["commits"] and 110 <= journal["spent"] < 150)

    def after_commit(state, journal):
        return state is not None and len(state["history"]) >= 4 and journal is None

    for name, cond in (("during the first iteration's training", first_training),
                       ("mid-training, iteration 3", mid_training),
                       ("mid-evaluation, iteration 4", mid_evaluation),
                       ("between iterations (after a commit)", after_commit)):
        _kill_online(work, driver, name, cond)
    _kill_online(work, driver, "Ctrl-C mid-training", mid_training, sig=signal.SIGINT)


def concurrent_online(work: Path, driver: Path) -> None:
    run_dir, counters = work / "concurrent" / "run", work / "concurrent" / "steps"
    counters.mkdir(parents=True)
    first = subprocess.Popen([PY, str(driver), str(run_dir), str(counters), "hold"], env=_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        first.stdout.readline()
        t0 = time.monotonic()
        second = subprocess.run([PY, str(driver), str(run_dir), str(counters)], env=_env(), capture_output=True,
                                text=True, timeout=300, check=False)
        seconds = time.monotonic() - t0
        message = second.stderr.strip().splitlines()[-1] if second.stderr.strip() else ""
        ok = second.returncode != 0 and f"PID {first.pid}" in message
        _record("concurrent", "second ActiveO2O process on a live run dir", "online",
                "fails at once naming the holder's PID", ok, f"{message} ({seconds:.1f} s incl. imports)")
    finally:
        first.kill()
        first.wait()
    from sb3_active.locking import lock_run_dir

    lock = lock_run_dir(run_dir)
    ok = lock.stale_holder is not None and lock.stale_holder.get("pid") == first.pid
    lock.release()
    _record("concurrent", "lock file left by a SIGKILLed holder", "online", "told stale from live, taken over",
            ok, f"stale holder PID {None if lock.stale_holder is None else lock.stale_holder.get('pid')}")


# ------------------------------------------------------------------------------- corrupt files, pickles
def finished_run(work: Path) -> Path:
    """A finished run dir made in this process on a plain (declarable) Pendulum: the corruption source."""
    import gymnasium as gym
    from stable_baselines3 import SAC, TD3

    from sb3_active import ActiveO2O

    def pendulum() -> gym.Env:
        return gym.make("Pendulum-v1", max_episode_steps=50)

    def kw() -> dict[str, Any]:
        return {"policy_kwargs": {"net_arch": [8]}, "learning_starts": 0, "batch_size": 16, "buffer_size": 2000}

    models = {"sac": SAC("MlpPolicy", pendulum(), seed=0, **kw()), "td3": TD3("MlpPolicy", pendulum(), seed=1, **kw())}
    run_dir = work / "source" / "run"
    selector = ActiveO2O(models, env=pendulum, rule="fta", train_steps=100, eval_steps=50, run_dir=run_dir, seed=0,
                         pseudo_value=-1200.0)
    selector.learn(8 * 150)
    selector.close()
    return run_dir


class _Planted:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def corrupt_files(work: Path, source: Path) -> None:
    from sb3_active import ActiveO2O
    from sb3_active.errors import SB3ActiveError

    cases = [
        ("state.json", "truncated", lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])),
        ("state.json", "garbage", lambda p: p.write_bytes(b"\x00\xffgarbage")),
        ("state.json", "deleted (history present)", lambda p: p.unlink()),
        ("config.json", "truncated", lambda p: p.write_bytes(p.read_bytes()[:40])),
        ("envs.json", "garbage", lambda p: p.write_text("{")),
        ("history.json", "garbage (state intact)", lambda p: p.write_text("[{")),
        ("inflight.json", "garbage journal", lambda p: p.write_text('{"base_comm')),
        ("lineages/sac/model_it4.zip", "truncated", lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])),
        ("lineages/sac/model_it4.zip", "deleted", lambda p: p.unlink()),
        ("lineages/td3/rng_it4.json", "garbage", lambda p: p.write_text("{")),
        ("lineages/td3/buffer_it2.npz", "truncated", lambda p: p.write_bytes(p.read_bytes()[:100])),
        ("lineages/td3/buffer_it3.npz", "deleted", lambda p: p.unlink()),
        (".state.json.tmp-999999", "stale temp file of a dead writer", lambda p: p.write_text("half")),
    ]
    for name, damage, apply in cases:
        run = work / "corrupt" / f"{len(ROWS)}"
        shutil.copytree(source, run)
        (run / ".lock").unlink(missing_ok=True)
        path = run / name
        apply(path)
        try:
            ActiveO2O.load(run).close()
            outcome, clear = "loaded", name in ("history.json", ".state.json.tmp-999999")
            if name.startswith(".state"):
                clear = clear and not path.exists()
                outcome = "loaded; temp file removed" if clear else "loaded; temp file left"
            elif name == "history.json":
                outcome = "loaded (state.json is the commit point; history.json is rewritten at the next commit)"
        except SB3ActiveError as exc:
            message = str(exc)
            short = name.rsplit("/", 1)[-1]
            clear = short in message and ".zip.zip" not in message and "Fix" in message
            outcome = f"{type(exc).__name__}: {message}"
        except Exception as exc:  # noqa: BLE001 - a raw traceback is the failure this row reports
            clear, outcome = False, f"raw {type(exc).__name__}: {exc}"
        _record("corrupt", f"{name} {damage}", "online run dir", "one clear error naming the file, or recovered",
                clear, outcome)


def planted_pickles(work: Path, source: Path, seed_dir: Path | None) -> None:
    from sb3_active import ActiveO2O
    from sb3_active.errors import SB3ActiveError

    marker = work / "pwned"

    def check(fault: str, where: str, action, expect_refusal: bool) -> None:
        marker.unlink(missing_ok=True)
        try:
            action()
            outcome = "ran"
            refused = False
        except SB3ActiveError as exc:
            outcome, refused = f"{type(exc).__name__}: {exc}", True
        ok = not marker.exists() and (refused == expect_refusal)
        _record("pickle", fault, where, "refused or ignored; the pickle never runs", ok,
                ("PICKLE EXECUTED; " if marker.exists() else "not executed; ") + outcome)

    run = work / "pickle" / "declared"
    shutil.copytree(source, run)
    (run / ".lock").unlink(missing_ok=True)
    (run / "env_factories.pkl").write_bytes(pickle.dumps(_Planted(str(marker))))
    check("env_factories.pkl planted beside envs.json", "ActiveO2O.load", lambda: ActiveO2O.load(run).close(), False)
    (run / "envs.json").unlink()
    check("env_factories.pkl planted, envs.json removed", "ActiveO2O.load", lambda: ActiveO2O.load(run), True)
    declared = json.loads((source / "envs.json").read_text())
    declared["env"]["spec"]["entry_point"] = "subprocess:getoutput"
    declared["env"]["spec"]["kwargs"] = {"cmd": f"touch {marker}"}
    (run / "envs.json").write_text(json.dumps(declared))
    check("envs.json naming subprocess:getoutput as the env", "ActiveO2O.load", lambda: ActiveO2O.load(run), True)
    if seed_dir is not None:
        from sb3_active.experiments.report import write_report

        copy = work / "pickle" / "report"
        shutil.copytree(seed_dir, copy)
        for path in copy.rglob("*"):
            if path.suffix in (".zip", ".pkl"):
                path.write_bytes(pickle.dumps(_Planted(str(marker))))
        check("every .zip/.pkl of a seed folder replaced by a planted pickle", "sb3-active report",
              lambda: write_report(copy), False)


# --------------------------------------------------------------------------------- experiment stages
TINY = textwrap.dedent(
    """
    tiny:
      env_id: Pendulum-v1
      dataset:
        id: faults/pendulum/tiny-v0
        collect: {policy: random, n_steps: 400, seed: 0}
      candidates:
        - algo: [td3bc, iql]
          hyperparams:
            batch_size: 32
            learning_starts: 0
            policy_kwargs: "dict(net_arch=[16, 16])"
      pretrain_steps: PRETRAIN
      budget: 1500
      train_steps: 100
      eval_steps: 200
      rule: active
      seeds: [0]
      pseudo_value: -1200.0
    """
)

BAD_VALUES = [
    ("gamma: 5", "batch_size: 32", "batch_size: 32\n        gamma: 5"),
    ("tau: 0", "batch_size: 32", "batch_size: 32\n        tau: 0"),
    ("batch_size: -32", "batch_size: 32", "batch_size: -32"),
    ("learning_rate: -3e-4", "batch_size: 32", "batch_size: 32\n        learning_rate: -3.0e-4"),
    ("learning_rate: abc", "batch_size: 32", "batch_size: 32\n        learning_rate: abc"),
    ("net_arch [16, -3]", "net_arch=[16, 16]", "net_arch=[16, -3]"),
    ("policy: NoSuchPolicy", "    - algo: [td3bc, iql]\n", "    - algo: [td3bc, iql]\n      policy: NoSuchPolicy\n"),
    ("device: gpu", "  seeds: [0]", "  seeds: [0]\n  device: gpu"),
    ("train_freq: 7 (does not divide train_steps)", "learning_starts: 0", "learning_starts: 0\n        train_freq: 7"),
    ("learning_starts: 500 (> train_steps)", "learning_starts: 0", "learning_starts: 500"),
    ("duplicate key budget", "  train_steps: 100", "  train_steps: 100\n  budget: 3000"),
    ("duplicate hyperparameter", "learning_starts: 0", "learning_starts: 0\n        learning_starts: 10"),
]


def bad_values(work: Path) -> None:
    from sb3_active.errors import SB3ActiveError
    from sb3_active.experiments.config import load_config
    from sb3_active.experiments.stages import ensure_dataset, run_experiment

    for label, old, new in BAD_VALUES:
        folder = work / "bad" / f"{len(ROWS)}"
        folder.mkdir(parents=True)
        text = TINY.replace("PRETRAIN", "30")
        assert old in text, old
        path = folder / "bad.yml"
        path.write_text(text.replace(old, new, 1))
        t0 = time.monotonic()
        try:
            config = load_config(path)
            ensure_dataset(config, progress_bar=False)
            run_experiment(config, root=folder / "runs", workers=0, stages=("pretrain",), progress_bar=False)
            ok, outcome = False, "accepted"
        except SB3ActiveError as exc:
            message = str(exc)
            trained = (folder / "runs").exists() and any((folder / "runs").rglob("model.zip"))
            ok = not trained
            outcome = f"{type(exc).__name__} in {time.monotonic() - t0:.1f} s, nothing trained: {message}"
        except Exception as exc:  # noqa: BLE001 - a raw traceback is the failure this row reports
            ok, outcome = False, f"raw {type(exc).__name__}: {exc}"
        _record("bad value", label, "YAML config", "refused before training, naming candidate and key", ok, outcome)


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True, check=False)
    return [int(x) for x in out.stdout.split()]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


def experiment_kills(work: Path) -> Path | None:
    folder = work / "experiment"
    folder.mkdir()
    cfg = folder / "tiny.yml"
    cfg.write_text(TINY.replace("PRETRAIN", "4000"))
    root = folder / "runs"
    seed_dir = root / "tiny" / "seed_0"
    cli = [PY, "-m", "sb3_active.experiments.cli", "run", str(cfg), "--run-dir", str(root), "--no-progress",
           "--workers", "2"]
    env = _env()
    subprocess.run(cli[:4] + ["--help"], env=env, capture_output=True, check=False)  # warm the import caches

    def kill_when(condition, label: str) -> None:
        proc = subprocess.Popen(cli, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline, helpers = time.monotonic() + 400, []
        while time.monotonic() < deadline and proc.poll() is None:
            if condition(proc):
                helpers = _children(proc.pid)
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.02)
        proc.wait()
        t0 = time.monotonic()
        while any(_alive(p) for p in helpers) and time.monotonic() - t0 < 5:
            time.sleep(0.1)
        orphans = [p for p in helpers if _alive(p)]
        for p in orphans:
            os.kill(p, signal.SIGKILL)
        partial = [c.name for c in (seed_dir / "candidates").glob("*") if (c / "model.zip").exists()
                   and not (c / "candidate.json").exists()] if (seed_dir / "candidates").exists() else []
        resume = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=600, check=False)
        state = _read(seed_dir / "online" / "state.json")
        ok = resume.returncode == 0 and not orphans and state is not None and state.get("complete")
        _record("kill", label, "sb3-active run", "workers die with the parent; resumes to completion", bool(ok),
                f"SIGKILL; {len(helpers)} child processes, {len(orphans)} outlived the parent by 5 s; partial "
                f"candidates re-pretrained: {partial or 'none'}; resume rc {resume.returncode}"
                + ("" if resume.returncode == 0 else f": {resume.stderr[-200:]}"),
                kills=1, survived=int(bool(ok)), unaccounted=0)

    def pretraining(proc: subprocess.Popen) -> bool:
        done = list((seed_dir / "candidates").glob("*/candidate.json")) if (seed_dir / "candidates").exists() else []
        return (seed_dir / "experiment.json").exists() and len(_children(proc.pid)) >= 2 and not done

    # a second `sb3-active run` on the same seed folder while the first one holds it
    proc = subprocess.Popen(cli, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 200
        while not (seed_dir / ".lock").exists() or not (seed_dir / ".lock").read_text().strip():
            if time.monotonic() > deadline or proc.poll() is not None:
                break
            time.sleep(0.05)
        second = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=300, check=False)
        last = second.stderr.strip().splitlines()[-1] if second.stderr.strip() else ""
        holder_running = proc.poll() is None
        ok = holder_running and second.returncode == 2 and f"PID {proc.pid}" in last
        _record("concurrent", "second `sb3-active run` on a seed folder in use", "sb3-active run",
                "fails at once naming the holder's PID", ok,
                last if holder_running else "the first run finished before the second started (not tested)")
    finally:
        proc.wait(timeout=600)

    shutil.rmtree(seed_dir)  # the concurrency check ran everything: start again for the kills
    kill_when(pretraining, "during pretraining (2 workers)")

    # kill during the online stage: remove the finished online stage first
    shutil.rmtree(seed_dir / "online")
    (seed_dir / "online_settings.json").unlink(missing_ok=True)
    def online(proc: subprocess.Popen) -> bool:
        state = _read(seed_dir / "online" / "state.json") or {}
        return bool(state.get("history")) and (seed_dir / "online" / "inflight.json").exists()

    kill_when(online, "during the online stage")
    return seed_dir


# --------------------------------------------------------------------------------------------- report
def write_results(seconds: float) -> None:
    kills = [r for r in ROWS if r["kind"] == "kill"]
    inputs = [r for r in ROWS if r["kind"] != "kill"]
    figures = {
        "kills_injected": len(kills),
        "kills_survived": sum(r.get("survived", 0) for r in kills),
        "inputs_tried": len(inputs),
        "inputs_handled": sum(r["ok"] for r in inputs),
        "transitions_unaccounted_for": sum(r.get("unaccounted", 0) for r in kills),
        "real_env_steps_in_online_kills": sum(r.get("real_steps", 0) for r in kills),
        "ledger_spent_in_online_kills": sum(r.get("ledger_spent", 0) for r in kills),
        "failures": sum(not r["ok"] for r in ROWS),
        "seconds": round(seconds, 1),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "faults.json").write_text(json.dumps({"figures": figures, "rows": ROWS}, indent=1))
    lines = [
        "# Fault injection: kills, concurrent starts, corrupt files, planted pickles, bad values",
        "",
        "Made by `nice .venv/bin/python benchmarks/faults.py` (tiny Pendulum configs; raw rows in `faults.json`).",
        "Transitions are counted by a wrapper outside the library (a per-process tally on disk), so",
        "*unaccounted* = real env steps − `ledger.spent`; the ledger may over-charge an interrupted",
        "iteration by the journal rounding (up to `journal_every`), never under-charge it.",
        "",
        f"* kills survived: **{figures['kills_survived']} / {figures['kills_injected']}**",
        (f"* inputs tried (concurrent starts, corrupt files, planted pickles, bad values): **{figures['inputs_tried']}**"
        f", handled as expected: **{figures['inputs_handled']}**"),
        (f"* transitions unaccounted for: **{figures['transitions_unaccounted_for']}** "
        f"(real env steps in the online kills {figures['real_env_steps_in_online_kills']}, ledger "
        f"{figures['ledger_spent_in_online_kills']})"),
        f"* failures: **{figures['failures']}**; wall time {figures['seconds']} s",
        "",
        "Not covered: a kill during the v_R measurement (outside the budget by design, see",
        "`sb3_active/online/evaluation.py`; re-measured on restart, at most `pseudo_value_episodes` episodes);",
        "Ray workers on other nodes (Ray's own clean-up of a dead driver's tasks applies).",
        "",
        "| kind | fault | where | expected | outcome | ok |",
        "|---|---|---|---|---|---|",
    ]
    for r in ROWS:
        outcome = r["outcome"].replace("|", "\\|")
        lines.append(f"| {r['kind']} | {r['fault']} | {r['where']} | {r['expected']} | {outcome} | "
                     f"{'yes' if r['ok'] else '**no**'} |")
    (RESULTS / "faults.md").write_text("\n".join(lines) + "\n")
    print(json.dumps(figures, indent=1))


def main() -> int:
    start = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="sb3-active-faults-"))
    WORK.append(str(work))
    os.environ["MINARI_DATASETS_PATH"] = str(work / "minari")
    os.environ["SB3_ACTIVE_CACHE"] = str(work / "cache")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    driver = work / "online_driver.py"
    driver.write_text(DRIVER)
    try:
        online_kills(work, driver)
        concurrent_online(work, driver)
        source = finished_run(work)
        corrupt_files(work, source)
        bad_values(work)
        seed_dir = experiment_kills(work)
        planted_pickles(work, source, seed_dir)
    finally:
        write_results(time.monotonic() - start)
        shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r["ok"] for r in ROWS) else 1


if __name__ == "__main__":
    sys.exit(main())
