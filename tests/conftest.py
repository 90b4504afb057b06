"""Tests solve with interpreted NLP callbacks unless they ask for compiled ones (compiling takes ~20 s)."""

import os

os.environ.setdefault("SCBF_MUJOCO_COMPILE", "0")
