"""Fault injection for the command-line batch (`python -m sssr_addon.batch`): bounded jobs, bad
command lines exit 2 before Blender renders anything, a folder in use is refused, and SIGINT/SIGTERM
stop the job within seconds in every phase, a Cycles render included, leaving finished frames
complete and no temporaries; a resume then gives exactly the uninterrupted run's files.
"""
from __future__ import annotations

import random
import signal
import subprocess
import time

import numpy as np
import pytest

from sssr_addon import batch as batchmod
from sssr_addon.interrupts import GRACE_S
from tests.support import HANG_GUARD_S, ROOT
from tests.support.batch_runs import PY, batch, read_exr, subprocess_env, visible_files

pytestmark = pytest.mark.faults
DEMO = ROOT / "demo.blend"
# big enough that a frame's Cycles render takes seconds, so a signal lands inside one
SLOW_ARGS = ["--frames", "1-3", "--resolution", "160x90", "--samples", "128", "--preset", "fast"]


def _one_sentence(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip() and not ln.startswith(("WARN", "Warning"))]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


# -- bounded jobs, exit 2 for a bad command line (no Blender needed) ----------------------------

def test_frame_lists_are_bounded_and_counted_before_they_are_built():
    assert batchmod.parse_frames("1-3,2-5,9") == [1, 2, 3, 4, 5, 9]
    assert batchmod.parse_frames("-2..1") == [-2, -1, 0, 1]
    assert batchmod.parse_frames("1-10x3,4") == [1, 4, 7, 10]
    assert batchmod.parse_frames("1-24:12") == [1, 13]
    with pytest.raises(batchmod.UsageError, match="step"):
        batchmod.parse_frames("1-10x0")
    t = time.perf_counter()
    with pytest.raises(batchmod.UsageError, match="asks for 1,000,000 frames, more than the limit of 10,000"):
        batchmod.parse_frames("1-1000000")
    with pytest.raises(batchmod.UsageError, match="outside Blender's frame range"):
        batchmod.parse_frames("1-1000000000")
    with pytest.raises(batchmod.UsageError, match="outside Blender's frame range"):
        batchmod.parse_frames("9" * 40)
    assert time.perf_counter() - t < 1.0  # nothing was enumerated
    assert len(batchmod.parse_frames("1-20000", max_frames=20000)) == 20000


@pytest.mark.parametrize("args, words", [
    (["--frames", "1-1000000"], "--max-frames"),
    (["--frames", "1-1000000000"], "outside Blender's frame range"),
    (["--preset", "nope"], "Unknown preset 'nope'"),
    (["--set", "samples_per_quad=3"], "samples_per_quad"),
    (["--set", "max_traversal_iterations=many"], "needs an integer"),
    (["--max-frames", "0"], "--max-frames"),
    (["--resolution", "100000x100000"], "at most 65536 per side"),
    (["--frames", "1,1000000"], "span 1,000,000 frames (1 to 1000000)"),
    (["--samples", "99999999999"], "Cycles renders 1 to 16,777,216 samples"),
    (["--samples", "-3"], "Cycles renders 1 to 16,777,216 samples"),
])
def test_bad_command_lines_exit_2_before_blender_loads(tmp_path, args, words):
    out = tmp_path / "o"
    r = subprocess.run([PY, "-m", "sssr_addon.batch", str(DEMO), "--out", str(out), *args], cwd=ROOT,
                       capture_output=True, text=True, env=subprocess_env(), timeout=HANG_GUARD_S)
    assert r.returncode == 2 and words in _one_sentence(r.stderr)
    assert "Read blend" not in r.stdout + r.stderr and not out.exists()


@pytest.mark.blender
def test_too_small_a_percentage_is_refused_before_cycles(tmp_path):
    out = tmp_path / "o"
    r = batch(DEMO, out, args=["--resolution", "1%", "--frames", "1"])
    assert r.returncode == 2 and "too small" in _one_sentence(r.stderr)
    assert "rendering passes" not in r.stdout and not out.exists()


def test_output_path_under_a_file_is_refused_before_blender_loads(tmp_path):
    (tmp_path / "f").write_text("user data")
    r = batch(DEMO, tmp_path / "f" / "o")
    assert r.returncode == 1 and "which is a file" in _one_sentence(r.stderr)
    assert "Read blend" not in r.stdout + r.stderr


# -- signals and concurrent jobs (real Cycles renders) -----------------------------------------

def _claimed(folder):
    """Whether a job has claimed frames in `folder` (sssr_addon/job.py): it is past its set-up."""
    return folder.is_dir() and any(folder.glob(".sssr-claim.*.json"))


def _wait_for(proc, predicate, what):
    deadline = time.time() + HANG_GUARD_S
    while not predicate() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert predicate(), f"{what} never happened: " + (proc.communicate()[1] if proc.poll() is not None else "")


def _signal_and_time(proc, sig):
    t = time.perf_counter()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=HANG_GUARD_S)
    return time.perf_counter() - t, err


@pytest.mark.blender
def test_signal_during_cycles_render_stops_within_seconds_and_resume_is_identical(tmp_path):
    ref = tmp_path / "ref"
    r = batch(DEMO, ref, args=SLOW_ARGS)
    assert r.returncode == 0, r.stderr
    rng = random.Random(20261220)
    run = tmp_path / "run"
    interrupted = 0
    for k, sig in enumerate((signal.SIGTERM, signal.SIGINT, signal.SIGTERM)):
        proc = batch(DEMO, run, args=SLOW_ARGS, wait=False)
        passes = run / "passes"
        # first round: inside the first render; later rounds: a random moment after start-up
        deadline = time.time() + HANG_GUARD_S
        while not _claimed(run) and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        time.sleep(0.5 if k == 0 else rng.uniform(0.2, 5.0))
        if proc.poll() is not None:  # an earlier round left little to do: this one finished
            assert proc.returncode == 0, proc.communicate()[1]
            break
        seconds, err = _signal_and_time(proc, sig)
        assert proc.returncode in (0, 130), err
        if proc.returncode == 130:
            interrupted += 1
            assert seconds < GRACE_S + 3.0, f"took {seconds:.1f} s to stop"
            assert "interrupted" in err and "Traceback" not in err, err
        hidden = [p.name for p in run.rglob("*") if p.name.startswith(".")]
        assert hidden == [], f"temporaries or lock left: {hidden}"
        for p in visible_files(passes):  # every pass EXR that exists is complete
            assert read_exr(p), p
    assert interrupted >= 1, "no round was interrupted"
    r = batch(DEMO, run, args=SLOW_ARGS)
    assert r.returncode == 0, r.stderr
    assert [p.relative_to(run) for p in visible_files(run) if p.name != "batch-report.json"] == \
        [p.relative_to(ref) for p in visible_files(ref) if p.name != "batch-report.json"]
    for f in (1, 2, 3):
        a, b = read_exr(ref / f"frame_{f:04d}.sssr.exr"), read_exr(run / f"frame_{f:04d}.sssr.exr")
        assert a.keys() == b.keys()
        for c in a:
            assert np.array_equal(a[c], b[c], equal_nan=True), f"frame {f} {c} differs after resume"


@pytest.mark.blender
def test_second_job_into_a_folder_in_use_refuses_naming_the_first(tmp_path):
    out = tmp_path / "o"
    first = batch(DEMO, out, args=SLOW_ARGS, wait=False)
    _wait_for(first, lambda: _claimed(out), "the first job claiming its frames")
    second = batch(DEMO, out, args=SLOW_ARGS)
    assert second.returncode == 1
    assert f"in use by process {first.pid}" in _one_sentence(second.stderr)
    seconds, err = _signal_and_time(first, signal.SIGTERM)
    assert first.returncode == 130 and seconds < GRACE_S + 3.0, err


@pytest.mark.blender
def test_a_size_beyond_memory_is_refused_before_cycles(tmp_path):
    out = tmp_path / "o"
    r = batch(DEMO, out, args=["--resolution", "60000x60000", "--frames", "1"])
    msg = _one_sentence(r.stderr)
    assert r.returncode == 1 and "60000x60000" in msg and "GiB" in msg, msg
    assert "rendering passes" not in r.stdout and not out.exists()


@pytest.mark.parametrize("exc, words", [
    (MemoryError(), "out of memory"),
    (OSError(28, "No space left on device", "/x/frame_0001.sssr.exr"), "the disk is full"),
    (PermissionError(13, "Permission denied", "/x/passes"), "permission denied"),
])
def test_environment_errors_are_one_sentence_not_internal_errors(monkeypatch, capsys, exc, words):
    """The batch's answer to what the environment throws mid-job: the user's problem in one
    sentence (exit 1), not 'internal error'."""
    from sssr_addon.interrupts import InterruptGuard

    def fail(args, guard):
        raise exc
    monkeypatch.setattr(batchmod, "run", fail)
    args = batchmod.build_parser().parse_args(["x.blend", "--out", "/x"])
    rc = batchmod._main(args, InterruptGuard("interrupted"))
    msg = _one_sentence(capsys.readouterr().err)
    assert rc == 1 and words in msg and "internal error" not in msg, msg


def test_an_error_after_an_interrupt_reads_as_the_interrupt(tmp_path, monkeypatch, capsys):
    """An interrupt raised inside a callback from native code (Numba's compile) is swallowed there
    and breaks what follows ("no compiled object yet"): that error is the interrupt's, exit 130
    with the interrupted message, not an internal error. Without a signal it stays a bug (exit 1)."""
    import signal as signal_module

    def broken(args, guard):
        guard.signum = signal_module.SIGINT  # as the guard's handler records it
        raise RuntimeError("no compiled object yet for <Library '_pyramid_blocks'>")
    monkeypatch.setattr(batchmod, "run", broken)
    argv = ["scene.blend", "--out", str(tmp_path / "o")]
    assert batchmod.main(argv) == 130
    err = capsys.readouterr().err
    assert batchmod.INTERRUPTED_MESSAGE in err and "internal error" not in err, err
    monkeypatch.setattr(batchmod, "run", lambda args, guard: (_ for _ in ()).throw(RuntimeError("a bug")))
    assert batchmod.main(argv) == 1
    assert "internal error RuntimeError: a bug" in capsys.readouterr().err


EARLY_ARGS = ["--frames", "1-6", "--resolution", "64x36", "--samples", "4"]  # tiny frames: start-up dominates


def _early_interrupt(out, delay):
    """Start the tiny batch into `out`, SIGINT it after `delay` s: (seconds to stop, stderr, whether
    it had claimed frames when the signal went)."""
    proc = batch(DEMO, out, args=EARLY_ARGS, wait=False)
    time.sleep(delay)
    claimed = _claimed(out)
    seconds, err = _signal_and_time(proc, signal.SIGINT)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert err.strip().splitlines()[-1] == batchmod.INTERRUPTED_MESSAGE, err
    assert seconds < GRACE_S + 3.0, f"took {seconds:.1f} s to stop"
    return claimed


@pytest.mark.blender
def test_an_interrupt_while_the_batch_starts_ends_it_at_once(tmp_path):
    """SIGINT while the batch starts (argument parsing, the bpy import, the scene's load, before it
    claims frames): exit 130 with the interrupted message, nothing rendered, and no traceback from
    the interpreter's shutdown ("Exception ignored in ObjectRef.__del__"): an interrupted batch
    leaves with os._exit. The moments are fractions of this machine's start-up time, measured by a
    first run interrupted as it claims; a signal that drift lets land after the claim is held to
    what every phase keeps: finished frames complete, no temporaries."""
    first = tmp_path / "first"
    proc = batch(DEMO, first, args=EARLY_ARGS, wait=False)
    t0 = time.perf_counter()
    _wait_for(proc, lambda: _claimed(first), "the batch claiming its frames")
    start_up = time.perf_counter() - t0
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode in (0, 130)
    early = 0
    for k, fraction in enumerate((0.15, 0.4, 0.7)):
        out = tmp_path / f"o{k}"
        claimed = _early_interrupt(out, fraction * start_up)
        hidden = [p.name for p in out.rglob("*") if p.name.startswith(".")] if out.exists() else []
        assert hidden == [], f"temporaries or lock left: {hidden}"
        rendered = sorted(out.rglob("frame_*.exr")) if out.exists() else []
        if not claimed:
            early += 1
            assert rendered == [], f"interrupted before its claim at {fraction:.0%} of start-up, yet rendered {rendered}"
        for p in rendered:
            assert read_exr(p), p
    assert early >= 1, f"no signal landed inside the start-up ({start_up:.2f} s)"


@pytest.mark.blender
def test_a_folder_at_an_output_name_is_refused_before_cycles(tmp_path):
    out = tmp_path / "o"
    (out / "frame_0002.sssr.json").mkdir(parents=True)
    r = batch(DEMO, out)
    msg = _one_sentence(r.stderr)
    assert r.returncode == 1 and "frame_0002.sssr.json is a folder" in msg, msg
    assert "rendering passes" not in r.stdout and not list(out.glob("frame_*.sssr.exr"))


def test_the_operators_jobs_are_bounded_as_the_batch_is(tmp_path):
    """The span the planner walks and the sample count are the job's checks (the operators build a
    Job without the batch's command line), made before the scene is touched."""
    jobmod = pytest.importorskip("sssr_addon.job")
    for frames, samples, words in (([1, 1_000_000], None, "span 1,000,000 frames"),
                                   ([1, 2], 10 ** 11, "Cycles renders 1 to")):
        job = jobmod.Job(None, jobmod.JobSettings(frames=frames, out_dir=tmp_path / "o", samples=samples))
        with pytest.raises(jobmod.JobError, match=words):
            job.prepare()
    assert not (tmp_path / "o").exists()


@pytest.mark.blender
def test_a_reader_that_stops_reading_does_not_stop_the_job(tmp_path):
    """`python -m sssr_addon.batch ... | head -1`: the job finishes (exit 0, every frame) without
    its progress lines, instead of failing with "Broken pipe"."""
    out = tmp_path / "o"
    proc = batch(DEMO, out, wait=False)
    first = proc.stdout.readline()
    proc.stdout.close()  # what head does after its line
    err = proc.stderr.read()
    proc.wait(timeout=HANG_GUARD_S)
    assert first and proc.returncode == 0, err
    assert "Broken pipe" not in err and "Traceback" not in err and "Exception ignored" not in err, err
    assert all((out / f"frame_{f:04d}.sssr.json").is_file() for f in (1, 2, 3))
