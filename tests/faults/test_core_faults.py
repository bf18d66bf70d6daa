"""Fault injection for `python -m core run`: every environment error is one sentence with exit
status 3, bad input 2, an interrupt 130; a run is all or nothing (docs/reliability.md lists the cases).

Faults that need the operating system's cooperation (a read-only disk, a full disk, permission
denied as root) are injected by making the failing call raise the OSError the system would raise,
in-process through core.__main__.main; the others are real (files in the way, a truncated frame,
a second process holding the folder, signals at random moments of a real run).
"""
from __future__ import annotations

import errno
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import core.__main__ as cli
from core import runner
from core.io import files, locks
from core.io.camera import look_at_camera
from tests.support import HANG_GUARD_S, ROOT
from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr

pytestmark = pytest.mark.faults


def _frames(folder, n=3, names=None, size=(20, 12)):
    w, h = size
    cam = look_at_camera((0, -10, 2), (0, 0, 1), width=w, height=h)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_blender_like_exr(folder / (names[i] if names else f"frame_{i + 1:04d}.exr"),
                                   blender_like_passes(h, w, seed=i), cam, frame=i + 1) for i in range(n)]


def _run(*args, env=None, wait=True):
    cmd = [sys.executable, "-m", "core", "run", *map(str, args)]
    if not wait:
        return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=HANG_GUARD_S, env=env)


def _one_sentence(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def _main(capsys, *args) -> tuple[int, str]:
    rc = cli.main(["run", *map(str, args), "--quiet"])
    return rc, _one_sentence(capsys.readouterr().err)


def _listing(folder):
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else None


# -- the output folder -------------------------------------------------------------------------

def test_output_folder_is_a_file(tmp_path):
    inputs = _frames(tmp_path / "in", 1)
    target = tmp_path / "taken"
    target.write_text("user data")
    r = _run(*inputs, "--out", target)
    assert r.returncode == 1 and "is a file, not a folder" in _one_sentence(r.stderr)
    assert target.read_text() == "user data"
    r = _run(*inputs, "--out", target / "sub")
    assert r.returncode == 1 and f"lies under {target}, which is a file" in _one_sentence(r.stderr)


@pytest.mark.parametrize("err, words", [(errno.EACCES, "permission denied"), (errno.EROFS, "read-only file system")])
def test_unwritable_output_folder_is_one_sentence_before_any_work(tmp_path, monkeypatch, capsys, err, words):
    inputs = _frames(tmp_path / "in", 2)
    ran = []
    monkeypatch.setattr(runner, "warm_up", lambda cfg: ran.append(1) or 0.0)

    def refuse(*a, **k):
        raise OSError(err, os.strerror(err))
    monkeypatch.setattr(files.tempfile, "mkstemp", refuse)  # the writability probe
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o")
    assert rc == 1 and words in msg and str(tmp_path / "o") in msg
    assert not ran  # refused before the kernels were even prepared


def test_disk_full_midway_writes_nothing(tmp_path, monkeypatch, capsys):
    inputs = _frames(tmp_path / "in", 3)
    out = tmp_path / "o"
    real = runner.write_layers
    calls = []

    def fill_up(path, *a, **k):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, *a, **k)
    monkeypatch.setattr(runner, "write_layers", fill_up)
    rc, msg = _main(capsys, *inputs, "--out", out)
    assert rc == 1 and "disk is full" in msg and str(out) in msg
    # the run stops at the failure: no write starts after it, but writer threads (run_into's
    # overlap) may already be writing the frames after it, at most one each
    _, writers = runner.overlap_plan(20, 12)
    assert 2 <= len(calls) <= 1 + max(1, writers) and calls[1].name.startswith("frame_0002")
    assert _listing(out) is None  # frame 1's results were staged, never published; the folder it made went


def test_free_space_is_checked_before_work(tmp_path, monkeypatch, capsys):
    inputs = _frames(tmp_path / "in", 2)
    monkeypatch.setattr(files.shutil, "disk_usage", lambda p: type("U", (), {"free": 1000})())
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o")
    assert rc == 1 and "MB free but the outputs need about" in msg


def test_out_of_memory_is_one_sentence(tmp_path, monkeypatch, capsys):
    inputs = _frames(tmp_path / "in", 2)

    def oom(*a, **k):
        raise MemoryError
    monkeypatch.setattr(runner, "run_frame", oom)
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o")
    assert rc == 1 and "out of memory" in msg
    assert _listing(tmp_path / "o") is None


def test_resolution_beyond_memory_is_refused_with_the_numbers(tmp_path, monkeypatch, capsys):
    inputs = _frames(tmp_path / "in", 1)
    monkeypatch.setattr(runner, "available_memory", lambda: 50_000)  # 20x12 px need about 100 kB
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o")
    assert rc == 1 and "20x12" in msg and "GiB" in msg and not (tmp_path / "o").exists()


def test_memory_check_counts_every_view_layer(tmp_path, monkeypatch, capsys):
    """Each view layer holds its own frame and history: what fits for one layer does not for three."""
    from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr
    one = write_blender_like_exr(tmp_path / "one.exr", blender_like_passes())
    three = write_blender_like_exr(tmp_path / "three.exr", None,
                                   layers={n: blender_like_passes(seed=i) for i, n in enumerate("ABC")})
    assert runner.view_layer_count(one) == 1 and runner.view_layer_count(three) == 3
    budget = runner.PEAK_BYTES_PER_PIXEL * 20 * 12 * 2  # room for two layers' worth
    monkeypatch.setattr(runner, "available_memory", lambda: budget)
    assert cli.main(["run", str(one), "--out", str(tmp_path / "o1"), "--quiet"]) == 0
    rc, msg = _main(capsys, three, "--out", tmp_path / "o3")
    assert rc == 1 and "3 view layers" in msg and not (tmp_path / "o3").exists()


# -- all or nothing ----------------------------------------------------------------------------

def test_truncated_second_frame_writes_nothing(tmp_path):
    good, bad = _frames(tmp_path / "in", 2)
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) * 2 // 3])  # the header stays readable, the pixels do not
    out = tmp_path / "o"
    r = _run(good, bad, "--out", out)
    assert r.returncode == 1 and str(bad) in _one_sentence(r.stderr)
    assert _listing(out) is None  # not even the folder the run made is left


def test_two_inputs_with_one_output_name_are_refused(tmp_path):
    a = _frames(tmp_path / "A", 1, names=["shot.exr"])[0]
    cam = look_at_camera((0, -10, 2), (0, 0, 1), width=20, height=12)
    (tmp_path / "B").mkdir()
    b = write_blender_like_exr(tmp_path / "B" / "shot.exr", blender_like_passes(12, 20, seed=5), cam, frame=2)
    r = _run(a, b, "--out", tmp_path / "o")
    msg = _one_sentence(r.stderr)
    assert r.returncode == 1 and "would both write" in msg and "shot.sssr.exr" in msg
    assert not (tmp_path / "o").exists()


# -- concurrency and leftovers -----------------------------------------------------------------

def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_second_run_into_a_folder_in_use_refuses_naming_the_holder(tmp_path):
    inputs = _frames(tmp_path / "in", 1)
    out = tmp_path / "o"
    out.mkdir()
    with locks.FolderLock(out):
        r = _run(*inputs, "--out", out)
    assert r.returncode == 1 and f"in use by process {os.getpid()}" in _one_sentence(r.stderr)
    r = _run(*inputs, "--out", out)  # released: the same run now succeeds, and no lock file stays
    assert r.returncode == 0, r.stderr
    assert _listing(out) == ["frame_0001.sssr.exr", "frame_0001.sssr.json"]


def test_stale_temporaries_of_dead_processes_go_live_ones_stay(tmp_path):
    inputs = _frames(tmp_path / "in", 1)
    out = tmp_path / "o"
    out.mkdir()
    dead, live, host = _dead_pid(), os.getpid(), files.HOST
    stale = out / f".frame_0001.sssr.exr.sssr.{host}.{dead}.k2j3abcd.tmp.exr"
    staging = out / f"{runner.STAGING_PREFIX}{host}.{dead}.x7y"
    alive = out / f".frame_0001.sssr.json.sssr.{host}.{live}.abcd1234.tmp"
    elsewhere = out / f".frame_0001.sssr.json.sssr.other-machine.{dead}.abcd1234.tmp"  # judged by its own host
    elsewhere_staging = out / f"{runner.STAGING_PREFIX}other-machine.{dead}.x7y"
    # not names SSSR writes: never touched, though they look like temporaries
    user = [out / ".my-notes.tmp", out / f".notes.{dead}.draft.tmp", out / f".frame_0001.sssr.exr.{dead}.k2j3abcd.tmp"]
    for p in (stale, alive, elsewhere, *user):
        p.write_text("x")
    staging.mkdir()
    elsewhere_staging.mkdir()
    r = _run(*inputs, "--out", out)
    assert r.returncode == 0, r.stderr
    assert not stale.exists() and not staging.exists()
    assert alive.exists() and elsewhere.exists() and elsewhere_staging.exists() and all(p.exists() for p in user)


@pytest.mark.slow  # seven runs of about 2 s and six resumes
def test_interrupt_at_random_moments_is_all_or_nothing(tmp_path):
    """SIGTERM or SIGINT at a random moment of a real run (imports, kernel preparation, frames,
    writing): exit 130 with nothing written, or 0 with everything; never a temporary, never a
    traceback. The interrupted folder then gets exactly the results of an uninterrupted run."""
    inputs = _frames(tmp_path / "in", 16, size=(320, 180))  # a run of about 2 s: room for a signal
    ref = tmp_path / "ref"
    t0 = time.perf_counter()
    assert _run(*inputs, "--out", ref).returncode == 0
    run_s = time.perf_counter() - t0  # the moments below are fractions of it, on any machine's speed
    rng = random.Random(20261220)
    outcomes = []
    for k in range(6):
        out = tmp_path / f"o{k}"
        proc = _run(*inputs, "--out", out, wait=False)
        # from 0.4 s on: in the interpreter's own first milliseconds, before any Python runs, a
        # signal takes its default action (the process ends; nothing has been written yet)
        time.sleep(max(0.4, rng.uniform(0.2, 1.1) * run_s))
        proc.send_signal(rng.choice([signal.SIGTERM, signal.SIGINT]))
        _, err = proc.communicate(timeout=HANG_GUARD_S)
        outcomes.append(proc.returncode)
        assert "Traceback" not in err, err
        listing = _listing(out)
        if proc.returncode == 130:
            assert listing in (None, []), listing
            assert "nothing was written" in err
        else:
            assert proc.returncode == 0, (err, listing)
            assert listing == _listing(ref)
        r = _run(*inputs, "--out", out)
        assert r.returncode == 0, r.stderr
        assert _listing(out) == _listing(ref)
        for name in _listing(ref):
            if name.endswith(".exr"):
                a, b = (files_read(d / name) for d in (ref, out))
                assert a.keys() == b.keys() and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a)
    assert 130 in outcomes, f"no run was interrupted: {outcomes}"


def files_read(path):
    from core.io.exr import read_channels
    return read_channels(path)[0]


# -- the rest of the command line --------------------------------------------------------------

def test_bench_rejects_a_bad_size_in_one_sentence():
    r = subprocess.run([sys.executable, "-m", "tools.bench", "--width", "-5"], cwd=ROOT, capture_output=True,
                       text=True, timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "--width" in r.stderr and "Traceback" not in r.stderr


def test_bad_setting_value_reads_as_english(tmp_path, capsys):
    inputs = _frames(tmp_path / "in", 1)
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o", "--set", "max_traversal_iterations=many")
    assert rc == 2 and "needs an integer, got 'many'" in msg


def test_what_a_swallowed_interrupt_breaks_reads_as_the_interrupt(tmp_path, monkeypatch, capsys):
    """Numba's compile cut short inside its LLVM callback fails later in the same compile ("no
    compiled object yet"), before any checkpoint: after a swallowed interrupt that error is the
    interrupt's, exit 130 with nothing written, not an internal error."""
    import core.__main__ as cli_module
    inputs = _frames(tmp_path / "in", 2)

    def broken_compile(*a, **k):
        cli_module._swallowed = True  # as _note_swallowed notes it
        raise RuntimeError("no compiled object yet for <Library '_pyramid_blocks'>")
    monkeypatch.setattr(cli_module, "_swallowed", False)
    monkeypatch.setattr(runner, "run_into", broken_compile)
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o")
    assert rc == 130 and "nothing was written" in msg and "internal error" not in msg, msg
    monkeypatch.setattr(cli_module, "_swallowed", False)  # without an interrupt it stays a bug, exit 1
    monkeypatch.setattr(runner, "run_into", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("a bug")))
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o2")
    assert rc == 1 and "internal error RuntimeError: a bug" in msg, msg


def test_an_interrupted_run_leaves_without_the_interpreters_shutdown():
    """leave(130) ends the process at once (the shutdown's destructors can trip over state an
    interrupt cut short: a double free, a signal death); any other status exits normally."""
    code = ("import atexit; from core.__main__ import leave; "
            "atexit.register(lambda: print('shutdown ran', flush=True)); print('done', flush=True); leave({})")
    for status, shutdown in ((130, False), (0, True), (2, True)):
        r = subprocess.run([sys.executable, "-c", code.format(status)], capture_output=True, text=True, cwd=ROOT,
                           timeout=60)
        assert r.returncode == status and r.stdout.startswith("done"), (r.returncode, r.stdout, r.stderr)
        assert ("shutdown ran" in r.stdout) == shutdown, r.stdout


def test_an_interrupt_swallowed_by_native_code_stops_the_run_at_its_next_checkpoint(tmp_path, monkeypatch, capsys):
    """A KeyboardInterrupt raised inside a callback from native code (where Numba's LLVM calls
    Python while it compiles) cannot leave the callback: Python would print "Exception ignored"
    with a traceback and go on. core/__main__.py notes it silently and the run stops at its next
    checkpoint (a kernel compile or a frame), exit 130 with nothing written."""
    script = tmp_path / "swallow.py"
    script.write_text(
        "import ctypes, ctypes.util\n"
        "from core.__main__ import install_interrupts, interrupt_checkpoint\n"
        "install_interrupts()\n"
        "libc = ctypes.CDLL(ctypes.util.find_library('c'))\n"
        "CMP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p)\n"
        "def cmp(a, b):\n"
        "    raise KeyboardInterrupt  # as the signal handler does, inside the native call\n"
        "arr = (ctypes.c_int * 4)(3, 1, 2, 0)\n"
        "libc.qsort(arr, 4, ctypes.sizeof(ctypes.c_int), CMP(cmp))\n"
        "try:\n"
        "    interrupt_checkpoint()\n"
        "    print('not interrupted')\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted')\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.stdout.strip() == "interrupted", r.stdout + r.stderr
    assert "Traceback" not in r.stderr and "Exception ignored" not in r.stderr, r.stderr
    # in a run: the first checkpoint after it stops the run, nothing is written
    import core.__main__ as cli_module
    inputs = _frames(tmp_path / "in", 2)
    monkeypatch.setattr(cli_module, "_swallowed", True)
    rc, msg = _main(capsys, *inputs, "--out", tmp_path / "o")
    assert rc == 130 and "nothing was written" in msg and _listing(tmp_path / "o") in (None, [])


def test_a_folder_at_an_output_name_is_refused_before_any_work(tmp_path):
    """A folder where frame 2's report goes: refused before anything runs (a rename onto it would
    fail after frame 1 was published, leaving frame 2's .exr without its .json)."""
    inputs = _frames(tmp_path / "in", 3)
    out = tmp_path / "o"
    (out / "frame_0002.sssr.json").mkdir(parents=True)
    r = _run(*inputs, "--out", out)
    msg = _one_sentence(r.stderr)
    assert r.returncode == 1 and "frame_0002.sssr.json is a folder" in msg, msg
    assert _listing(out) == ["frame_0002.sssr.json"]


@pytest.mark.parametrize("key, value", [
    ("sssrFrame", "abc"), ("worldToCamera", "not a matrix"), ("worldToCamera", np.eye(3, dtype=np.float32)),
    ("sssrClipRange", "near"), ("sssrWorldColor", "blue"), ("sssrDenoise", "yes"), ("sssrResolution", (1.5, 2.0)),
])
def test_header_attributes_of_the_wrong_type_are_input_errors(tmp_path, capsys, key, value):
    """core run and core info: exit 1 (a failed job, core/errors.py) with one sentence naming the file
    and the attribute, before any work: not an internal error."""
    cam = look_at_camera((0, -10, 2), (0, 0, 1), width=20, height=12)
    (tmp_path / "in").mkdir()
    bad = write_blender_like_exr(tmp_path / "in" / "frame_0001.exr", blender_like_passes(12, 20), cam,
                                 extra_header={key: value})
    for args in (["run", str(bad), "--out", str(tmp_path / "o"), "--quiet"], ["info", str(bad)]):
        rc = cli.main(args)
        msg = _one_sentence(capsys.readouterr().err)
        assert rc == 1 and str(bad) in msg and f"header attribute {key}" in msg, (args[0], msg)
        assert "internal error" not in msg
    assert not (tmp_path / "o").exists()


def test_a_reader_that_stops_reading_does_not_stop_core_run(tmp_path):
    inputs = _frames(tmp_path / "in", 2)
    out = tmp_path / "o"
    proc = _run(*inputs, "--out", out, wait=False)
    first = proc.stdout.readline()
    proc.stdout.close()  # `| head -1`
    err = proc.stderr.read()
    proc.wait(timeout=HANG_GUARD_S)
    assert first and proc.returncode == 0 and "Broken pipe" not in err and "Exception ignored" not in err, err
    assert _listing(out) == ["frame_0001.sssr.exr", "frame_0001.sssr.json", "frame_0002.sssr.exr",
                             "frame_0002.sssr.json"]


def test_a_failed_run_into_an_existing_folder_keeps_the_folder(tmp_path):
    good, bad = _frames(tmp_path / "in", 2)
    bad.write_bytes(bad.read_bytes()[:-200])
    out = tmp_path / "o"
    out.mkdir()
    r = _run(good, bad, "--out", out)
    assert r.returncode == 1 and _listing(out) == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() != 0, reason="needs root to mount a file system")
def test_a_read_only_file_system_reads_as_read_only_not_permission_denied(tmp_path):
    inputs = _frames(tmp_path / "in", 1)
    disk = tmp_path / "ro"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(disk)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        r = _run(*inputs, "--out", disk / "o")
    finally:
        subprocess.run(["umount", "-l", str(disk)])
    msg = _one_sentence(r.stderr)
    assert r.returncode == 1 and "read-only file system" in msg and "permission denied" not in msg, msg
