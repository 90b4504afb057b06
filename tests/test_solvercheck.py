"""The recorded closed-loop states of the solver check (issue: speed, "the same NLP"): the
recording is what the command records, and the controller's NLP solved by FATROP and by IPOPT
(independent solvers) at tight tolerance is one solution."""

from __future__ import annotations

import numpy as np

from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.episodes.recorded import DEFAULT_RECORDING, SCENARIOS, check, load_recording, record


def test_the_shipped_recording_is_what_the_command_records():
    shipped = load_recording(DEFAULT_RECORDING)
    assert shipped["names"].tolist() == list(SCENARIOS)
    for j in range(len(SCENARIOS)):
        assert np.sum(shipped["scenario"] == j) >= 1000
        moving = shipped["moving"][shipped["scenario"] == j]
        assert moving.any()
    assert (~shipped["moving"][shipped["scenario"] == 1]).sum() >= 100        # path planning ends at rest
    assert shipped["noise_speed_floor"].tolist() == [0.0] * len(SCENARIOS)    # made with the paper's model
    again = record(states=1, noise_speed_floor=0.0, log=lambda _: None)       # each scenario's first episode
    for j in range(len(SCENARIOS)):
        ours, theirs = again["scenario"] == j, shipped["scenario"] == j
        n = int(ours.sum())
        for key in ("pose", "t", "obstacles", "moving"):
            np.testing.assert_allclose(again[key][ours].astype(float), shipped[key][theirs][:n].astype(float),
                                       rtol=0, atol=1e-9, err_msg=f"{SCENARIOS[j]} {key}")


def test_fatrop_and_ipopt_find_one_solution_at_tight_tolerance():
    shipped = load_recording(DEFAULT_RECORDING)
    picked = []
    for j in range(len(SCENARIOS)):
        rows = np.flatnonzero(shipped["scenario"] == j)
        moving, resting = rows[shipped["moving"][rows]], rows[~shipped["moving"][rows]]
        picked += list(moving[:: max(1, moving.size // 3)][:3]) + list(resting[:2])
    per_scenario = ("names", "noise_speed_floor")
    small = {key: value if key in per_scenario else value[picked] for key, value in shipped.items()}
    report = check(small, make_controller=lambda name: StochasticCbfMpc(name, isolate=False, tol=1e-10),
                   log=lambda _: None)
    for name, row in report.items():
        assert row["compared"] == row["states"], (name, row["unconverged"])
        assert row["max_input_difference"] < 1e-6, (name, row["max_input_difference"])
