"""Parallel jobs: local worker processes (spawn) and a real local Ray instance give the same results."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sb3_active.experiments.parallel import Job, JobError, default_workers, run_jobs

TESTS_DIR = str(Path(__file__).resolve().parent)


def train_tiny_net(seed: int, steps: int = 30, progress=None) -> dict:
    """A small seeded torch regression: its weights depend on the seed and on nothing else."""
    import torch

    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    x = torch.randn(64, 4)
    y = x.sum(dim=1, keepdim=True)
    for _ in range(steps):
        loss = ((net(x) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if progress is not None:
            progress(1)
    return {
        "seed": seed,
        "pid": os.getpid(),
        "threads": torch.get_num_threads(),
        "minari": os.environ.get("MINARI_DATASETS_PATH"),
        "weights": [float(v) for v in torch.nn.utils.parameters_to_vector(net.parameters()).detach()],
    }


def fail(message: str) -> None:
    raise ValueError(message)


def disk_full(folder: str) -> None:
    from sb3_active.storage import disk_full_error

    raise disk_full_error(Path(folder) / "model.zip")


def jobs(seeds):
    return [Job(name=f"net {s}", function=train_tiny_net, kwargs={"seed": s}) for s in seeds]


def test_local_processes_return_results_in_job_order():
    finished, progress = [], {}

    def count(i: int, n: int) -> None:
        progress[i] = progress.get(i, 0) + n

    results = run_jobs(
        jobs([3, 1, 2]), backend="local", workers=2, on_result=lambda i, r: finished.append(i), on_progress=count
    )
    assert progress == {0: 30, 1: 30, 2: 30}  # every step reported from the worker processes
    assert [r["seed"] for r in results] == [3, 1, 2]
    assert sorted(finished) == [0, 1, 2]
    assert all(r["pid"] != os.getpid() for r in results)  # really in worker processes
    assert all(r["threads"] == 1 for r in results)
    assert all(r["minari"] == os.environ["MINARI_DATASETS_PATH"] for r in results)
    in_process = run_jobs(jobs([3, 1, 2]), workers=0)
    assert [r["weights"] for r in in_process] == [r["weights"] for r in results]
    assert results[0]["weights"] != results[1]["weights"]


def test_job_failure_names_the_job():
    bad = [Job(name="net 0", function=train_tiny_net, kwargs={"seed": 0}),
           Job(name="the broken one", function=fail, kwargs={"message": "boom"})]
    with pytest.raises(JobError, match=r"job 'the broken one' failed: ValueError: boom"):
        run_jobs(bad, backend="local", workers=1)
    with pytest.raises(JobError, match="the broken one"):
        run_jobs(bad, workers=0)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_clear_error_of_a_job_stays_one_line_without_the_worker_traceback(tmp_path, workers):
    """A full disk while a candidate is saved was the error's line plus a worker traceback (benchmarks/faults.py)."""
    bad = [Job(name="pretrain x", function=disk_full, kwargs={"folder": str(tmp_path)})]
    with pytest.raises(JobError, match=r"job 'pretrain x' failed: DiskFullError: no space left") as info:
        run_jobs(bad, backend="local", workers=workers)
    assert "Traceback" not in str(info.value) and len(str(info.value).splitlines()) == 1, str(info.value)
    with pytest.raises(JobError, match="the broken one") as info:  # other exceptions keep the worker's traceback
        run_jobs([Job(name="the broken one", function=fail, kwargs={"message": "boom"})], workers=workers)
    assert "worker traceback" in str(info.value)


def test_bad_arguments():
    with pytest.raises(ValueError, match="Unknown backend 'dask'. Allowed: local, ray"):
        run_jobs(jobs([0]), backend="dask")
    assert run_jobs([], backend="local") == []
    assert default_workers(1) == 1


def test_ray_local_instance_gives_the_same_results(monkeypatch):
    ray = pytest.importorskip("ray")
    # Ray workers do not inherit pytest's sys.path: make this module importable there.
    monkeypatch.setenv("PYTHONPATH", TESTS_DIR + os.pathsep + os.environ.get("PYTHONPATH", ""))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.environ["PYTHONPATH"],
                                       "MINARI_DATASETS_PATH": os.environ["MINARI_DATASETS_PATH"]}})
    try:
        progress = {}
        on_ray = run_jobs(jobs([0, 1]), backend="ray", on_progress=lambda i, n: progress.__setitem__(i, progress.get(i, 0) + n))
        assert progress == {0: 30, 1: 30}
        with pytest.raises(JobError, match="the broken one"):
            run_jobs([Job(name="the broken one", function=fail, kwargs={"message": "boom"})], backend="ray")
    finally:
        ray.shutdown()
    local = run_jobs(jobs([0, 1]), backend="local", workers=2)
    assert [r["weights"] for r in on_ray] == [r["weights"] for r in local]
    assert all(r["threads"] == 1 for r in on_ray)
    assert all(r["minari"] == os.environ["MINARI_DATASETS_PATH"] for r in on_ray)
