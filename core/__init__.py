"""Blender SSSR core: FidelityFX-style stochastic screen-space reflections and reflection denoiser
in NumPy/Numba. Never imports bpy. Entry points: `core.pipeline` (run frames), `python -m core`."""
__version__ = "0.1.0"


def _use_versioned_kernel_cache(keep: int = 8) -> None:
    """Point Numba's on-disk cache at NUMBA_CACHE_DIR/core-<hash of core's sources>.

    Numba keys a cached kernel on its own file's timestamp only: after an edit (or an upgrade) of a
    module whose functions a kernel inlines (camera.py, vndf.py, ...), the kernel would load the
    stale machine code. A directory per version of core/ rules that out; older ones beyond the
    `keep` most recent are removed. Does nothing without NUMBA_CACHE_DIR or without numba (the
    kernels' import then reports that)."""
    import hashlib
    import os
    import shutil
    from pathlib import Path
    base = os.environ.get("NUMBA_CACHE_DIR")
    try:
        import numba
    except ImportError:
        return
    if not base:
        return
    h = hashlib.sha1(numba.__version__.encode())
    here = Path(__file__).resolve().parent
    for p in sorted(here.rglob("*.py")):
        if "__pycache__" in p.parts:
            continue
        h.update(p.relative_to(here).as_posix().encode())
        h.update(p.read_bytes())
    root = Path(base)
    target = root / f"core-{h.hexdigest()[:16]}"
    numba.config.CACHE_DIR = str(target)
    try:
        target.mkdir(parents=True, exist_ok=True)
        target.touch()  # mtime = last use, for the pruning below
        old = sorted((d for d in root.glob("core-*") if d.is_dir() and d != target),
                     key=lambda d: d.stat().st_mtime, reverse=True)
        for d in old[keep - 1:]:
            shutil.rmtree(d, ignore_errors=True)
    except OSError:
        pass  # a read-only or shared cache: Numba itself falls back or reports


_use_versioned_kernel_cache()
