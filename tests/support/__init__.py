"""Fixtures and helpers the tests share (scenes, EXR writers, the numerical guarantees)."""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository
