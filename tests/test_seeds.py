"""The seed streams never meet (issue: the house, "one source for each fact")."""

from __future__ import annotations

import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scbf_mujoco.episodes import seeds

# Each stream: its generator over its indices (as Hypothesis strategies within their bounds).
STREAM_DRAWS = {
    "learning": st.tuples(st.integers(0, seeds.LEARNING_SEEDS - 1), st.integers(0, seeds.RL_STEPS - 1),
                          st.integers(0, seeds.EPISODES_PER_STEP - 1)).map(lambda t: seeds.learning_seed(*t)),
    "evaluation": st.tuples(st.integers(0, seeds.EVALUATION_SEEDS - 1), st.integers(0, seeds.EVALUATION_EPISODES - 1))
    .map(lambda t: seeds.evaluation_seeds(t[0], t[1] + 1)[-1]),
    "calibration": st.tuples(st.integers(0, seeds.CALIBRATION_SEEDS - 1), st.integers(0, seeds.CALIBRATION_ROUNDS - 1),
                             st.integers(0, seeds.CALIBRATION_EPISODES - 1))
    .map(lambda t: seeds.calibration_seeds(t[0], t[1], t[2] + 1)[-1]),
    "finite differences": st.tuples(st.integers(0, seeds.FD_SEEDS - 1), st.integers(0, seeds.FD_EPISODES - 1))
    .map(lambda t: seeds.finite_difference_seeds(t[0], t[1] + 1)[-1]),
    "soak": st.tuples(st.integers(0, seeds.SOAK_SEEDS - 1), st.integers(0, seeds.SOAK_EPISODES - 1))
    .map(lambda t: seeds.soak_seed(*t)),
    "recording": st.tuples(st.integers(0, seeds.RECORDING_SCENARIOS - 1), st.integers(0, seeds.RECORDING_EPISODES - 1))
    .map(lambda t: seeds.recording_seed(*t)),
}


def test_the_collision_of_the_old_formulas_is_refused():
    """Unbounded, learning seed 1010 trained at RL step 97 on held-out episode 30 of evaluation seed 1010."""
    old_training = 1010 * 1_000_003 + 1000 * 97 + 0
    old_evaluation = 10 ** 9 + 1010 * 10_000 + 30
    assert old_training == old_evaluation == seeds.evaluation_seeds(1010, 31)[30]
    with pytest.raises(ValueError, match="learning seed must be an integer in 0..998, got 1010"):
        seeds.learning_seed(1010, 97, 0)


def test_the_ranges_do_not_overlap():
    spans = sorted(seeds.STREAMS.values())
    assert all(end <= nxt for (_, end), (nxt, _) in zip(spans, spans[1:]))


@pytest.mark.parametrize("stream", sorted(STREAM_DRAWS))
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_every_seed_lies_in_its_own_range(stream, data):
    value = data.draw(STREAM_DRAWS[stream])
    start, end = seeds.STREAMS[stream]
    assert start <= value < end


def test_the_extremes_lie_in_their_ranges_and_each_map_is_one_to_one():
    """The corners of every index box (where an affine map would first leave its range or wrap)."""
    corners = {
        "learning": [seeds.learning_seed(s, i, b) for s in (0, 998) for i in (0, 999) for b in (0, 499)],
        "evaluation": [x for s in (0, 99_999) for x in seeds.evaluation_seeds(s, 10_000)[::9_999]],
        "calibration": [x for s in (0, 9_999) for r in (0, 99) for x in seeds.calibration_seeds(s, r, 1000)[::999]],
        "finite differences": [x for s in (0, 99_999) for x in seeds.finite_difference_seeds(s, 1000)[::999]],
        "soak": [seeds.soak_seed(s, i) for s in (0, 999) for i in (0, 999_999)],
        "recording": [seeds.recording_seed(s, i) for s in (0, 99) for i in (0, 99_999)],
    }
    for name, values in corners.items():
        start, end = seeds.STREAMS[name]
        assert all(start <= v < end for v in values), name
        assert len(set(values)) == len(values), name
    # neighbours in every index: one-to-one where the strides meet
    assert seeds.learning_seed(0, 999, 499) < seeds.learning_seed(1, 0, 0)
    assert seeds.evaluation_seeds(0, 10_000)[-1] < seeds.evaluation_seeds(1, 1)[0]
    assert seeds.calibration_seeds(0, 99, 1000)[-1] < seeds.calibration_seeds(1, 0, 1)[0]
    assert seeds.calibration_seeds(0, 0, 1000)[-1] < seeds.calibration_seeds(0, 1, 1)[0]


def test_the_shipped_results_keep_their_seeds():
    """The learning, evaluation and calibration formulas are those of every shipped table."""
    assert seeds.learning_seed(1, 3, 2) == 1 * 1_000_003 + 3000 + 2
    assert seeds.evaluation_seeds(3, 2) == [1_000_030_000, 1_000_030_001]
    assert seeds.calibration_seeds(0, 1, 2) == [3_000_001_000, 3_000_001_001]


@pytest.mark.parametrize("bad", [(-1, 0, 0), (999, 0, 0), (0, 1000, 0), (0, 0, 500), (0.5, 0, 0), (True, 0, 0)])
def test_out_of_bounds_indices_are_refused(bad):
    with pytest.raises(ValueError, match="must be an integer in"):
        seeds.learning_seed(*bad)


@pytest.mark.parametrize("args, words", [(["--seeds", "1010"], "learning seed"),
                                         (["--seed", "100000"], "evaluation seed"),
                                         (["--eval-episodes", "10001"], "evaluation episodes")])
def test_the_command_line_refuses_seeds_outside_their_stream(tmp_path, args, words):
    done = subprocess.run([sys.executable, "-m", "scbf_mujoco.run", "tracking", *args, "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and words in done.stderr, done.stderr[-800:]
    assert not (tmp_path / "o").exists()
