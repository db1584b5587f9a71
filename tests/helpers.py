"""What several test files share: the tiny Pendulum experiment's YAML, a pickle payload that proves it ran, and a
lineage stopped inside an iteration."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any


def tiny_experiment_yaml(
    dataset_id: str = "test/pendulum/tiny-experiment-v0",
    pretrain_steps: int = 30,
    budget: int = 1500,
    seeds: str = "[0, 1]",
) -> str:
    """A tiny experiment (TD3BC and IQL on a random Pendulum dataset of 400 transitions, 16x16 networks,
    iterations of 100 train + 200 eval transitions, v_R given) as zoo YAML."""
    return f"""
tiny:
  env_id: Pendulum-v1
  dataset:
    id: {dataset_id}
    collect: {{policy: random, n_steps: 400, seed: 0}}
  candidates:
    - algo: [td3bc, iql]
      hyperparams:
        batch_size: 32
        learning_starts: 0
        policy_kwargs: "dict(net_arch=[16, 16])"
  pretrain_steps: {pretrain_steps}
  budget: {budget}                  # {budget // 300} iterations of 100 train + 200 eval transitions
  train_steps: 100
  eval_steps: 200
  rule: active
  seeds: {seeds}
  pseudo_value: -1200.0         # v_R given: no time spent measuring it
"""


#: the experiment of conftest's ``tiny_experiment`` fixture
TINY_EXPERIMENT = tiny_experiment_yaml()


class Planted:
    """Unpickling this writes a marker file: proof that code from a run dir ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def stop_fine_tuning_at(monkeypatch: Any, iteration: int, exc: type[BaseException]) -> Callable[[], None]:
    """Make ``Lineage.fine_tune`` raise ``exc`` when a lineage is about to fine-tune at ``iteration`` (a kill inside
    a recording, as far as its job can tell); returns what puts the real ``fine_tune`` back."""
    from sb3_active.online.lineage import Lineage

    fine_tune = Lineage.fine_tune

    def stopping(self, *args, **kwargs):
        if self.iteration == iteration:
            raise exc
        return fine_tune(self, *args, **kwargs)

    monkeypatch.setattr(Lineage, "fine_tune", stopping)
    return lambda: monkeypatch.setattr(Lineage, "fine_tune", fine_tune)
