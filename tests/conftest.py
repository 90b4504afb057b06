"""Tests solve with interpreted NLP callbacks unless they ask for compiled ones (compiling takes ~20 s).
The compiled ones are compiled without optimisation (7 s instead of 18 s for the tracking NLP; the
same numbers to the last bit: no optimisation level changes IEEE arithmetic, and FMA contraction is
off), except where a test asks for the shipped flags (``test_compiled_callbacks_give_the_same_solution``)."""

import os

os.environ.setdefault("SCBF_MUJOCO_COMPILE", "0")
os.environ.setdefault("SCBF_MUJOCO_CFLAGS", "-O0 -ffp-contract=off")
