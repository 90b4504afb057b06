"""theta: the named, bounded, flat parameter vector of the stochastic CBF-MPC (21).

Section V lists theta = {l_theta, T_theta, K_theta, Lambda, d_bar, CBF_i^theta};
with the cost modification M of (26) and the believed radii that gives the groups

  Q (3)       stage weights on the pose error             (l_theta, eq. 25)
  R (2)       stage weights on the input error            (l_theta)
  P (3)       terminal weights                            (T_theta)
  K_hat (6)   correction of the LQR gain, 2 x 3           (K_theta = K + K_hat, eq. 21b)
  Lambda (3)  diagonal of the process-noise covariance    (eq. 21c; init diag(S1^2, S2^2, S2^2))
  d_bar (3)   mean of the disturbance, the model bias     (eq. 21b; init 0)
  M (3)       diagonal of the uncertainty-cost matrix     (eq. 26; init 0)
  kappa (n_obs x p) class-K coefficients per obstacle     (eq. 7b-8; 0 < theta <= 1)
  radius (n_obs) believed obstacle radii                  (h_a of eq. 7)

That is ``theta_sharing = "per_obstacle"``, the paper's, for a fixed layout. With
``theta_sharing = "shared"`` (generated layouts: obstacle i of one episode is not obstacle i
of the next) one set serves every obstacle, whatever the layout:

  kappa (p)   class-K coefficients of every obstacle's CBF
  radius (2)  radius_scale, radius_margin: the CBF keeps clear of
              radius_scale * (the believed radius the controller is given) + radius_margin
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..problem.files import write_json
from ..problem.scenario import Scenario

GROUPS = ("Q", "R", "P", "K_hat", "Lambda", "d_bar", "M", "kappa", "radius")


class ThetaError(ValueError):
    """A theta file or vector that does not fit the controller."""


@dataclass(frozen=True)
class ThetaLayout:
    """Names, groups, bounds and the paper's initial values of every theta entry."""

    names: tuple[str, ...]
    groups: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    initial: np.ndarray
    shared: bool = False        # one kappa and radius correction for all obstacles (module doc)

    @property
    def size(self) -> int:
        return len(self.names)

    def index(self, group: str) -> np.ndarray:
        """Positions of a group's entries in the flat vector."""
        if group not in GROUPS:
            raise KeyError(f"unknown theta group {group!r}; groups are {', '.join(GROUPS)}")
        return np.array([i for i, g in enumerate(self.groups) if g == group], dtype=int)

    def mask(self, groups: tuple[str, ...]) -> np.ndarray:
        """Boolean mask of the entries in the given groups ("all" for every entry)."""
        if "all" in groups:
            return np.ones(self.size, dtype=bool)
        mask = np.zeros(self.size, dtype=bool)
        for group in groups:
            mask[self.index(group)] = True
        return mask

    def project(self, theta: np.ndarray) -> np.ndarray:
        """Euclidean projection onto the box of bounds (keeps 0 < kappa <= 1, covariances > 0)."""
        return np.clip(theta, self.lower, self.upper)

    def check(self, theta: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.size != self.size:
            raise ThetaError(f"theta has {theta.size} entries, the controller needs {self.size}")
        bad = np.flatnonzero(~np.isfinite(theta))
        if bad.size:
            raise ThetaError(f"theta entry {self.names[bad[0]]} is {theta[bad[0]]}: theta must be finite")
        outside = np.flatnonzero((theta < self.lower) | (theta > self.upper))
        if outside.size:
            i = outside[0]
            raise ThetaError(f"theta entry {self.names[i]} = {theta[i]:g} is outside its bounds "
                             f"[{self.lower[i]:g}, {self.upper[i]:g}]")
        return theta

    def to_dict(self, theta: np.ndarray) -> dict[str, float]:
        return {name: float(value) for name, value in zip(self.names, theta)}

    def from_dict(self, values: dict, source: str = "theta") -> np.ndarray:
        if not isinstance(values, dict):
            raise ThetaError(f"{source}: must map parameter names to numbers")
        missing = [n for n in self.names if n not in values]
        extra = [n for n in values if n not in self.names]
        if missing:
            raise ThetaError(f"{source}: missing entries {', '.join(missing[:5])}"
                             f"{' ...' if len(missing) > 5 else ''}")
        if extra:
            raise ThetaError(f"{source}: unknown entries {', '.join(extra[:5])} (this scenario's controller "
                             f"has {self.size} entries)")
        bad = [n for n in self.names if isinstance(values[n], bool) or not isinstance(values[n], (int, float))]
        if bad:
            raise ThetaError(f"{source}: entry {bad[0]} must be a number, got {values[bad[0]]!r}")
        try:
            return self.check(np.array([values[n] for n in self.names], dtype=float))
        except ThetaError as err:
            raise ThetaError(f"{source}: {err}") from None


def theta_layout(scenario: Scenario) -> ThetaLayout:
    """The theta layout of a scenario's controller, with the paper's initial values."""
    c = scenario.controller
    shared = c.theta_sharing == "shared"
    n_obs = c.max_obstacles
    entries: list[tuple[str, str, float, float, float]] = []

    def add(group, name, init, lo, hi):
        entries.append((group, name, float(init), float(lo), float(hi)))

    for axis, q in zip(("x", "y", "psi"), c.Q):
        add("Q", f"Q_{axis}", q, 0.0, 1e3)
    for axis, r in zip(("v", "omega"), c.R):
        add("R", f"R_{axis}", r, 1e-3, 1e3)
    for axis, p in zip(("x", "y", "psi"), c.P):
        add("P", f"P_{axis}", p, 0.0, 1e3)
    for out in ("v", "omega"):
        for err in ("x", "y", "psi"):
            add("K_hat", f"K_hat_{out}_{err}", 0.0, -2.0, 2.0)
    s1, s2 = scenario.noise.sigma1, scenario.noise.sigma2
    for i, var in enumerate((s1 ** 2, s2 ** 2, s2 ** 2)):
        add("Lambda", f"Lambda_{i + 1}", max(var, 1e-4), 1e-4, 1.0)
    for i in range(3):
        add("d_bar", f"d_bar_{i + 1}", 0.0, -0.5, 0.5)
    for axis in ("x", "y", "psi"):
        add("M", f"M_{axis}", 0.0, 0.0, 10.0)
    if shared:
        if n_obs:
            for j, k in enumerate(c.kappa):
                add("kappa", f"kappa_{2 * j + 1}", k, 1e-3, 1.0)
            add("radius", "radius_scale", 1.0, 0.5, 2.0)
            add("radius", "radius_margin", 0.0, -0.1, 0.5)
    else:
        for o in range(n_obs):
            for j, k in enumerate(c.kappa):
                add("kappa", f"kappa_{o}_{2 * j + 1}", k, 1e-3, 1.0)
        for o, obstacle in enumerate(scenario.obstacles):
            add("radius", f"radius_{o}", obstacle.believed_radius, 0.01, 3.0)
    groups, names, init, lo, hi = zip(*entries)
    return ThetaLayout(names=names, groups=groups, lower=np.array(lo), upper=np.array(hi), initial=np.array(init),
                       shared=shared)


def save_json(path: str | Path, layout_: ThetaLayout, theta: np.ndarray, extra: dict | None = None) -> Path:
    """Write theta by name (next to its initial values), atomically (write, then rename)."""
    path = Path(path)
    payload = {"theta": layout_.to_dict(theta), "initial": layout_.to_dict(layout_.initial)}
    if extra:
        payload.update(extra)
    return write_json(path, payload)


def load_json(path: str | Path, layout_: ThetaLayout) -> np.ndarray:
    """Read a theta file written by :func:`save_json` (or a plain name -> value map)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise ThetaError(f"{path}: cannot read: {err}") from None
    except json.JSONDecodeError as err:
        raise ThetaError(f"{path}: not valid JSON: {err}") from None
    values = data.get("theta", data) if isinstance(data, dict) else data
    return layout_.from_dict(values, source=str(path))
