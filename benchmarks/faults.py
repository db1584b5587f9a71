"""Fault injection: every fault and bad input the safety suite injects, with its outcome (issues 13 and 21).

Writes ``benchmarks/results/faults.md`` and ``faults.json``: one row per injected fault and the figures
*kills survived*, *bad inputs per class and surface*, *tracebacks*, *payloads executed* and *transitions
unaccounted for* (must be 0). The parts (``faults.py [PART ...]``, all by default):

* ``kills``: SIGKILL / Ctrl-C of an ``ActiveO2O`` process at each stage, then resume; a second process on a
  live run dir; a stale lock;
* ``inputs``: >= 150 bad inputs generated from tables (key x bad value: nan, inf, -1, 1e400, 2**64, strings,
  lists, mappings, bools, null; unknown and missing keys; whole bad files) over three surfaces: YAML files
  through ``sb3-active run``, command-line mistakes, Python API calls. Each outcome is classified from
  outside the library: *clear-before-spend*, *late*, *traceback*, *accepted* (each accepted row says why
  that is right), *unclear* (an error that does not name the key, or spans several lines), *hung*;
* ``corrupt``: damaged files of an ``ActiveO2O`` run dir (``ActiveO2O.load``), and every file of a finished
  ``sb3-active run`` seed folder truncated / garbage / empty / deleted, then ``report``, ``select``, ``run``;
* ``pickles``: planted pickles (``env_factories.pkl``, a declared env naming other code, a seed folder's zips)
  and ``state.json`` edits that point resume at one (``buffer_mode: pickle``, model / best paths outside their
  folder, a lineage dirname ``../..``): a marker file shows whether a payload ran;
* ``disk``: ENOSPC after a byte budget while the dataset is collected and while the run dir is written
  (pretraining, online stage), then the same command with space freed;
* ``concurrency``: two ``sb3-active run`` on one fresh run dir, and two experiments sharing one missing dataset;
* ``experiment``: a second ``sb3-active run`` on a seed folder in use, kills during pretraining (2 workers)
  and the online stage.

Transitions are counted independently of the library: every env step of every process goes through a
counting wrapper (or a patched ``PendulumEnv.step``) that writes its own per-process tally to disk, so after a
kill and a resume ``unaccounted = real env steps - ledger.spent`` (the ledger may over-count by the journal
rounding: an interrupted iteration is charged up to ``journal_every`` more than it took, never less).

Tiny configs (Pendulum, 8-unit networks, budgets of a few hundred transitions). Run with
``nice .venv/bin/python benchmarks/faults.py``.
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


# ------------------------------------------------------------------------------------ fork-server driver
#: One warm process (torch, SB3, sb3-active, the dataset imported once) that forks a fresh child per case:
#: each child runs the real console entry point (``sb3_active.experiments.cli:main``, what ``sb3-active``
#: runs) or a Python API snippet, with its own stdout/stderr files and exit status, so a case costs a fork
#: instead of a 4 s interpreter start. Env steps are tallied outside the library by patching
#: ``PendulumEnv.step`` (the base env under every wrapper) to write a per-process count to disk.
FORK_DRIVER = textwrap.dedent(
    """
    import json, os, sys, time, traceback
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch
    torch.set_num_threads(1)
    from gymnasium.envs.classic_control import pendulum as _pendulum

    CASES, RESULTS, STEPS, DATASET = sys.argv[1:5]
    _fds, _count, _step = {}, {}, _pendulum.PendulumEnv.step


    def counting_step(self, action):
        pid = os.getpid()
        _count[pid] = _count.get(pid, 0) + 1
        if pid not in _fds:
            _fds[pid] = os.open(os.path.join(STEPS, f"steps-{pid}"), os.O_RDWR | os.O_CREAT, 0o644)
        os.pwrite(_fds[pid], str(_count[pid]).encode().ljust(20), 0)
        return _step(self, action)


    _pendulum.PendulumEnv.step = counting_step

    import gymnasium as gym
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401
    from stable_baselines3 import SAC, TD3
    import sb3_active
    from sb3_active import ActiveO2O, SB3ActiveError
    from sb3_active.experiments import build, cli, config, report, stages  # noqa: F401
    import sb3_active.offline  # noqa: F401
    from sb3_active.data import load_dataset
    if DATASET != "-":
        load_dataset(DATASET)


    def pendulum():
        return gym.make("Pendulum-v1", max_episode_steps=50)


    def models(n=2):
        def kw():
            return dict(policy_kwargs={"net_arch": [8]}, learning_starts=0, batch_size=16, buffer_size=2000)
        makers = [("sac", lambda: SAC("MlpPolicy", pendulum(), seed=0, **kw())),
                  ("td3", lambda: TD3("MlpPolicy", pendulum(), seed=1, **kw()))]
        return {name: make() for name, make in makers[:n]}


    models()  # SB3's first model pays its lazy imports here, once, not in every child

    def child(case):
        os.makedirs(case["folder"], exist_ok=True)
        os.chdir(case["folder"])
        for fd, name in ((1, "stdout.txt"), (2, "stderr.txt")):
            os.dup2(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644), fd)
        code = 1
        try:
            if case["type"] == "cli":
                sys.argv = ["sb3-active", *case["argv"]]
                code = cli.main()
            else:
                namespace = dict(sb3_active=sb3_active, ActiveO2O=ActiveO2O, pendulum=pendulum, models=models,
                                 gym=gym, SAC=SAC, TD3=TD3, np=__import__("numpy"), **case.get("variables", {}))
                try:
                    exec(case["code"], namespace)
                    code = 0
                except SB3ActiveError as exc:
                    print(f"{type(exc).__module__}.{type(exc).__name__}: {exc}", file=sys.stderr)
                    code = 2
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            if not isinstance(exc.code, int) and exc.code is not None:
                print(exc.code, file=sys.stderr)
        except BaseException:
            traceback.print_exc()
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


    with open(CASES) as f:
        cases = json.load(f)
    with open(RESULTS, "a") as out:
        for case in cases:
            sys.stdout.flush()
            sys.stderr.flush()
            t0 = time.monotonic()
            pid = os.fork()
            if pid == 0:
                child(case)
            deadline, status = t0 + case.get("timeout", 120), None
            while status is None:
                done, st = os.waitpid(pid, os.WNOHANG)
                if done:
                    status = st
                elif time.monotonic() > deadline:
                    os.kill(pid, 9)
                    status = os.waitpid(pid, 0)[1]
                    case["timed_out"] = True
                else:
                    time.sleep(0.01)
            rc = os.waitstatus_to_exitcode(status)
            path = os.path.join(STEPS, f"steps-{pid}")
            steps = int(open(path).read().strip() or 0) if os.path.exists(path) else 0
            read = lambda name: open(os.path.join(case["folder"], name), errors="replace").read()
            out.write(json.dumps({"id": case["id"], "rc": rc, "seconds": round(time.monotonic() - t0, 2),
                                  "steps": steps, "stderr": read("stderr.txt")[-4000:],
                                  "stdout": read("stdout.txt")[-1500:],
                                  "timed_out": bool(case.get("timed_out"))}) + "\\n")
            out.flush()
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
    outcome = outcome.replace(str(ROOT), "<repo>")  # no path of this machine in the committed results
    outcome = " ".join(outcome.split())
    ROWS.append({"kind": kind, "fault": fault, "where": where, "expected": expected, "ok": bool(ok),
                 "outcome": outcome[:700], **extra})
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

# ----------------------------------------------------------------------------------------------- bad inputs
DATASET_ID = "faults/pendulum/tiny-v0"
#: the base experiment every YAML case changes one thing of (tiny: 20 offline steps, N = 4 iterations)
BASE_EXPERIMENT: dict[str, Any] = {
    "env_id": "Pendulum-v1",
    "dataset": {"id": DATASET_ID, "collect": {"policy": "random", "n_steps": 400, "seed": 0}},
    "candidates": [{"algo": ["td3bc", "iql"], "hyperparams": {
        "batch_size": 32, "learning_starts": 0, "policy_kwargs": "dict(net_arch=[8])"}}],
    "pretrain_steps": 20,
    "budget": 600,
    "train_steps": 100,
    "eval_steps": 50,
    "rule": "active",
    "rule_kwargs": {"window": 3},
    "seeds": [0],
    "pseudo_value": -1200.0,
}
_SENTINEL = "@@BAD@@"
#: bad value -> its YAML spelling
TOKENS = {
    "nan": ".nan", "inf": ".inf", "-inf": "-.inf", "-1": "-1", "0": "0", "1.5": "1.5", "1e400": "1e400",
    "2**64": "18446744073709551616", "string": "abc", "list": "[1, 2]", "mapping": "{a: 1}", "bool": "true",
    "null": "null",
}
ALL = tuple(TOKENS)
#: (key path, the word the message must name, bad values, {value: why accepting it is right})
YAML_KEYS: list[tuple[str, str, tuple[str, ...], dict[str, str]]] = [
    # 2**64 transitions / offline steps would be a valid run that never ends: left out
    ("budget", "budget", tuple(t for t in ALL if t != "2**64"), {}),
    ("train_steps", "train_steps", ALL, {}),
    ("eval_steps", "eval_steps", ALL, {}),
    ("pretrain_steps", "pretrain_steps", tuple(t for t in ALL if t != "2**64"),
     {"0": "no offline steps: the candidates start from their initialisation (valid edge)"}),
    ("eval_episodes", "eval_episodes", ALL, {"null": "the default: evaluate by eval_steps"}),
    ("fixed_reset_seed", "fixed_reset_seed", ALL,
     {"0": "a valid seed", "null": "documented: stochastic starts"}),
    ("seeds.0", "seeds", ALL, {"0": "a valid seed"}),
    ("pseudo_value", "pseudo_value", ALL,
     {"-1": "any finite v_R", "0": "any finite v_R", "1.5": "any finite v_R", "2**64": "finite (1.8e19)",
      "null": "documented: v_R measured (outside the budget)"}),
    ("rule_kwargs.window", "window", ALL, {}),
    ("device", "device", ("string", "-1", "list", "null", "bool"), {}),
    ("rule", "rule", ("string", "-1", "list", "null"), {}),
    ("evaluate_pretrained", "evaluate_pretrained", ("string", "-1", "null"), {}),
    ("env_id", "env_id", ("string", "-1", "null", "list"), {}),
    ("dataset.id", "dataset.id", ("-1", "null", "list"), {}),
    ("dataset.download", "download", ("string", "-1", "null"), {}),
    ("dataset.collect.n_steps", "n_steps", ("nan", "inf", "-1", "0", "1.5", "1e400", "string", "list"), {}),
    ("dataset.collect.seed", "seed", ("-1", "2**64", "1.5", "string", "nan"), {}),
    ("dataset.collect.action_noise", "action_noise", ("nan", "inf", "-1", "1e400", "string", "list"), {}),
    ("dataset.collect.deterministic", "deterministic", ("string", "-1", "null"), {}),
    ("candidates.0.hyperparams.learning_rate", "learning_rate",
     ("nan", "inf", "-1", "0", "1e400", "string", "list", "bool", "null"), {}),
    ("candidates.0.hyperparams.gamma", "gamma",
     ("nan", "inf", "-1", "0", "1.5", "1e400", "string", "list", "bool"), {"0": "[0, 1] holds 0 (valid edge)"}),
    ("candidates.0.hyperparams.tau", "tau", ("nan", "inf", "-1", "0", "1.5", "1e400", "string", "list", "bool"), {}),
    ("candidates.0.hyperparams.batch_size", "batch_size",
     ("nan", "inf", "-1", "0", "1.5", "1e400", "2**64", "string", "list", "bool"), {}),
    ("candidates.0.hyperparams.buffer_size", "buffer_size",
     ("nan", "inf", "-1", "0", "1.5", "1e400", "2**64", "string", "list"), {}),
    ("candidates.0.hyperparams.learning_starts", "learning_starts",
     ("nan", "inf", "-1", "0", "1.5", "1e400", "string", "list"),
     {"0": "train from the first step (valid edge)"}),
    ("candidates.0.hyperparams.policy_delay", "policy_delay", ("nan", "inf", "-1", "0", "1.5", "string"), {}),
    # td3bc and iql share the hyperparams: iql takes no target_policy_noise, so 0 is refused too (naming it)
    ("candidates.0.hyperparams.target_policy_noise", "target_policy_noise", ("nan", "inf", "-1", "0", "string"), {}),
    ("candidates.0.hyperparams.gradient_steps", "gradient_steps",
     ("nan", "inf", "-1", "1.5", "1e400", "string", "list"),
     {"-1": "SB3's meaning: as many gradient steps as env steps"}),
    ("candidates.0.pretrain_steps", "pretrain_steps", ("nan", "-1", "string", "1e400"), {}),
]
#: (key path, bad value) -> the word the message names instead of the key: a train_steps / eval_steps /
#: eval_episodes of 2**64 is a valid integer that no budget pays for, so the budget check names ``budget``
NAMED_BY = {(key, "2**64"): "budget" for key in ("train_steps", "eval_steps", "eval_episodes")}
#: (label, what to do to the base experiment, the word the message must name, expected "refuse"/"accept")
YAML_EDITS: list[tuple[str, Any, str, str]] = [
    ("hyperparams.noise_std: .nan with noise_type normal",
     {"candidates.0.hyperparams.noise_type": "normal", "candidates.0.hyperparams.noise_std": ".nan"}, "noise_std", "refuse"),
    ("hyperparams.noise_std: -1 with noise_type normal",
     {"candidates.0.hyperparams.noise_type": "normal", "candidates.0.hyperparams.noise_std": "-1"}, "noise_std", "refuse"),
    ("hyperparams.noise_std: .inf with noise_type normal",
     {"candidates.0.hyperparams.noise_type": "normal", "candidates.0.hyperparams.noise_std": ".inf"}, "noise_std", "refuse"),
    ("hyperparams.noise_type: pink", {"candidates.0.hyperparams.noise_type": "pink",
                                       "candidates.0.hyperparams.noise_std": "0.1"}, "noise_type", "refuse"),
    ("hyperparams.train_freq: 0", {"candidates.0.hyperparams.train_freq": "0"}, "train_freq", "refuse"),
    ("hyperparams.train_freq: 7 (does not divide train_steps)", {"candidates.0.hyperparams.train_freq": "7"},
     "train_freq", "refuse"),
    ("hyperparams.train_freq: [1, hour]", {"candidates.0.hyperparams.train_freq": "[1, hour]"}, "train_freq", "refuse"),
    ("hyperparams.train_freq: [0, step]", {"candidates.0.hyperparams.train_freq": "[0, step]"}, "train_freq", "refuse"),
    ("hyperparams.train_freq: .nan", {"candidates.0.hyperparams.train_freq": ".nan"}, "train_freq", "refuse"),
    ("hyperparams.policy_kwargs: net_arch [16, -3]", {"candidates.0.hyperparams.policy_kwargs": '"dict(net_arch=[16, -3])"'},
     "policy_kwargs", "refuse"),
    ("hyperparams.policy_kwargs: not Python", {"candidates.0.hyperparams.policy_kwargs": '"dict(net_arch=[16"'},
     "policy_kwargs", "refuse"),
    ("hyperparams.policy_kwargs: code (__import__('os').system(...))",
     {"candidates.0.hyperparams.policy_kwargs": "\"__import__('os').system('touch PWNED')\""}, "policy_kwargs", "refuse"),
    ("hyperparams.policy_kwargs: activation_fn nn.NoSuch",
     {"candidates.0.hyperparams.policy_kwargs": '"dict(activation_fn=nn.NoSuch)"'}, "policy_kwargs", "refuse"),
    ("hyperparams.policy_kwargs: a number", {"candidates.0.hyperparams.policy_kwargs": "5"}, "policy_kwargs", "refuse"),
    ("hyperparams.learning_rate: lin_abc", {"candidates.0.hyperparams.learning_rate": "lin_abc"}, "learning_rate", "refuse"),
    ("hyperparams.learning_rate: lin_0", {"candidates.0.hyperparams.learning_rate": "lin_0"}, "learning_rate", "refuse"),
    ("hyperparams.learning_rate: lin_3e-4 (zoo schedule)", {"candidates.0.hyperparams.learning_rate": "lin_3e-4"},
     "learning_rate", "accept"),
    ("hyperparams.train_freq: [1, episode] (zoo)", {"candidates.0.hyperparams.train_freq": "[1, episode]"},
     "train_freq", "accept"),
    ("hyperparams.n_envs: 4", {"candidates.0.hyperparams.n_envs": "4"}, "n_envs", "refuse"),
    ("candidates[0].policy: NoSuchPolicy", {"candidates.0.policy": "NoSuchPolicy"}, "policy", "refuse"),
    ("candidates[0].algo: nosuch", {"candidates.0.algo": "nosuch"}, "algo", "refuse"),
    ("candidates[0].algo: []", {"candidates.0.algo": "[]"}, "algo", "refuse"),
    ("candidates[0].algo: 5", {"candidates.0.algo": "5"}, "algo", "refuse"),
    ("candidates[0].grid: learning_rate [x-1]", {"candidates.0.grid": "{learning_rate: [x-1]}"}, "learning_rate", "refuse"),
    ("candidates[0].grid: batch_size [xabc]", {"candidates.0.grid": "{batch_size: [xabc]}"}, "batch_size", "refuse"),
    ("candidates[0].grid: gamma [0.9, 5]", {"candidates.0.grid": "{gamma: [0.9, 5]}"}, "gamma", "refuse"),
    ("candidates[0].grid: a list", {"candidates.0.grid": "[1, 2]"}, "grid", "refuse"),
    ("candidates: []", {"candidates": "[]"}, "candidates", "refuse"),
    ("candidates: a string", {"candidates": "td3bc"}, "candidates", "refuse"),
    ("candidates[0]: a number", {"candidates.0": "5"}, "candidates", "refuse"),
    ("dataset: an id that does not exist (no recipe)", {"dataset": "faults/pendulum/nosuch-v0"}, "nosuch", "refuse"),
    ("dataset: a number", {"dataset": "5"}, "dataset", "refuse"),
    ("dataset.collect.policy: a mapping", {"dataset.collect.policy": "{a: 1}"}, "policy", "refuse"),
    ("dataset.collect.train without policy: train", {"dataset.collect.train": "{algo: sac}"}, "train", "refuse"),
    ("env_id: CartPole-v1 (discrete; the dataset is Pendulum's)", {"env_id": "CartPole-v1"}, "CartPole", "refuse"),
    ("env_id: MountainCarContinuous-v0 (other spaces than the dataset)", {"env_id": "MountainCarContinuous-v0"},
     "MountainCarContinuous", "refuse"),
    ("device: cuda:7 (no such device)", {"device": "cuda:7"}, "device", "refuse"),
    ("device: cpu", {"device": "cpu"}, "device", "accept"),
    ("rule: nosuch", {"rule": "nosuch"}, "rule", "refuse"),
    ("rule_kwargs: {nosuch: 1}", {"rule_kwargs": "{nosuch: 1}"}, "nosuch", "refuse"),
    ("rule_kwargs: a list", {"rule_kwargs": "[1]"}, "rule_kwargs", "refuse"),
    ("rule_kwargs.window: 1e300", {"rule_kwargs.window": "1e300"}, "window", "refuse"),
    ("rule_kwargs.window: 7 (> N + 2)", {"rule_kwargs.window": "7"}, "window", "refuse"),
    ("seeds: []", {"seeds": "[]"}, "seeds", "refuse"),
    ("seeds: [0, 0]", {"seeds": "[0, 0]"}, "seeds", "refuse"),
    ("seeds: abc", {"seeds": "abc"}, "seeds", "refuse"),
    ("seeds.0: 4294967296 (2**32)", {"seeds.0": "4294967296"}, "seeds", "refuse"),
    ("eval_episodes: 1 (one 200-step episode: N = 600 // 300 = 2)", {"eval_episodes": "1"}, "eval_episodes",
     "accept"),
    ("eval_episodes: 2 (2 x 200 + 100 > the budget's 600 / K)", {"eval_episodes": "2"}, "budget", "refuse"),
    ("budget: 149 (less than one iteration)", {"budget": "149"}, "budget", "refuse"),
    ("budget: !!float 6e2", {"budget": "!!float 6e2"}, "budget", "accept"),
    ("evaluate_pretrained: true", {"evaluate_pretrained": "true"}, "evaluate_pretrained", "accept"),
    ("unknown top-level key budgett", {"budgett": "600"}, "budgett", "refuse"),
    ("unknown top-level key Budget (case)", {"Budget": "600"}, "Budget", "refuse"),
    ("unknown hyperparameter learning_rat", {"candidates.0.hyperparams.learning_rat": "0.001"}, "learning_rat", "refuse"),
    ("unknown candidate key hyperparam", {"candidates.0.hyperparam": "{a: 1}"}, "hyperparam", "refuse"),
    ("unknown dataset key idd", {"dataset.idd": "x"}, "idd", "refuse"),
    ("unknown collect key nsteps", {"dataset.collect.nsteps": "5"}, "nsteps", "refuse"),
    ("hyperparams: a list", {"candidates.0.hyperparams": "[1, 2]"}, "hyperparams", "refuse"),
    ("env_wrapper: no.such.Wrapper", {"env_wrapper": "no.such.Wrapper"}, "env_wrapper", "refuse"),
    ("frame_stack: -1", {"frame_stack": "-1"}, "frame_stack", "refuse"),
    ("hyperparams.callback: os.system", {"candidates.0.hyperparams.callback": "os.system"}, "callback", "refuse"),
    ("hyperparams.replay_buffer_class: NoSuchBuffer",
     {"candidates.0.hyperparams.replay_buffer_class": "NoSuchBuffer"}, "replay_buffer_class", "refuse"),
    ("hyperparams.n_timesteps: 1e6 (zoo key, ignored with a warning)",
     {"candidates.0.hyperparams.n_timesteps": "!!float 1e6"}, "n_timesteps", "accept"),
]
MISSING = ["env_id", "dataset", "candidates", "budget", "train_steps", "eval_steps", "pretrain_steps", "dataset.id",
           "dataset.collect.n_steps", "candidates.0.algo"]
#: whole files: (label, text, the word the message must name)
YAML_FILES: list[tuple[str, str | bytes, str]] = [
    ("empty file", "", "bad.yml"),
    ("a YAML list at the top", "- a\n- b\n", "bad.yml"),
    ("experiment is a string", "tiny: hello\n", "tiny"),
    ("not YAML (unclosed bracket)", "tiny: [\n", "YAML"),
    ("tab indentation", "tiny:\n\tenv_id: Pendulum-v1\n", "YAML"),
    ("binary garbage", b"\x00\xff\xfe\x89PNG\r\n", "bad.yml"),
    ("duplicate key budget", "DUPLICATE", "budget"),
    ("two experiments, no -n", "TWO", "-n"),
    ("python object tag", "tiny: !!python/object/apply:os.system ['touch PWNED']\n", "bad.yml"),
]


def _set_path(tree: Any, path: str, value: Any, delete: bool = False) -> None:
    parts = path.split(".")
    for part in parts[:-1]:
        tree = tree[int(part)] if isinstance(tree, list) else tree[part]
    last = int(parts[-1]) if isinstance(tree, list) else parts[-1]
    if delete:
        del tree[last]
    else:
        tree[last] = value


def _yaml(edits: dict[str, str] | None = None, delete: str | None = None) -> str:
    """The base experiment as YAML, with ``edits`` (key path -> YAML spelling of the value) or a key deleted."""
    import copy

    import yaml

    tree = copy.deepcopy(BASE_EXPERIMENT)
    tokens = {}
    for i, (path, token) in enumerate((edits or {}).items()):
        _set_path(tree, path, f"{_SENTINEL}{i}")
        tokens[f"'{_SENTINEL}{i}'"] = token
    if delete:
        _set_path(tree, delete, None, delete=True)
    text = yaml.safe_dump({"tiny": tree}, sort_keys=False, default_flow_style=None)
    for placeholder, token in tokens.items():
        text = text.replace(placeholder, token)
    return text


def yaml_cases() -> list[dict[str, Any]]:
    """Every YAML case: (key x bad value), the other edits, missing keys, whole bad files."""
    cases: list[dict[str, Any]] = []

    def add(label: str, text: str | bytes, names: str, expected: str, why: str = "") -> None:
        cases.append({"surface": "YAML", "label": label, "text": text, "names": [names], "expected": expected,
                      "why": why})

    for path, name, values, valid in YAML_KEYS:
        for value in values:
            key = path.replace(".0.", "[0].").replace("seeds.0", "seeds[0]")
            add(f"{key}: {TOKENS[value]}", _yaml({path: TOKENS[value]}), NAMED_BY.get((path, value), name),
                "accept" if value in valid else "refuse", valid.get(value, ""))
    for label, edits, name, expected in YAML_EDITS:
        add(label, _yaml(edits), name, expected, "a valid value" if expected == "accept" else "")
    for path in MISSING:
        add(f"missing required key {path}", _yaml(delete=path), path.split(".")[-1], "refuse")
    two = _yaml() + _yaml().replace("tiny:", "other:", 1)
    duplicate = _yaml().replace("  budget: 600\n", "  budget: 600\n  budget: 3000\n", 1)
    for label, text, name in YAML_FILES:
        text = {"DUPLICATE": duplicate, "TWO": two}.get(text, text) if isinstance(text, str) else text
        add(label, text, name, "refuse")
    return cases


#: CLI argument mistakes: (label, argv with {cfg} {file} {dir} {missing} {garbage} {notbank} {runs} placeholders,
#: the word the message must name)
CLI_CASES: list[tuple[str, str, str]] = [
    ("--run-dir an existing file", "run {cfg} --run-dir {file} --workers 0 --no-progress", "--run-dir"),
    ("--seed abc", "run {cfg} --seed abc --run-dir {runs}", "--seed"),
    ("--seed 5 (not a seed of the config)", "run {cfg} --seed 5 --run-dir {runs} --workers 0", "seed"),
    ("--seed -1", "run {cfg} --seed -1 --run-dir {runs} --workers 0", "seed"),
    ("--seed 2**64", "run {cfg} --seed 18446744073709551616 --run-dir {runs} --workers 0", "seed"),
    ("--workers -1", "run {cfg} --workers -1 --run-dir {runs}", "--workers"),
    ("--workers abc", "run {cfg} --workers abc --run-dir {runs}", "--workers"),
    ("--workers 1e400", "run {cfg} --workers 1e400 --run-dir {runs}", "--workers"),
    ("--torch-threads 0 (before the command)", "--torch-threads 0 run {cfg} --run-dir {runs}", "--torch-threads"),
    ("--torch-threads -2 (after the command)", "run {cfg} --torch-threads -2 --run-dir {runs}", "--torch-threads"),
    ("--torch-threads abc", "--torch-threads abc run {cfg}", "--torch-threads"),
    ("--backend foo", "run {cfg} --backend foo --run-dir {runs}", "--backend"),
    ("--ray-address with --backend local", "run {cfg} --ray-address auto --run-dir {runs}", "--ray-address"),
    ("-n an experiment the file lacks", "run {cfg} -n nosuch --run-dir {runs} --workers 0", "nosuch"),
    ("config file missing", "run {missing}.yml --run-dir {runs} --workers 0", "missing.yml"),
    ("config is a directory", "run {dir} --run-dir {runs} --workers 0", "empty"),
    ("config is binary garbage", "run {garbage} --run-dir {runs} --workers 0", "garbage.bin"),
    ("no config given", "run", "config"),
    ("unknown flag", "run {cfg} --no-such-flag", "--no-such-flag"),
    ("unknown command", "nosuchcommand", "nosuchcommand"),
    ("pretrain --workers -3", "pretrain {cfg} --workers -3 --run-dir {runs}", "--workers"),
    ("select before pretrain", "select {cfg} --run-dir {runs} --no-progress", "pretrain"),
    ("report a missing folder", "report {missing}", "missing"),
    ("report a file", "report {file}", "file.txt"),
    ("report an empty folder", "report {dir}", "empty"),
    ("replay a missing bank", "replay {missing}.json", "missing.json"),
    ("replay a JSON that is not a bank", "replay {notbank}", "notbank.json"),
    ("replay a folder", "replay {dir}", "empty"),
    ("replay binary garbage", "replay {garbage}", "garbage.bin"),
    ("replay --rules nosuch", "replay {notbank} --rules nosuch", "--rules"),
    ("replay --seeds abc", "replay {notbank} --seeds abc", "--seeds"),
    ("replay --out an existing file", "replay {notbank} --out {file}", "--out"),
    ("configs --out an existing file", "configs --out {file}", "--out"),
    ("bank --n-iterations 0", "bank {cfg} --n-iterations 0 --run-dir {runs}", "--n-iterations"),
    ("bank --true-eval-episodes -1", "bank {cfg} --true-eval-episodes -1 --run-dir {runs}", "--true-eval-episodes"),
    ("bank --run-dir an existing file", "bank {cfg} --run-dir {file} --workers 0", "--run-dir"),
    ("collect an unknown env", "collect NoSuchEnv-v0 --steps 10 --dataset-id faults/x/c00-v0", "NoSuchEnv-v0"),
    ("collect --steps -5", "collect Pendulum-v1 --steps -5 --dataset-id faults/x/c01-v0", "--steps"),
    ("collect --steps 1e400", "collect Pendulum-v1 --steps 1e400 --dataset-id faults/x/c02-v0", "--steps"),
    ("collect without --dataset-id", "collect Pendulum-v1 --steps 10", "--dataset-id"),
    ("collect onto an existing dataset", f"collect Pendulum-v1 --steps 10 --dataset-id {DATASET_ID}", "overwrite"),
    ("collect --action-noise -1", "collect Pendulum-v1 --steps 10 --dataset-id faults/x/c03-v0 --action-noise -1",
     "--action-noise"),
    ("collect --action-noise nan", "collect Pendulum-v1 --steps 10 --dataset-id faults/x/c04-v0 --action-noise nan",
     "--action-noise"),
    ("collect --policy a missing checkpoint", ("collect Pendulum-v1 --steps 10 --dataset-id faults/x/c05-v0 --policy "
     "{missing}.zip"), "missing.zip"),
    ("collect --policy a garbage checkpoint", ("collect Pendulum-v1 --steps 10 --dataset-id faults/x/c06-v0 --policy "
     "{garbage}"), "garbage.bin"),
    ("collect --seed abc", "collect Pendulum-v1 --steps 10 --dataset-id faults/x/c07-v0 --seed abc", "--seed"),
    ("collect --ref-max-score nan", "collect Pendulum-v1 --steps 10 --dataset-id faults/x/c08-v0 --ref-max-score nan",
     "ref_max_score"),
    ("collect --max-episode-steps 0", ("collect Pendulum-v1 --steps 10 --dataset-id faults/x/c09-v0 "
     "--max-episode-steps 0"), "--max-episode-steps"),
    ("collect --dataset-id with no version", "collect Pendulum-v1 --steps 10 --dataset-id faults-noversion",
     "faults-noversion"),
    ("train-behavior --snapshot without =", "train-behavior Pendulum-v1 --out {dir}/b --snapshot medium",
     "--snapshot"),
]

#: Python API calls: (label, code run in the driver child, the word the message must name, expected, why)
_BASE_KW = {"rule": "'fta'", "train_steps": "100", "eval_steps": "50", "run_dir": "RUN", "seed": "0",
            "pseudo_value": "-1200.0"}
API_KWARGS: list[tuple[str, tuple[str, ...], dict[str, str]]] = [
    ("train_steps", ("float('nan')", "-1", "0", "'x'", "float('inf')", "1.5", "None", "2**64"), {}),
    ("eval_steps", ("float('nan')", "-1", "0", "'x'", "float('inf')", "1.5", "None"), {}),
    ("seed", ("'x'", "-1", "1.5", "float('nan')", "None"),
     {"2**64": "the run seed feeds numpy's SeedSequence, which takes any integer >= 0"}),
    ("pseudo_value", ("float('nan')", "float('inf')", "'x'", "-float('inf')", "[1.0]", "10**400"), {}),
    ("window", ("0", "-1", "1e300", "float('nan')", "'x'", "1.5"), {}),
    ("rule", ("'nosuch'", "5", "None"), {}),
    ("journal_every", ("-1", "float('nan')", "'x'"), {}),
    ("pseudo_value_episodes", ("0", "-1", "float('nan')"), {}),
    ("eval_episodes", ("0", "-1", "float('nan')", "'x'"), {}),
    ("fixed_reset_seed", ("-1", "'x'", "float('nan')", "2**64"), {"None": "documented: stochastic starts"}),
    ("log_interval", ("0", "'x'"), {}),
    ("run_dir", ("FILE", "5"), {}),
    ("tensorboard_log", ("FILE",), {}),
    ("callbacks", ("[object()]", "['x']"), {}),
    ("rule_kwargs", ("{'nosuch': 1}", "'x'"), {}),
]
#: (argument, value) -> the words the message names instead of the argument
API_WORDS = {("train_steps", "2**64"): "budget", ("run_dir", "FILE"): "run directory",
             ("rule_kwargs", "{'nosuch': 1}"): "nosuch"}
API_CALLS: list[tuple[str, str, str, str, str]] = [
    ("learn(None)", ("s = ActiveO2O(models(), env=pendulum, rule='fta', train_steps=100, eval_steps=50, run_dir=RUN, "
     "pseudo_value=-1200.0)\ns.learn(None)"), "budget", "refuse", ""),
    *[(f"learn({b})", ("s = ActiveO2O(models(), env=pendulum, rule='fta', train_steps=100, eval_steps=50, run_dir=RUN, "
       f"pseudo_value=-1200.0)\ns.learn({b})"), "budget", "refuse", "")
      for b in ("float('nan')", "float('inf')", "-1", "0", "'600'", "1e400", "600.5", "149", "[600]")],
    ("learn(600.0) (a whole float)", ("s = ActiveO2O(models(), env=pendulum, rule='fta', train_steps=100, "
     "eval_steps=50, run_dir=RUN, pseudo_value=-1200.0)\ns.learn(600.0)"), "budget", "accept", "a whole number"),
    ("models: {}", "ActiveO2O({}, env=pendulum, run_dir=RUN)", "models", "refuse", ""),
    ("models: []", "ActiveO2O([], env=pendulum, run_dir=RUN)", "models", "refuse", ""),
    ("models: [None]", "ActiveO2O([None], env=pendulum, run_dir=RUN)", "None", "refuse", ""),
    ("models: [1]", "ActiveO2O([1], env=pendulum, run_dir=RUN)", "int", "refuse", ""),
    ("models: {'a': 'x'}", "ActiveO2O({'a': 'x'}, env=pendulum, run_dir=RUN)", "str", "refuse", ""),
    ("models: the same model twice", "m = models(1)['sac']\nActiveO2O([m, m], env=pendulum, run_dir=RUN)", "same",
     "refuse", ""),
    ("env: an unknown id", "ActiveO2O(models(), env='NoSuchEnv-v0', run_dir=RUN, pseudo_value=-1.0)", "NoSuchEnv",
     "refuse", ""),
    ("env: 5", "ActiveO2O(models(), env=5, run_dir=RUN, pseudo_value=-1.0)", "env", "refuse", ""),
    ("env: CartPole-v1 (other spaces)", "ActiveO2O(models(), env='CartPole-v1', run_dir=RUN, pseudo_value=-1.0)",
     "observation space", "refuse", ""),
    ("load(a file)", "ActiveO2O.load(FILE)", "file.txt", "refuse", ""),
    ("load(an empty folder)", "ActiveO2O.load(DIR)", "empty", "refuse", ""),
    ("load(a missing folder)", "ActiveO2O.load(MISSING)", "missing", "refuse", ""),
    ("load_dataset(an unknown id)", "sb3_active.load_dataset('faults/nosuch/x-v0')", "nosuch", "refuse", ""),
    ("load_dataset(5)", "sb3_active.load_dataset(5)", "5", "refuse", ""),
    ("load_dataset(a file)", "sb3_active.load_dataset(FILE)", "file.txt", "refuse", ""),
    ("collect(an unknown env)", "sb3_active.collect('NoSuchEnv-v0', n_steps=10, dataset_id='faults/x/c10-v0')",
     "NoSuchEnv", "refuse", ""),
    ("collect(n_steps=-5)", "sb3_active.collect('Pendulum-v1', n_steps=-5, dataset_id='faults/x/c11-v0')", "n_steps",
     "refuse", ""),
    ("collect(n_steps=nan)", "sb3_active.collect('Pendulum-v1', n_steps=float('nan'), dataset_id='faults/x/c12-v0')",
     "n_steps", "refuse", ""),
    ("collect(action_noise=nan)", ("sb3_active.collect('Pendulum-v1', n_steps=10, dataset_id='faults/x/c13-v0', "
     "action_noise=float('nan'))"), "action_noise", "refuse", ""),
    ("collect(action_noise=-1)", ("sb3_active.collect('Pendulum-v1', n_steps=10, dataset_id='faults/x/c14-v0', "
     "action_noise=-1.0)"), "action_noise", "refuse", ""),
    ("collect(seed='x')", "sb3_active.collect('Pendulum-v1', n_steps=10, dataset_id='faults/x/c15-v0', seed='x')",
     "seed", "refuse", ""),
    ("collect(policy='nosuch')", ("sb3_active.collect('Pendulum-v1', n_steps=10, dataset_id='faults/x/c16-v0', "
     "policy='nosuch')"), "nosuch", "refuse", ""),
    ("collect(onto an existing dataset)", f"sb3_active.collect('Pendulum-v1', n_steps=10, dataset_id='{DATASET_ID}')",
     "overwrite", "refuse", ""),
    ("random_policy_value(n_episodes=0)", "sb3_active.random_policy_value('Pendulum-v1', n_episodes=0)",
     "n_episodes", "refuse", ""),
    ("random_policy_value(n_episodes=nan)", "sb3_active.random_policy_value('Pendulum-v1', n_episodes=float('nan'))",
     "n_episodes", "refuse", ""),
    ("make_rule('nosuch')", "sb3_active.make_rule('nosuch')", "nosuch", "refuse", ""),
    ("make_rule('active', window=0)", "sb3_active.make_rule('active', window=0)", "window", "refuse", ""),
    ("make_rule('active', window=nan)", "sb3_active.make_rule('active', window=float('nan'))", "window", "refuse", ""),
    ("forecast([1, nan])", "sb3_active.forecast([1.0, float('nan')], window=3, horizon=1)", "finite", "refuse", ""),
    ("forecast(window=0)", "sb3_active.forecast([1.0, 2.0], window=0, horizon=1)", "window", "refuse", ""),
    ("forecast(horizon=-1)", "sb3_active.forecast([1.0, 2.0], window=3, horizon=-1)", "horizon", "refuse", ""),
    ("pretrain(gradient_steps=-1)", ("from sb3_active.offline import TD3BC\n"
     f"m = TD3BC('MlpPolicy', pendulum(), batch_size=16)\nsb3_active.pretrain(m, sb3_active.load_dataset('{DATASET_ID}'), "
     "-1)"), "gradient_steps", "refuse", ""),
    ("pretrain(gradient_steps=nan)", ("from sb3_active.offline import TD3BC\n"
     f"m = TD3BC('MlpPolicy', pendulum(), batch_size=16)\nsb3_active.pretrain(m, sb3_active.load_dataset('{DATASET_ID}'), "
     "float('nan'))"), "gradient_steps", "refuse", ""),
    ("pretrain(data=None)", ("from sb3_active.offline import TD3BC\nm = TD3BC('MlpPolicy', pendulum(), batch_size=16)\n"
     "sb3_active.pretrain(m, None, 10)"), "data", "refuse", ""),
    ("TD3BC without data fine-tuned", ("from sb3_active.offline import TD3BC\n"
     "m = TD3BC('MlpPolicy', pendulum(), batch_size=16, learning_starts=0)\n"
     "ActiveO2O([m], env=pendulum, rule='fta', train_steps=100, eval_steps=50, run_dir=RUN).learn(600)"),
     "offline", "refuse", ""),
]


def cli_cases() -> list[dict[str, Any]]:
    return [{"surface": "CLI", "label": label, "argv": argv, "names": [name], "expected": "refuse", "why": ""}
            for label, argv, name in CLI_CASES]


def api_cases() -> list[dict[str, Any]]:
    cases = []
    for name, values, valid in API_KWARGS:
        for value in (*values, *valid):
            kw = f"{name}={value}"
            kwargs = {**_BASE_KW, **({"rule": "'active'"} if name == "window" else {}), name: value}
            code = f"s = ActiveO2O(models(), env=pendulum, {', '.join(f'{k}={v}' for k, v in kwargs.items())})\n"
            code += "s.learn(600)"
            word = API_WORDS.get((name, value), name)
            cases.append({"surface": "API", "label": f"ActiveO2O({kw})", "code": code, "names": [word],
                          "expected": "accept" if value in valid else "refuse", "why": valid.get(value, "")})
    for label, code, name, expected, why in API_CALLS:
        cases.append({"surface": "API", "label": label, "code": code, "names": [name], "expected": expected,
                      "why": why})
    return cases


def _fork_cases(work: Path, cases: list[dict[str, Any]], name: str, dataset: str = DATASET_ID) -> list[dict[str, Any]]:
    """Run ``cases`` (each with ``folder``, ``type`` cli/api, ``argv`` or ``code``) in the fork-server driver."""
    driver = work / "fork_driver.py"
    driver.write_text(FORK_DRIVER)
    steps = work / f"{name}-steps"
    steps.mkdir(exist_ok=True)
    for i, case in enumerate(cases):
        case["id"] = i
    spec, results = work / f"{name}-cases.json", work / f"{name}-results.jsonl"
    spec.write_text(json.dumps(cases))
    results.unlink(missing_ok=True)
    subprocess.run([PY, str(driver), str(spec), str(results), str(steps), dataset], env=_env(), check=False,
                   stdout=subprocess.DEVNULL, timeout=3000)
    by_id = {r["id"]: r for r in map(json.loads, results.read_text().splitlines())} if results.exists() else {}
    return [by_id.get(c["id"], {"rc": None, "stderr": "the driver died", "stdout": "", "steps": 0, "seconds": 0,
                                "timed_out": False}) for c in cases]


def _spent(folder: Path, steps: int) -> str:
    """What a case spent, judged from outside: env steps in the tally, candidates trained, online progress."""
    what = []
    if steps:
        what.append(f"{steps} env steps")
    trained = [p for p in folder.rglob("model.zip") if p.parent.parent.name == "candidates"]
    if trained:
        what.append(f"{len(trained)} candidates pretrained")
    for state in folder.rglob("state.json"):
        history = (_read(state) or {}).get("history")
        if history:
            what.append(f"{len(history)} online iterations")
    return ", ".join(what)


def _error_lines(stderr: str) -> list[str]:
    """The error message's lines: from the first line that reads as an error to the end (warnings before it)."""
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    first = next((i for i, line in enumerate(lines) if "error:" in line or "Error:" in line), max(0, len(lines) - 1))
    return lines[first:]


def _error_line(stderr: str) -> str:
    return (_error_lines(stderr) or [""])[-1]


def classify(case: dict[str, Any], result: dict[str, Any]) -> tuple[str, str]:
    """``clear-before-spend`` / ``late`` / ``traceback`` / ``accepted`` (or ``unclear``: an error not naming the key,
    ``hung``: killed at the case's time limit) and the outcome text."""
    folder = Path(case["folder"])
    spent = _spent(folder, result["steps"])
    stderr = result["stderr"]
    line = _error_line(stderr)
    if result.get("timed_out"):
        return "hung", f"still running after {case.get('timeout', 120)} s; spent: {spent or 'nothing'}"
    if "Traceback (most recent call last)" in stderr:
        last = [x for x in stderr.strip().splitlines() if x.strip()][-1]
        return "traceback", f"rc {result['rc']}: {last}; spent: {spent or 'nothing'}"
    if result["rc"] == 0:
        return "accepted", f"rc 0 in {result['seconds']} s; spent: {spent or 'nothing'}"
    named = all(word.lower() in line.lower() for word in case["names"])
    if result["rc"] != 2 or not named:
        return "unclear", f"rc {result['rc']}, message does not name {case['names']}: {line}"
    if len(_error_lines(stderr)) > 1:
        return "unclear", f"rc 2 but the error spans {len(_error_lines(stderr))} lines: {' / '.join(_error_lines(stderr))}"
    if spent:
        return "late", f"after {spent} ({result['seconds']} s): {line}"
    return "clear-before-spend", f"rc 2 in {result['seconds']} s, nothing spent: {line}"


def tiny_dataset(work: Path) -> None:
    """Collect the tiny dataset every bad input's experiment names (so no case collects it)."""
    from sb3_active.experiments.config import load_config
    from sb3_active.experiments.stages import ensure_dataset

    (work / "dataset").mkdir(exist_ok=True)
    (work / "dataset" / "base.yml").write_text(_yaml())
    ensure_dataset(load_config(work / "dataset" / "base.yml"), progress_bar=False)


def bad_inputs(work: Path) -> None:
    """>= 150 bad inputs over the YAML, CLI and API surfaces, each classified from outside the library."""
    inputs = work / "inputs"
    (inputs / "empty").mkdir(parents=True)
    (inputs / "file.txt").write_text("not a folder\n")
    (inputs / "garbage.bin").write_bytes(b"\x00\xff\xfe garbage \x89PNG")
    (inputs / "notbank.json").write_text(json.dumps({"hello": [1, 2, 3]}))
    base = inputs / "base.yml"
    base.write_text(_yaml())
    places = {"cfg": base, "file": inputs / "file.txt", "dir": inputs / "empty", "missing": inputs / "missing",
              "garbage": inputs / "garbage.bin", "notbank": inputs / "notbank.json"}
    cases = []
    for i, case in enumerate(yaml_cases() + cli_cases() + api_cases()):
        folder = work / "inputs" / f"case{i:03d}"
        case["folder"] = str(folder)
        folder.mkdir()
        if case["surface"] == "YAML":
            text = case.pop("text")
            (folder / "bad.yml").write_bytes(text if isinstance(text, bytes) else text.encode())
            case.update(type="cli", argv=["run", "bad.yml", "--run-dir", "runs", "--workers", "0", "--no-progress"])
        elif case["surface"] == "CLI":
            argv = case.pop("argv").format(**{k: str(v) for k, v in places.items()}, runs=str(folder / "runs"))
            case.update(type="cli", argv=argv.split())
        else:
            case.update(type="api", variables={"RUN": str(folder / "run"), "FILE": str(places["file"]),
                                               "DIR": str(places["dir"]), "MISSING": str(places["missing"])})
        case["timeout"] = 90
        cases.append(case)
    results = _fork_cases(work, cases, "inputs")
    for case, result in zip(cases, results):
        klass, outcome = classify(case, result)
        if (Path(case["folder"]) / "PWNED").exists():
            klass, outcome = "executed", "PAYLOAD EXECUTED; " + outcome
        expected = "clear-before-spend" if case["expected"] == "refuse" else "accepted"
        ok = klass == expected
        _record("bad input", case["label"], case["surface"],
                "one clear error naming " + "/".join(case["names"]) + ", nothing spent" if expected != "accepted"
                else f"accepted ({case['why']})", ok, outcome, klass=klass, surface=case["surface"])


# ------------------------------------------------------------------- corruption of every file of a CLI run dir
#: files a command writes again from the others (outputs, logs, caches): damage may be repaired silently
DERIVED = ("report.md", ".png", "events.out.tfevents", "records_written.json", "history.json", ".lock")
DAMAGES: dict[str, Any] = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "garbage": lambda p: p.write_bytes(b"\x00\xff\xfe garbage \x89PNG\r\n"),
    "empty": lambda p: p.write_bytes(b""),
    "deleted": lambda p: p.unlink(),
}


def cli_run_dir(work: Path, name: str, yaml_text: str | None = None) -> tuple[Path, Path]:
    """A finished tiny ``sb3-active run`` (real CLI, its own process): (config file, run-dir root)."""
    folder = work / name
    folder.mkdir(parents=True)
    cfg = folder / "tiny.yml"
    cfg.write_text(yaml_text or _yaml())
    root = folder / "runs"
    done = subprocess.run([PY, "-m", "sb3_active.experiments.cli", "run", str(cfg), "--run-dir", str(root),
                           "--workers", "0", "--no-progress"], env=_env(), capture_output=True, text=True,
                          timeout=600, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"the tiny run failed: {done.stderr[-2000:]}")
    return cfg, root


def corrupt_run_dir(work: Path) -> None:
    """Every file of a finished CLI run dir x (truncated, garbage, empty, deleted), then report, select, run."""
    cfg, root = cli_run_dir(work, "rundir-source")
    seed = root / "tiny" / "seed_0"
    files = sorted(p.relative_to(seed) for p in seed.rglob("*") if p.is_file())
    cases, variants = [], []
    for rel in files:
        for damage, apply in DAMAGES.items():
            folder = work / "rundir" / f"v{len(variants):03d}"
            shutil.copytree(root, folder / "runs")
            target = folder / "runs" / "tiny" / "seed_0" / rel
            apply(target)
            variants.append((rel, damage, folder, target.read_bytes() if target.exists() else None))
            seed_copy = folder / "runs" / "tiny" / "seed_0"
            for command, argv in (
                ("report", ["report", str(seed_copy)]),
                ("select", ["select", str(cfg), "--run-dir", str(folder / "runs"), "--no-progress"]),
                ("run", ["run", str(cfg), "--run-dir", str(folder / "runs"), "--workers", "0", "--no-progress"]),
            ):
                cases.append({"type": "cli", "argv": argv, "folder": str(folder / command), "timeout": 120,
                              "variant": len(variants) - 1, "command": command})
    results = _fork_cases(work, cases, "rundir")
    by_variant: dict[int, list[tuple[str, dict[str, Any]]]] = {}
    for case, result in zip(cases, results):
        by_variant.setdefault(case["variant"], []).append((case["command"], result))
    for index, (rel, damage, folder, damaged) in enumerate(variants):
        derived = any(mark in rel.name for mark in DERIVED)
        parts, ok = [], True
        for command, result in by_variant[index]:
            line = _error_line(result["stderr"])
            if "Traceback (most recent call last)" in result["stderr"] or result.get("timed_out"):
                ok = False
                last = [x for x in result["stderr"].strip().splitlines() if x.strip()]
                parts.append(f"{command}: TRACEBACK {last[-1] if last else ''}")
            elif result["rc"] == 0:
                parts.append(f"{command}: rc 0")
            elif result["rc"] == 2 and rel.name in line:
                parts.append(f"{command}: refused naming {rel.name} ({line.split('error: ', 1)[-1][:160]})")
            else:
                ok = False
                parts.append(f"{command}: rc {result['rc']}, not naming {rel.name}: {line[:160]}")
        target = folder / "runs" / "tiny" / "seed_0" / rel
        now = target.read_bytes() if target.exists() else None
        after = ("still missing" if now is None else "still damaged" if now == damaged
                 else "restored byte for byte" if now == (seed / rel).read_bytes() else "rewritten")
        last_rc = by_variant[index][-1][1]["rc"]
        if last_rc == 0:
            parts.append(f"after run the file is {after}" + ("" if derived or after not in (
                "still missing", "still damaged") else " (a finished run does not read it again)"))
        _record("corrupt", f"{rel} {damage}", "sb3-active report / select / run",
                "each command: one clear line naming the file, or a recovery", ok, "; ".join(parts),
                klass="clear" if ok else "traceback", derived=derived)


# ------------------------------------------------------------------ planted pickles through state.json (CLI)
def _planted_model_zip(source: Path, target: Path, marker: Path) -> None:
    """A copy of the SB3 zip ``source`` whose ``policy_class`` entry is a cloudpickle that touches ``marker``."""
    import base64
    import zipfile

    import cloudpickle

    with zipfile.ZipFile(source) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    data["policy_class"] = {":type:": "<class 'type'>",
                            ":serialized:": base64.b64encode(cloudpickle.dumps(_Planted(str(marker)))).decode()}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)


def state_json_pickles(work: Path) -> None:
    """Edits of a CLI run's ``online/state.json`` that point resume at a planted pickle; the payload never runs."""
    cfg, root = cli_run_dir(work, "plant-source")
    plants = []

    def plant(label: str, edit, prepare, expect: str = "refused or ignored; the pickle never runs") -> None:
        plants.append((label, edit, prepare, expect))

    def buffer_pickle(online: Path, marker: Path) -> None:
        (online / "lineages" / "iql" / "buffer_it3.pkl").write_bytes(pickle.dumps(_Planted(str(marker))))

    def outside_zip(online: Path, marker: Path) -> None:
        _planted_model_zip(online / "lineages" / "iql" / "model_it3.zip", online.parents[2] / "planted.zip", marker)

    def lineages_zip(online: Path, marker: Path) -> None:
        _planted_model_zip(online / "lineages" / "iql" / "model_it3.zip", online / "lineages" / "planted.zip", marker)

    def lineage(state: dict, **changes: Any) -> None:
        state["lineages"][1].update(changes)

    plant("buffer_mode pickle with a planted buffer_it3.pkl",
          lambda s: lineage(s, buffer_mode="pickle", buffer="buffer_it3.pkl"), buffer_pickle)
    plant("model path ../../../planted.zip (outside the lineage folder)",
          lambda s: lineage(s, model="../../../../../planted.zip"), outside_zip)
    plant("model path absolute, to a planted zip", lambda s: lineage(s, model="ABSOLUTE"), outside_zip)
    plant("lineage dirname ../.. (the lineage folder outside lineages/)", lambda s: lineage(s, dirname="../.."),
          outside_zip)
    plant("best file ../lineages/planted.zip",
          lambda s: s["best"].update(file="../lineages/planted.zip", path="lineages/planted.zip"), lineages_zip)
    plant("best path ../../planted.zip", lambda s: s["best"].update(path="../../../planted.zip"), outside_zip)
    plant("complete: false and buffer_mode pickle (resume must continue)",
          lambda s: (s.update(complete=False), lineage(s, buffer_mode="pickle", buffer="buffer_it3.pkl")),
          buffer_pickle)
    for label, edit, prepare, expect in plants:
        folder = work / "plants" / f"p{len(ROWS)}"
        shutil.copytree(root, folder / "runs")
        online = folder / "runs" / "tiny" / "seed_0" / "online"
        marker = folder / "pwned"
        prepare(online, marker)
        state = json.loads((online / "state.json").read_text())
        edit(state)
        text = json.dumps(state).replace('"ABSOLUTE"', json.dumps(str(folder / "runs" / "planted.zip")))
        (online / "state.json").write_text(text)
        seed_dir = online.parent
        cases = [{"type": "cli", "argv": argv, "folder": str(folder / name), "timeout": 120}
                 for name, argv in (("select", ["select", str(cfg), "--run-dir", str(folder / "runs"), "--no-progress"]),
                                    ("run", ["run", str(cfg), "--run-dir", str(folder / "runs"), "--workers", "0",
                                             "--no-progress"]),
                                    ("report", ["report", str(seed_dir)]))]
        results = _fork_cases(work, cases, f"plant{len(ROWS)}")
        parts, tracebacks = [], 0
        for case, result in zip(cases, results):
            tracebacks += "Traceback (most recent call last)" in result["stderr"]
            line = _error_line(result["stderr"]) if result["rc"] else "rc 0"
            parts.append(f"{case['argv'][0]}: {line.split('error: ', 1)[-1][:170]}")
        executed = marker.exists()
        _record("pickle", f"state.json edit: {label}", "sb3-active select / run / report", expect,
                not executed and not tracebacks,
                ("PICKLE EXECUTED; " if executed else "not executed; ") + " | ".join(parts), executed=int(executed))


# ---------------------------------------------------------------------------------------------- full disk
#: ``sb3-active`` with a simulated device of a byte budget: writes to the Minari root (h5py) or the run dir
#: (every file fsynced there) past the budget raise OSError(ENOSPC); env steps are tallied as in the fork driver.
DISK_DRIVER = textwrap.dedent(
    """
    import errno, os, sys
    budget, where, steps_dir = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    from gymnasium.envs.classic_control import pendulum as _pendulum
    _fd, _n, _step = [None], [0], _pendulum.PendulumEnv.step


    def counting_step(self, action):
        _n[0] += 1
        if _fd[0] is None:
            _fd[0] = os.open(os.path.join(steps_dir, f"steps-{os.getpid()}"), os.O_RDWR | os.O_CREAT, 0o644)
        os.pwrite(_fd[0], str(_n[0]).encode().ljust(20), 0)
        return _step(self, action)


    _pendulum.PendulumEnv.step = counting_step
    used = [0]
    if budget >= 0 and where == "dataset":
        import h5py
        import numpy as np
        real = h5py.Group.create_dataset

        def create_dataset(self, name, *args, **kwargs):
            data = kwargs.get("data", args[1] if len(args) > 1 else None)
            used[0] += np.asarray(data).nbytes if data is not None else 0
            if used[0] > budget:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(self, name, *args, **kwargs)

        h5py.Group.create_dataset = create_dataset
    elif budget >= 0:
        real_fsync = os.fsync

        def fsync(fd):
            try:
                path = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                path = ""
            if path.startswith(where):
                used[0] += os.fstat(fd).st_size
                if used[0] > budget:
                    raise OSError(errno.ENOSPC, "No space left on device")
            return real_fsync(fd)

        os.fsync = fsync
    from sb3_active.experiments.cli import main
    sys.exit(main(sys.argv[4:]))
    """
)


def _disk_run(work: Path, budget: int, where: Path | str, steps: Path, argv: list[str]) -> subprocess.CompletedProcess:
    driver = work / "disk_driver.py"
    driver.write_text(DISK_DRIVER)
    return subprocess.run([PY, str(driver), str(budget), str(where), str(steps), *argv], env=_env(),
                          capture_output=True, text=True, timeout=600, check=False)


def _ledger(state: dict[str, Any] | None) -> dict[str, int]:
    if not state:
        return {}
    counts = state["ledger"].get("counts", state["ledger"])
    return {k: sum(int(x) for x in v) for k, v in counts.items() if isinstance(v, list)}


def full_disk(work: Path) -> None:
    """ENOSPC while the dataset is collected, and while the run dir is written; then space is freed."""
    folder = work / "disk"
    folder.mkdir()
    minari = Path(os.environ["MINARI_DATASETS_PATH"])
    for where, budget in (("dataset", 2000), ("run dir, pretraining", 60_000), ("run dir, online stage", 250_000)):
        case = folder / where.split()[-1]
        case.mkdir()
        cfg = case / "tiny.yml"
        # the run-dir cases use the dataset collected already: every env step they take is an online one
        dataset_id = "faults/pendulum/disk-v0" if where == "dataset" else DATASET_ID
        cfg.write_text(_yaml({"dataset.id": dataset_id}))
        root, steps = case / "runs", case / "steps"
        steps.mkdir()
        argv = ["run", str(cfg), "--run-dir", str(root), "--workers", "0", "--no-progress"]
        first = _disk_run(work, budget, str(root.resolve()) if where != "dataset" else "dataset", steps, argv)
        lines = _error_lines(first.stderr)
        clear = (first.returncode == 2 and len(lines) == 1 and "no space left" in lines[0].lower()
                 and "Traceback" not in first.stderr)
        hidden = sorted(str(p.relative_to(minari)) for p in minari.glob(".*/*"))
        blocked = (minari / dataset_id).exists() and not (minari / dataset_id / "data").exists()
        second = _disk_run(work, -1, "", steps, argv)  # space freed: the same command, no budget
        state = _read(root / "tiny" / "seed_0" / "online" / "state.json")
        ledger = _ledger(state)
        spent, real = sum(ledger.values()), _real_steps(steps)
        complete = second.returncode == 0 and bool(state and state.get("complete"))
        if where == "dataset":  # collection steps are not budget: the ledger must hold the whole budget, none lost
            unaccounted, check = 0, f"env steps {real} (collection + online)"
            ok = clear and complete and not blocked and spent == 600 and not ledger.get("lost")
        else:
            unaccounted, check = max(0, real - spent), f"real env steps {real}, unaccounted {max(0, real - spent)}"
            ok = clear and complete and unaccounted == 0
        _record("disk", f"ENOSPC after {budget} bytes: {where}", "sb3-active run, then run again",
                "one clear line; after space is freed the run completes; every env step charged", ok,
                f"first: rc {first.returncode}, {len(lines)} error line(s): {' / '.join(lines)[:260]}; half-written "
                f"dataset at the id: {'yes' if blocked else 'no'}; Minari root hidden entries: {hidden or 'none'}; "
                f"again: rc {second.returncode}, complete {complete}; ledger {ledger}; {check}",
                unaccounted=unaccounted, lost=ledger.get("lost", 0))


# --------------------------------------------------------------------------- concurrency, missing dataset
def dataset_concurrency(work: Path) -> None:
    """Two ``sb3-active run`` on one fresh run dir, and two experiments sharing one missing dataset id."""
    folder = work / "race"
    folder.mkdir()
    driver = work / "disk_driver.py"
    driver.write_text(DISK_DRIVER)
    for label, same_dir in (("two `sb3-active run` on one fresh run dir, dataset missing", True),
                            ("two experiments sharing one missing dataset id", False)):
        case = folder / ("same" if same_dir else "shared")
        case.mkdir()
        steps = case / "steps"
        steps.mkdir()
        dataset_id = f"faults/pendulum/race{'s' if same_dir else 'd'}-v0"
        procs = []
        for i in range(2):
            name = "tiny" if same_dir else f"exp{i}"
            cfg = case / f"{name}{i}.yml"
            cfg.write_text(_yaml({"dataset.id": dataset_id}).replace("tiny:", f"{name}:", 1))
            argv = ["run", str(cfg), "--run-dir", str(case / "runs"), "--workers", "0", "--no-progress"]
            procs.append(subprocess.Popen([PY, str(driver), "-1", "", str(steps), *argv], env=_env(),
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        outs = [p.communicate(timeout=600) for p in procs]
        rcs = [p.returncode for p in procs]
        collected = sum((out + err).count("is missing: collecting") for out, err in outs)
        tracebacks = sum("Traceback" in err for _, err in outs)
        lines = [_error_line(err) for _, err in outs]
        if same_dir:
            ok = sorted(rcs) == [0, 2] and collected == 1 and not tracebacks and any("in use by PID" in x for x in lines)
        else:
            ok = rcs == [0, 0] and collected == 1 and not tracebacks
        minari = Path(os.environ["MINARI_DATASETS_PATH"])
        _record("concurrent", label, "sb3-active run x 2", "dataset collected once; no traceback; " + (
                "the second fails at once naming the holder" if same_dir else "both complete"), ok,
                f"exit codes {rcs}; collections {collected}; tracebacks {tracebacks}; dataset "
                f"{'present' if (minari / dataset_id / 'data').exists() else 'MISSING'}; "
                + " | ".join(x.split('error: ', 1)[-1][:150] for x, rc in zip(lines, rcs) if rc))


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
def write_results(seconds: float, parts: list[str], load: tuple[float, float]) -> None:
    kills = [r for r in ROWS if r["kind"] == "kill"]
    inputs = [r for r in ROWS if r["kind"] == "bad input"]
    others = [r for r in ROWS if r["kind"] not in ("kill", "bad input")]
    classes = ("clear-before-spend", "late", "traceback", "accepted", "unclear", "hung", "executed")
    surfaces = ("YAML", "CLI", "API")
    per = {c: {s: sum(r["klass"] == c and r["surface"] == s for r in inputs) for s in surfaces} for c in classes}
    tracebacks = sum(r.get("klass") == "traceback" for r in inputs) + sum(
        "TRACEBACK" in r["outcome"] or "raw " in r["outcome"] for r in others)
    figures = {
        "parts": parts,
        "kills_injected": len(kills),
        "kills_survived": sum(r.get("survived", 0) for r in kills),
        "bad_inputs": len(inputs),
        "bad_inputs_per_class": {c: sum(per[c].values()) for c in classes},
        "bad_inputs_per_surface": {s: sum(r["surface"] == s for r in inputs) for s in surfaces},
        "accepted_as_expected": sum(r["klass"] == "accepted" and r["ok"] for r in inputs),
        "other_faults": len(others),
        "other_faults_handled": sum(r["ok"] for r in others),
        "tracebacks": tracebacks,
        "payloads_executed": sum(r.get("executed", 0) for r in ROWS) + sum(r.get("klass") == "executed" for r in inputs),
        "transitions_unaccounted_for": sum(r.get("unaccounted", 0) for r in ROWS),
        "real_env_steps_in_online_kills": sum(r.get("real_steps", 0) for r in kills),
        "ledger_spent_in_online_kills": sum(r.get("ledger_spent", 0) for r in kills),
        "failures": sum(not r["ok"] for r in ROWS),
        "seconds": round(seconds, 1),
        "load_average_1min": {"start": round(load[0], 2), "end": round(load[1], 2)},
        "cpus": os.cpu_count(),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "faults.json").write_text(json.dumps({"figures": figures, "rows": ROWS}, indent=1))
    command = "nice .venv/bin/python benchmarks/faults.py" + ("" if list(parts) == list(PARTS) else " " + " ".join(parts))
    lines = [
        "# Fault injection: kills, bad inputs, corrupt run dirs, planted pickles, full disk, concurrency",
        "",
        (f"Made by `{command}` (tiny Pendulum configs; raw rows in `faults.json`), in {figures['seconds']} s on "
        f"{figures['cpus']} shared cores (1-minute load average {figures['load_average_1min']['start']} at the start, "
        f"{figures['load_average_1min']['end']} at the end)."),
        "Transitions and env steps are counted outside the library: every Pendulum step of every process goes",
        "through a patched `PendulumEnv.step` (or a counting wrapper) that writes its own per-process tally to",
        "disk, so *unaccounted* = real env steps − `ledger.spent`; the ledger may over-charge an interrupted",
        "iteration by the journal rounding (up to `journal_every`), never under-charge it.",
        "",
        "Bad inputs run in a fork server: one warm process (imports and the dataset loaded once) forks a fresh",
        "child per case that runs the console entry point `sb3_active.experiments.cli:main` (what `sb3-active`",
        "runs; YAML cases are `sb3-active run bad.yml`) or a Python API snippet, with its own stdout, stderr and",
        "exit status. Each outcome is classified from outside: *clear-before-spend* (exit status 2, the last",
        "stderr line an error naming the key, no traceback, and nothing spent: no env step in the tally, no",
        "pretrained candidate, no online iteration), *late* (the same error after something was spent),",
        "*traceback*, *accepted* (exit status 0), *unclear* (an error that does not name the key), *hung*.",
        "",
        f"* kills survived: **{figures['kills_survived']} / {figures['kills_injected']}**",
        (f"* bad inputs: **{figures['bad_inputs']}** "
        f"(YAML {figures['bad_inputs_per_surface']['YAML']}, CLI {figures['bad_inputs_per_surface']['CLI']}, "
        f"API {figures['bad_inputs_per_surface']['API']}); as expected: {sum(r['ok'] for r in inputs)}"),
        (f"* other faults (corrupt files, planted pickles, full disk, concurrency): **{figures['other_faults']}**, "
        f"handled as expected: **{figures['other_faults_handled']}**"),
        f"* tracebacks: **{figures['tracebacks']}**; payloads executed: **{figures['payloads_executed']}**",
        (f"* transitions unaccounted for: **{figures['transitions_unaccounted_for']}** "
         f"(real env steps in the online kills {figures['real_env_steps_in_online_kills']}, ledger "
         f"{figures['ledger_spent_in_online_kills']})"),
        f"* failures: **{figures['failures']}**",
        "",
        "| bad inputs | " + " | ".join(surfaces) + " | all |",
        "|---|" + "---|" * (len(surfaces) + 1),
    ]
    for c in classes:
        if sum(per[c].values()) or c in classes[:4]:
            lines.append(f"| {c} | " + " | ".join(str(per[c][s]) for s in surfaces) + f" | {sum(per[c].values())} |")
    lines += [
        "",
        "Not covered: a kill during the v_R measurement (outside the budget by design, see",
        "`sb3_active/online/evaluation.py`; re-measured on restart, at most `pseudo_value_episodes` episodes);",
        "Ray workers on other nodes (Ray's own clean-up of a dead driver's tasks applies).",
        "",
        "## Bad inputs that were not a clear error before any spend",
        "",
        "Accepted rows name why accepting is right; every other bad input (a clear error before any spend) is",
        "in `faults.json`.",
        "",
        "| surface | input | class | expected | outcome | ok |",
        "|---|---|---|---|---|---|",
    ]
    for r in inputs:
        if r["klass"] != "clear-before-spend":
            outcome = r["outcome"].replace("|", "\\|")
            lines.append(f"| {r['surface']} | `{r['fault']}` | {r['klass']} | {r['expected']} | {outcome} | "
                         f"{'yes' if r['ok'] else '**no**'} |")
    lines += ["", "## Kills and other faults", "", "| kind | fault | where | expected | outcome | ok |",
              "|---|---|---|---|---|---|"]
    for r in kills + others:
        outcome = r["outcome"].replace("|", "\\|")
        lines.append(f"| {r['kind']} | {r['fault']} | {r['where']} | {r['expected']} | {outcome} | "
                     f"{'yes' if r['ok'] else '**no**'} |")
    (RESULTS / "faults.md").write_text("\n".join(lines) + "\n")
    print(json.dumps(figures, indent=1))


PARTS = ("kills", "inputs", "corrupt", "pickles", "disk", "concurrency", "experiment")


def main() -> int:
    """``faults.py [PART ...]``: every part by default (a subset for development; the results name what ran)."""
    parts = sys.argv[1:] or list(PARTS)
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        print(f"unknown part {unknown[0]!r}; parts: {' '.join(PARTS)}", file=sys.stderr)
        return 2
    start, load = time.monotonic(), os.getloadavg()[0]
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
        if "kills" in parts:
            online_kills(work, driver)
            concurrent_online(work, driver)
        source = finished_run(work) if {"corrupt", "pickles"} & set(parts) else None
        if "corrupt" in parts:
            corrupt_files(work, source)
        tiny_dataset(work)
        if "inputs" in parts:
            bad_inputs(work)
        seed_dir = experiment_kills(work) if "experiment" in parts else None
        if "pickles" in parts:
            planted_pickles(work, source, seed_dir)
            state_json_pickles(work)
        if "corrupt" in parts:
            corrupt_run_dir(work)
        if "disk" in parts:
            full_disk(work)
        if "concurrency" in parts:
            dataset_concurrency(work)
    finally:
        write_results(time.monotonic() - start, parts, (load, os.getloadavg()[0]))
        shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r["ok"] for r in ROWS) else 1


if __name__ == "__main__":
    sys.exit(main())
