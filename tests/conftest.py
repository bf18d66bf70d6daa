import os
from pathlib import Path

# Numba's cache lives outside the repo (also set by the Makefile).
os.environ.setdefault("NUMBA_CACHE_DIR", str(Path.home() / ".cache" / "blender-sssr" / "numba"))
