"""The controller registry: every controller of the benchmark by name.

``make(name, scenario, **options)`` builds one; ``names()`` lists them; ``register(name, factory)``
adds one (a factory is ``factory(scenario, **options) -> Controller``). A name of the form
``module:function`` names a factory outside the package, imported on first use, so a
third party's controller needs no edit here: ``--controllers mypkg.ctrl:make``. An installed
package can also register its controllers by name through the entry-point group
``scbf_mujoco.controllers`` (``[project.entry-points."scbf_mujoco.controllers"] myctrl =
"mypkg.ctrl:make"``); they are listed after the built-ins.

The built-ins differ only in their safety mechanism (same horizon, cost, input bounds and
pre-stabilising gain from the scenario):

- ``distance``: MPC with ``h(x_{k+1}) >= 0`` at every stage; ``cbf``: the deterministic
  discrete CBF-MPC with the linear class-K ``baselines.cbf_gamma h``;
- ``scbf-cantelli``, ``scbf-gaussian``: the paper's stochastic CBF-MPC (21) with the back-off
  (13) or (19) and the variance (18b);
- ``scbf-onestep``: the variance of the condition (7a) itself (non-zero at stage 0) with the
  Gaussian back-off (19);
- ``scbf-conformal``: the one-step variance with a back-off measured in MuJoCo
  (:mod:`scbf_mujoco.learning.calibration`; give ``beta=`` or name a fit in the scenario);
- ``cbf-qp``: a one-step CBF-QP safety filter over the LQR tracking law.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from importlib.metadata import entry_points

from ..control.controller import Controller


@dataclass(frozen=True)
class Entry:
    """A registered controller: how to build it and what it is."""

    name: str
    factory: Callable[..., Controller]
    description: str = ""
    chance_constrained: bool = False     # promises (12): the calibration study applies
    learnable: bool = False              # a DifferentiableController: theta can be learned


_REGISTRY: dict[str, Entry] = {}


def register(name: str, factory: Callable[..., Controller], description: str = "",
             chance_constrained: bool = False, learnable: bool = False) -> None:
    """Add ``factory(scenario, **options)`` under ``name`` (a name already taken raises)."""
    if not name or ":" in name:
        raise ValueError(f"a controller name is a non-empty word without ':', got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"controller {name!r} is registered already")
    _REGISTRY[name] = Entry(name, factory, description, chance_constrained, learnable)


def names() -> list[str]:
    """The registered controllers, built-ins first."""
    _builtins()
    return list(_REGISTRY)


def entry(name: str) -> Entry:
    """The registry's entry of ``name``, or of a ``module:function`` factory (imported now)."""
    _builtins()
    if name in _REGISTRY:
        return _REGISTRY[name]
    module, sep, function = name.partition(":")
    if not sep:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(_REGISTRY)} or give module:function")
    try:
        factory = getattr(importlib.import_module(module), function)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"controller {name!r}: cannot import {function} from {module} ({err})") from None
    if not callable(factory):
        raise ValueError(f"controller {name!r}: {function} is not callable")
    return Entry(name, factory, f"{module}.{function}")


def make(name: str, scenario, **options) -> Controller:
    """Build controller ``name`` for ``scenario`` (a name, path or Scenario).

    A controller that does not say how to rebuild it (no ``spec``) is given one that calls
    ``make`` again with the same name and options, so that a third party's controller runs
    in worker processes and Ray actors as the built-ins do; one without a ``scenario`` is
    given that too (the runner builds its env from it)."""
    from ..control.controller import ControllerSpec
    from ..problem.scenario import load

    scenario = load(scenario)
    controller = entry(name).factory(scenario, **options)
    for attribute, value in (("spec", ControllerSpec(partial(make, name), scenario, tuple(options.items()))),
                             ("scenario", scenario)):
        if getattr(controller, attribute, None) is None:
            try:
                setattr(controller, attribute, value)
            except AttributeError:              # a read-only attribute: the controller keeps its own
                pass
    return controller


def _mpc(**fixed) -> Callable[..., Controller]:
    def factory(scenario, **options) -> Controller:
        from ..control.mpc import StochasticCbfMpc

        return StochasticCbfMpc(scenario, **{**fixed, **options})
    return factory


def told_true_radii(scenario):
    """The scenario with the controller told the true obstacle radii (and, as always, the true
    motion): what the oracle sees. The env built from it reports them (``controller.radii``)."""
    from dataclasses import replace

    from ..problem.scenario import load

    scenario = load(scenario)
    # a fixed layout's radii are also theta's initial values (control/theta.py): those too
    fixed = tuple(replace(o, believed_radius=o.radius) for o in scenario.obstacles)
    return replace(scenario, obstacles=fixed, controller=replace(scenario.controller, radii="true"))


def _oracle(scenario, **options) -> Controller:
    from ..control.mpc import StochasticCbfMpc

    return StochasticCbfMpc(told_true_radii(scenario), **{"backoff": "cantelli", "variance": "paper", **options})


def _cbf_qp(scenario, **options) -> Controller:
    from ..control.cbf_qp import CbfQp

    return CbfQp(scenario, **options)


def _builtins() -> None:
    if _REGISTRY:
        return
    register("distance", _mpc(safety="distance"), "MPC, h(x_{k+1}) >= 0 at every stage")
    register("cbf", _mpc(safety="cbf"), "deterministic discrete CBF-MPC, linear class-K")
    register("scbf-cantelli", _mpc(backoff="cantelli", variance="paper"), "the paper's: Cantelli back-off (13)",
             chance_constrained=True, learnable=True)
    register("scbf-gaussian", _mpc(backoff="gaussian", variance="paper"), "the paper's: Gaussian back-off (19)",
             chance_constrained=True, learnable=True)
    register("scbf-onestep", _mpc(backoff="gaussian", variance="one_step"),
             "variance of (7a) itself, Gaussian back-off", chance_constrained=True, learnable=True)
    register("scbf-conformal", _mpc(backoff="conformal"), "variance of (7a) itself, back-off fitted in MuJoCo",
             chance_constrained=True, learnable=True)
    register("cbf-qp", _cbf_qp, "one-step CBF-QP filter over the LQR law")
    register("oracle", _oracle, "the paper's controller told the true radii: the yardstick for learning",
             chance_constrained=True)
    for point in entry_points(group=ENTRY_POINT_GROUP):
        if point.name not in _REGISTRY:          # a built-in keeps its name
            register(point.name, _entry_point_factory(point), f"entry point {point.value}")


ENTRY_POINT_GROUP = "scbf_mujoco.controllers"


def _entry_point_factory(point) -> Callable[..., Controller]:
    """A factory that imports the entry point's target when first called (listing stays cheap)."""
    def factory(scenario, **options) -> Controller:
        return point.load()(scenario, **options)
    return factory
