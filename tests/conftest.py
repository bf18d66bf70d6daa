import os
import sys
from pathlib import Path

# Numba's cache lives outside the repo (also set by the Makefile).
os.environ.setdefault("NUMBA_CACHE_DIR", str(Path.home() / ".cache" / "blender-sssr" / "numba"))
ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "tests"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))
