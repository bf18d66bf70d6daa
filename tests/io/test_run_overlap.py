"""core/runner.py run_into's overlap: the next input read while a frame runs, results written by
writer threads while later frames run. The files and the progress calls are those of the plain loop;
a bad input, a failing write and an exception from progress stop the run in frame order, with no
thread left writing when run_into returns."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from core import runner
from core.config import SSSRConfig
from core.errors import SSSRInputError, SSSROutputError
from core.io.camera import look_at_camera
from core.io.exr import read_channels
from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr

CFG = SSSRConfig()


def _inputs(folder, n=5, w=20, h=12):
    cam = look_at_camera((0, -10, 2), (0, 0, 1), width=w, height=h)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_blender_like_exr(folder / f"frame_{i + 1:04d}.exr", blender_like_passes(h, w, seed=i), cam,
                                   frame=i + 1) for i in range(n)]


def _stable(report: dict) -> dict:
    """The report without what depends on timing or the run's folder."""
    out = {}
    for k, v in report.items():
        if k in ("total_ms", "kernel_warmup_s", "output", "ms") or k.endswith(("_ms", "seconds")):
            continue
        out[k] = _stable(v) if isinstance(v, dict) else v
    return out


@pytest.fixture(autouse=True)
def _two_writers(monkeypatch):
    """Read ahead and two writer threads whatever the machine's cores and memory, so the overlap's
    paths run here."""
    monkeypatch.setattr(runner, "overlap_plan", lambda w, h, v=1: (True, 2))


def _writers_alive() -> list:
    return [t.name for t in threading.enumerate() if t.name.startswith(("sssr-write", "sssr-read"))]


def test_overlap_writes_what_the_plain_loop_writes_in_frame_order(tmp_path):
    paths = _inputs(tmp_path / "in", 5)
    seen = {}
    for overlap in (False, True):
        out = tmp_path / f"out_{overlap}"
        calls = []

        def progress(i, n, rep):
            # frame i's files are complete when it is reported, and reported in order
            exr, js = runner.output_paths(out, paths[i])
            assert exr.is_file() and js.is_file()
            calls.append((i, n, rep["frame"]))
        runner.run_into(paths, out, CFG, progress=progress, overlap=overlap)
        assert calls == [(i, 5, i + 1) for i in range(5)]
        assert not _writers_alive()
        seen[overlap] = out
    for p in paths:
        a_exr, a_js = runner.output_paths(seen[False], p)
        b_exr, b_js = runner.output_paths(seen[True], p)
        a, b = read_channels(a_exr)[0], read_channels(b_exr)[0]
        assert a.keys() == b.keys() and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a)
        assert _stable(json.loads(a_js.read_text())) == _stable(json.loads(b_js.read_text()))


def test_a_bad_input_stops_after_the_frames_before_it(tmp_path):
    paths = _inputs(tmp_path / "in", 5)
    paths[2].write_bytes(paths[2].read_bytes()[:400])  # frame 3 truncated: read ahead while frame 2 runs
    out = tmp_path / "out"
    calls = []
    with pytest.raises(SSSRInputError):
        runner.run_into(paths, out, CFG, progress=lambda i, n, rep: calls.append(i))
    assert calls == [0, 1]
    assert all(runner.output_paths(out, p)[0].is_file() for p in paths[:2])
    assert not any(runner.output_paths(out, p)[0].exists() for p in paths[2:])
    assert not _writers_alive()


def test_a_failing_write_stops_the_run_and_no_later_write_starts(tmp_path, monkeypatch):
    paths = _inputs(tmp_path / "in", 6)
    real = runner.write_layers
    started = []

    def write(path, *a, **k):
        started.append(path.name)
        if path.name.startswith("frame_0002"):
            raise OSError(28, "No space left on device", str(path))
        return real(path, *a, **k)
    monkeypatch.setattr(runner, "write_layers", write)
    calls = []
    with pytest.raises(SSSROutputError, match="disk is full|space"):
        runner.run_into(paths, tmp_path / "out", CFG, progress=lambda i, n, rep: calls.append(i))
    assert calls == [0]
    # frames 1 and 2, and at most the one frame the second writer had started beside frame 2
    assert started[:2] == ["frame_0001.sssr.exr", "frame_0002.sssr.exr"] or set(started[:2]) == {
        "frame_0001.sssr.exr", "frame_0002.sssr.exr"}
    assert len(started) <= 3
    assert not _writers_alive()


def test_an_exception_from_progress_stops_the_run_with_nothing_writing(tmp_path):
    """The add-on's job raises from its progress callback to cancel: the run stops there, and the
    writes already under way end before run_into raises (the job then removes its work folder)."""
    paths = _inputs(tmp_path / "in", 6)

    class Cancelled(Exception):
        pass

    def progress(i, n, rep):
        if i == 1:
            raise Cancelled()
    out = tmp_path / "out"
    with pytest.raises(Cancelled):
        runner.run_into(paths, out, CFG, progress=progress)
    assert not _writers_alive()
    names = sorted(p.name for p in out.iterdir())
    assert all(not n.endswith(".tmp.exr") for n in names), names  # no file left half-written
    assert "frame_0001.sssr.exr" in names and "frame_0002.sssr.exr" in names
    assert "frame_0006.sssr.exr" not in names


def test_overlap_plan_falls_back_to_the_plain_loop_without_the_memory(monkeypatch):
    monkeypatch.undo()  # the real plan
    px = 1920 * 1080
    monkeypatch.setattr(runner, "available_memory", lambda: (runner.PEAK_BYTES_PER_PIXEL
                                                             + runner.READ_AHEAD_BYTES_PER_PIXEL) * px)
    assert runner.overlap_plan(1920, 1080) == (False, 0)
    monkeypatch.setattr(runner, "available_memory", lambda: 64 * 2**30)
    monkeypatch.setattr(runner.os, "cpu_count", lambda: 16)
    assert runner.overlap_plan(1920, 1080) == (True, 4)
    monkeypatch.setattr(runner.os, "cpu_count", lambda: 2)
    assert runner.overlap_plan(1920, 1080) == (True, 1)
    monkeypatch.setattr(runner, "available_memory", lambda: (runner.PEAK_BYTES_PER_PIXEL
                                                             + runner.READ_AHEAD_BYTES_PER_PIXEL
                                                             + 2 * runner.OUTPUT_BYTES_PER_PIXEL) * px)
    monkeypatch.setattr(runner.os, "cpu_count", lambda: 64)
    assert runner.overlap_plan(1920, 1080) == (True, 2)  # two results' worth of memory: two writers
