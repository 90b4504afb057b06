"""What learning produced (theta per RL step, J, diagnostics) and its checkpoint, written
atomically after every RL step so that a resumed run gives the same theta."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..control.controller import HEALTH_KEYS
from ..problem.files import write_json
from .errors import LearningError

CHECKPOINT = "checkpoint.json"


@dataclass
class LearningResult:
    """theta per RL step (steps + 1, n_theta; row 0 the initial), J and diagnostics per step."""

    theta_names: list[str]
    thetas: list[np.ndarray] = field(default_factory=list)
    J: list[float] = field(default_factory=list)
    collisions: list[int] = field(default_factory=list)
    diagnostics: list[dict] = field(default_factory=list)
    paths: list[list[list[float]]] = field(default_factory=list)   # one episode's path per step
    wall_s: float = 0.0

    @property
    def theta(self) -> np.ndarray:
        return self.thetas[-1]

    def to_json(self) -> dict:
        return {"theta_names": self.theta_names, "thetas": [t.tolist() for t in self.thetas], "J": self.J,
                "collisions": self.collisions, "diagnostics": self.diagnostics, "paths": self.paths,
                "wall_s": self.wall_s}

    @classmethod
    def from_json(cls, data: dict) -> LearningResult:
        return cls(theta_names=list(data["theta_names"]), thetas=[np.array(t) for t in data["thetas"]],
                   J=list(data["J"]), collisions=list(data["collisions"]), diagnostics=list(data["diagnostics"]),
                   paths=list(data.get("paths", [])), wall_s=float(data.get("wall_s", 0.0)))


def write_checkpoint(out_dir: Path, result: LearningResult, optimiser_state: dict, seed: int,
                     next_step: int) -> None:
    """The learning state after an RL step, written atomically (a crash leaves the previous one)."""
    write_json(out_dir / CHECKPOINT, {"version": 2, "seed": seed, "next_step": next_step,
                                      "trust_region": optimiser_state, "result": result.to_json()}, indent=None)


def read_checkpoint(out_dir: str | Path) -> dict:
    """The checkpoint of a run's folder, or :class:`LearningError` saying why there is none."""
    path = Path(out_dir) / CHECKPOINT
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise LearningError(f"{path}: no checkpoint to resume from") from None
    except json.JSONDecodeError as err:
        raise LearningError(f"{path}: checkpoint is not valid JSON ({err})") from None


def resumed_state(out_dir: Path | None, seed: int, theta_names: list[str]) -> tuple[LearningResult, dict, int]:
    """The result so far, the optimiser's state and the next RL step of an interrupted run.

    Raises:
        LearningError: no folder or checkpoint, another seed, another controller, or a
            checkpoint of an older version.
    """
    if out_dir is None:
        raise LearningError("resume needs the output folder of the run to continue")
    state = read_checkpoint(out_dir)
    if state.get("seed") != seed:
        raise LearningError(f"{out_dir}: the checkpoint was made with seed {state.get('seed')}, not {seed}")
    result = LearningResult.from_json(state["result"])
    if result.theta_names != list(theta_names):
        raise LearningError(f"{out_dir}: the checkpoint's theta does not fit this scenario's controller")
    if "trust_region" not in state:
        raise LearningError(f"{out_dir}: the checkpoint was written by an older version; start a new run")
    return result, state["trust_region"], int(state["next_step"])


def history_csv(result: LearningResult) -> str:
    """One row per RL step: J, collisions (failed episodes of the batch), line-search tries refused
    for more failed episodes, the batch's contact risk and the tries refused for it, mean solve
    time, fallbacks, the solver-health counts
    (:func:`~scbf_mujoco.control.controller.solver_health`) and every theta entry."""
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["rl_step", "J", "collisions", "refused_for_failures", "contact_risk", "refused_for_risk",
                     "solve_ms_mean", "fallbacks", *HEALTH_KEYS, *result.theta_names])
    for i, diag in enumerate(result.diagnostics):
        health = diag.get("solver_health", {})
        risk = diag.get("contact_risk")
        writer.writerow([i + 1, f"{diag['J']:.6g}", diag["collisions"],
                         diag.get("refused_for_failures", ""), "" if risk is None else f"{risk:.4g}",
                         diag.get("refused_for_risk", ""), f"{diag['solve_ms_mean']:.4g}",
                         diag["fallbacks"], *[health.get(k, "") for k in HEALTH_KEYS],
                         *[f"{v:.8g}" for v in result.thetas[i + 1]]])
    return buffer.getvalue()
