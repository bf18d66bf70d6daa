"""Fixtures and helpers the tests share (scenes, EXR writers, the numerical guarantees)."""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository

# Subprocess timeout of the tests: a guard against a hung process, not a performance check. The
# slowest subprocess (the batch over demo.blend, kernels compiled cold) takes a few minutes on the
# 2-core machine; no test needs to finish within a tighter bound to pass.
HANG_GUARD_S = 1800
