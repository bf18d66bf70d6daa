"""The kernel cache rule (core/kernel_cache.py): one folder per version of the core, found again from
any checkout path, never shared between versions."""
import json
import os
import shutil
import subprocess
import sys

from tests.support import ROOT

# Imports the core from the folder given, calls one small kernel and prints where its cache went and
# whether it was loaded (a cache hit) or compiled.
PROBE = r"""
import json, sys
import numpy as np
import core
from core import kernel_cache
from core.kernels import float_codecs
assert core.__file__.startswith(sys.argv[1]), core.__file__
bits = np.array([[0x3C00, 0x7C00]], np.uint16)
out = np.empty(bits.shape, np.float32)
float_codecs.f16_to_f32(bits, out)
kernel = float_codecs._f16_to_f32_rows  # the compiled block kernel behind it
assert out[0, 0] == 1.0 and np.isinf(out[0, 1])
print(json.dumps({"dir": str(kernel_cache.version_dir()), "hits": sum(kernel.stats.cache_hits.values()),
                  "misses": sum(kernel.stats.cache_misses.values())}))
"""


def _copy_core(dst):
    shutil.copytree(ROOT / "core", dst / "core", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _probe(src, cache):
    # PYTHONPATH puts the copy under test ahead of the installed checkout
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(src)}
    r = subprocess.run([sys.executable, "-c", PROBE, str(src)], capture_output=True, text=True, env=env, cwd=str(src))
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_second_checkout_loads_the_kernels_the_first_compiled(tmp_path):
    cache = tmp_path / "cache"
    a = _copy_core(tmp_path / "checkout_a")
    b = _copy_core(tmp_path / "elsewhere" / "checkout_b")
    first = _probe(a, cache)
    assert first["misses"] == 1 and first["hits"] == 0  # compiled
    second = _probe(b, cache)
    assert second["dir"] == first["dir"]
    assert second["hits"] == 1 and second["misses"] == 0  # loaded, though the path differs


def test_an_edited_core_gets_its_own_folder(tmp_path):
    cache = tmp_path / "cache"
    a = _copy_core(tmp_path / "a")
    b = _copy_core(tmp_path / "b")
    with open(b / "core" / "kernels" / "schedule.py", "a") as fh:
        fh.write("\n# an edit in a module the kernel does not even call\n")
    first, second = _probe(a, cache), _probe(b, cache)
    assert first["dir"] != second["dir"]
    assert second["misses"] == 1 and second["hits"] == 0


def test_a_copy_under_another_package_name_gets_its_own_folder(tmp_path):
    """The extension vendors the core as <extension>.core: Numba's cache index pickles argument
    types with their module, so that copy must not read (and fail on) the repository core's index."""
    cache = tmp_path / "cache"
    a = _copy_core(tmp_path / "a")
    b = tmp_path / "b"
    (b / "ext").mkdir(parents=True)
    (b / "ext" / "__init__.py").write_text("")
    shutil.copytree(ROOT / "core", b / "ext" / "core", ignore=shutil.ignore_patterns("__pycache__"))
    first = _probe(a, cache)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(b)}
    probe = PROBE.replace("import core\n", "import ext.core as core\n").replace(
        "from core import kernel_cache", "from ext.core import kernel_cache").replace(
        "from core.kernels import float_codecs", "from ext.core.kernels import float_codecs")
    r = subprocess.run([sys.executable, "-c", probe, str(b)], capture_output=True, text=True, env=env, cwd=str(b))
    assert r.returncode == 0, r.stderr[-3000:]
    second = json.loads(r.stdout.strip().splitlines()[-1])
    assert second["dir"] != first["dir"] and second["misses"] == 1


def test_cache_root_order(monkeypatch, tmp_path):
    """NUMBA_CACHE_DIR (the user's explicit choice) first, then SSSR_KERNEL_CACHE (what the Blender
    extension sets to its user folder), then the XDG default every command line shares."""
    from core.kernel_cache import cache_root
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.delenv("SSSR_KERNEL_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "blender-sssr" / "numba"
    monkeypatch.setenv("SSSR_KERNEL_CACHE", str(tmp_path / "ext"))
    assert cache_root() == tmp_path / "ext"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert cache_root() == tmp_path / "mine"


def _probe_with_stderr(src, cache):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(src)}
    r = subprocess.run([sys.executable, "-c", PROBE, str(src)], capture_output=True, text=True, env=env, cwd=str(src))
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stderr


def test_a_damaged_cache_entry_is_dropped_and_compiled_again(tmp_path):
    """Index and data files cut or overwritten (a crash while saving, a bad disk): the run goes on,
    says which cache it repaired, compiles the kernel again; the next run loads it."""
    cache = tmp_path / "cache"
    src = _copy_core(tmp_path / "checkout")
    assert _probe(src, cache)["misses"] == 1
    damaged = [p for p in cache.rglob("*") if p.suffix in (".nbi", ".nbc") and "f16_to_f32" in p.name]
    assert damaged
    for p in damaged:
        p.write_bytes(b"not a pickle\n")
    user_file = next(p for p in damaged).parent / "notes.txt"  # not Numba's: never removed
    user_file.write_text("mine")
    again, err = _probe_with_stderr(src, cache)
    assert again["misses"] == 1, err
    assert "kernel cache: dropped a damaged entry" in err and str(cache) in err, err
    assert _probe(src, cache)["hits"] == 1 and user_file.read_text() == "mine"


def test_a_full_cache_disk_is_named_and_does_not_stop_the_run(tmp_path):
    if os.name != "posix" or os.geteuid() != 0 or shutil.which("mount") is None:
        import pytest
        pytest.skip("needs root to mount a tmpfs")
    from tests.faults.test_full_disk import fill, small_disk
    src = _copy_core(tmp_path / "checkout")
    with small_disk(tmp_path / "disk", "1m") as disk:
        fill(disk)
        result, err = _probe_with_stderr(src, disk / "numba")
    assert result["misses"] == 1, err  # compiled, run from memory
    assert "kernel cache: cannot save compiled kernels in" in err and str(disk / "numba") in err, err
    assert "No space left on device" in err and "Traceback" not in err, err


def test_the_blue_noise_tile_stays_inside_a_user_given_cache_folder(tmp_path, monkeypatch):
    """NUMBA_CACHE_DIR names a folder of the user's: the blue-noise tile is written inside it,
    never beside it in its parent (which may be the user's home or a shared farm folder)."""
    from core.passes import blue_noise
    cache = tmp_path / "mine" / "numba"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    path = blue_noise._cache_path()
    assert path.parent == cache, path
    assert cache in path.parents and (tmp_path / "mine") != path.parent
