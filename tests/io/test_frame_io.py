"""Core frame I/O: reading the add-on's multilayer EXR, bad input, sanitising, atomic writes, CLI."""
import json
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

from core.io import exr
from core.io.camera import look_at_camera
from core.config import SKY_DEPTH, SSSRConfig, preset
from core.errors import SSSRConfigError, SSSRInputError
from core.io.frame import Frame, info, read_frame
from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr

from tests.support import HANG_GUARD_S, ROOT


def test_roundtrip_reads_every_pass_with_conventions(tmp_path):
    passes = blender_like_passes(12, 20)
    cam = look_at_camera((1, -8, 3), (0, 0, 0.5), width=20, height=12)
    p = write_blender_like_exr(tmp_path / "f.exr", passes, cam, frame=7)
    f = read_frame(p)
    assert (f.width, f.height, f.frame_number) == (20, 12, 7)
    np.testing.assert_allclose(f.depth, passes["Depth"][1][..., 0], rtol=1e-6)
    np.testing.assert_allclose(f.roughness, passes["Roughness"][1][..., 0], rtol=1e-6)
    np.testing.assert_allclose(f.radiance, passes["Combined"][1][..., :3], rtol=1e-6)
    np.testing.assert_allclose(f.glossy_indirect, passes["Glossy Indirect"][1], rtol=1e-6)
    vec = passes["Vector"][1]
    # Blender's Vector X,Y = previous - current with raster y up; ours is y down.
    np.testing.assert_allclose(f.motion[..., 0], vec[..., 0], rtol=1e-6)
    np.testing.assert_allclose(f.motion[..., 1], -vec[..., 1], rtol=1e-6)
    np.testing.assert_allclose(f.camera.world_to_ndc, cam.world_to_ndc, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(f.environment, [0.1, 0.2, 0.4], rtol=1e-6)
    assert f.sanitized == {}


def test_static_file_has_no_motion(tmp_path):
    p = write_blender_like_exr(tmp_path / "f.exr", blender_like_passes(moving=False))
    assert read_frame(p).motion is None
    with pytest.raises(SSSRInputError, match="Vector"):
        read_frame(p, require_motion=True)


def test_camera_from_header_projects_back_to_pixel(tmp_path):
    cam = look_at_camera((3, -9, 2.5), (0, 0, 0.8), width=32, height=18)
    p = write_blender_like_exr(tmp_path / "f.exr", blender_like_passes(18, 32), cam)
    f = read_frame(p)
    px, py = 10.5, 4.5
    v = f.camera.unproject(px, py, 7.0)
    qx, qy, d = f.camera.view_to_pixel(v)
    assert abs(qx - px) < 1e-4 and abs(qy - py) < 1e-4 and abs(d - 7.0) < 1e-5
    w = f.camera.view_to_world(v)
    qx, qy, d = f.camera.world_to_pixel(w)
    assert abs(qx - px) < 1e-4 and abs(qy - py) < 1e-4


@pytest.mark.parametrize("missing,needle", [("Roughness", "Roughness AOV"), ("Depth", "Data > Z"),
                                            ("Normal", "Normal")])
def test_missing_pass_names_it_and_how_to_enable(tmp_path, missing, needle):
    passes = blender_like_passes()
    del passes[missing]
    p = write_blender_like_exr(tmp_path / "f.exr", passes)
    with pytest.raises(SSSRInputError) as e:
        read_frame(p)
    msg = str(e.value)
    assert str(p) in msg and missing in msg and needle in msg


def test_not_an_exr(tmp_path):
    p = tmp_path / "notes.exr"
    p.write_text("hello")
    with pytest.raises(SSSRInputError, match="not an OpenEXR file"):
        read_frame(p)


def test_truncated_exr(tmp_path):
    p = write_blender_like_exr(tmp_path / "f.exr", blender_like_passes(40, 60))
    data = p.read_bytes()
    t = tmp_path / "cut.exr"
    t.write_bytes(data[: len(data) // 2])
    with pytest.raises(SSSRInputError) as e:
        read_frame(t)
    assert str(t) in str(e.value) and "truncated" in str(e.value)


def test_mismatched_part_sizes(tmp_path):
    p = write_blender_like_exr(tmp_path / "f.exr", blender_like_passes(12, 20), sizes={"Normal": (6, 10)})
    with pytest.raises(SSSRInputError, match="different sizes"):
        read_frame(p)


def test_nonfinite_values_are_counted_replaced_and_reported(tmp_path):
    passes = blender_like_passes(12, 20)
    passes["Depth"][1][0, 0, 0] = np.nan
    passes["Depth"][1][0, 1, 0] = np.inf
    passes["Combined"][1][1, 1, 0] = np.nan
    passes["Combined"][1][1, 2, 1] = np.inf
    passes["Normal"][1][2, 2] = (np.nan, 0, 1)
    passes["Roughness"][1][3, 3, 0] = np.nan
    passes["Vector"][1][4, 4, 0] = np.inf
    p = write_blender_like_exr(tmp_path / "f.exr", passes)
    inf = info(p)
    assert inf["nonfinite"]["depth"] == 2 and inf["nonfinite"]["combined"] == 2
    assert inf["nonfinite"]["normal"] == 1 and inf["nonfinite"]["vector"] == 1
    f = read_frame(p, radiance_clamp=100.0)
    assert f.sky[0, 0] and f.sky[0, 1] and f.depth[0, 0] == np.float32(SKY_DEPTH)
    assert f.radiance[1, 1, 0] == 0 and f.radiance[1, 2, 1] == 100.0
    assert np.all(f.normal[2, 2] == 0) and not f.reflective[2, 2]
    assert f.roughness[3, 3] == 1.0
    assert f.motion[4, 4, 0] >= 1e8  # off screen: history rejected
    for arr in (f.depth, f.normal, f.roughness, f.radiance, f.motion):
        assert np.all(np.isfinite(arr))
    assert f.sanitized["depth"]["nonfinite"] == 2 and f.sanitized["combined"]["nonfinite"] == 2


def test_info_reports_camera_and_passes(tmp_path):
    p = write_blender_like_exr(tmp_path / "f.exr", blender_like_passes(), frame=3)
    inf = info(p)
    assert inf["width"] == 20 and inf["height"] == 12 and inf["frame"] == 3
    assert set(inf["passes"]) >= {"combined", "depth", "normal", "roughness", "vector", "glossy_indirect"}
    assert len(inf["camera"]["worldToNDC"]) == 4 and inf["missing_required"] == []


def test_write_layers_atomic_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "out" / "r.exr"

    def boom(self, path):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(OpenEXR.File, "write", boom)
    with pytest.raises(RuntimeError):
        exr.write_layers(target, {"Reflection": np.zeros((4, 4, 3), np.float32)})
    assert list((tmp_path / "out").iterdir()) == []  # neither the target nor a temp file


def test_write_layers_roundtrip_and_half_clamp(tmp_path):
    a = np.full((3, 5, 3), 1e6, np.float32)
    exr.write_layers(tmp_path / "r.exr", {"Reflection": a, "Mask": np.ones((3, 5), np.float32)}, half=("Reflection",))
    ch, _ = exr.read_channels(tmp_path / "r.exr")
    assert np.all(np.isfinite(ch["Reflection.R"])) and ch["Reflection.R"].max() == np.float16(65504)
    assert ch["Mask.V"].dtype == np.float32
    assert [x.name for x in tmp_path.iterdir()] == ["r.exr"]


def test_frame_rejects_camera_size_mismatch():
    cam = look_at_camera((0, -5, 1), (0, 0, 0), width=8, height=4)
    with pytest.raises(SSSRInputError, match="camera is for 8x4"):
        Frame.from_arrays(depth=np.ones((5, 8)), normal=np.zeros((5, 8, 3)), roughness=np.zeros((5, 8)),
                          radiance=np.zeros((5, 8, 3)), camera=cam)


def test_config_overrides_and_errors():
    c = SSSRConfig().with_overrides(samples_per_quad="4", blur_enabled="off", depth_thickness="0.2")
    assert c.samples_per_quad == 4 and c.blur_enabled is False and c.depth_thickness == 0.2
    with pytest.raises(SSSRConfigError, match="one of"):
        SSSRConfig(samples_per_quad=3)
    with pytest.raises(SSSRConfigError, match="outside its range"):
        SSSRConfig().with_overrides(roughness_threshold="1.5")
    with pytest.raises(SSSRConfigError, match="outside its range"):
        SSSRConfig(depth_thickness=float("nan"))
    with pytest.raises(SSSRConfigError, match="Unknown setting"):
        SSSRConfig().with_overrides(nope="1")
    with pytest.raises(SSSRConfigError, match="needs an integer, got .many."):
        SSSRConfig().with_overrides(max_traversal_iterations="many")
    for name in ("fast", "balanced", "high", "reference"):
        assert isinstance(preset(name), SSSRConfig)


def _cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "core", *args], cwd=cwd, capture_output=True, text=True, timeout=HANG_GUARD_S)


def test_cli_info_prints_json(tmp_path):
    p = write_blender_like_exr(tmp_path / "f.exr", blender_like_passes())
    r = _cli("info", str(p))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["width"] == 20


def test_cli_bad_input_is_one_sentence_no_traceback(tmp_path):
    p = tmp_path / "bad.exr"
    p.write_bytes(b"\x00" * 100)
    r = _cli("run", str(p), "--out", str(tmp_path / "o"))
    assert r.returncode == 1
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert str(p) in r.stderr
    assert not (tmp_path / "o").exists() or list((tmp_path / "o").iterdir()) == []
    r = _cli("run", str(p), "--out", str(tmp_path / "o"), "--set", "samples_per_quad=3")
    assert r.returncode == 2 and "samples_per_quad" in r.stderr and "Traceback" not in r.stderr


def test_cli_run_writes_results_and_reports(tmp_path):
    cam = look_at_camera((0, -10, 2), (0, 0, 1), width=20, height=12)
    paths = [write_blender_like_exr(tmp_path / f"frame_{i:04d}.exr", blender_like_passes(12, 20, seed=i), cam, frame=i)
             for i in (1, 2)]
    out = tmp_path / "out"
    r = _cli("run", *map(str, paths), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "kernels ready in" in r.stdout
    for i in (1, 2):
        rep = json.loads((out / f"frame_{i:04d}.sssr.json").read_text())
        assert rep["frame"] == i and set(rep["stages"]) >= {"classify", "intersect", "temporal", "composite"}
        assert (rep["kernel_warmup_s"] > 0) == (i == 1)  # the one-time JIT warm-up is reported once
        ch, hdr = exr.read_channels(out / f"frame_{i:04d}.sssr.exr")
        assert {"Reflection.R", "Composite.R", "TileClass.V", "RaysPerPixel.V"} <= set(ch)
        assert all(np.all(np.isfinite(c)) for c in ch.values())
        assert "worldToNDC" in hdr
    assert sorted(x.name for x in out.iterdir()) == ["frame_0001.sssr.exr", "frame_0001.sssr.json",
                                                     "frame_0002.sssr.exr", "frame_0002.sssr.json"]
    r = _cli("run", str(paths[1]), str(paths[0]), "--out", str(tmp_path / "o2"))
    assert r.returncode == 1 and "increasing order" in r.stderr and "Traceback" not in r.stderr


def test_cli_run_without_debug_layers_writes_the_finished_layers_alone(tmp_path):
    """--set debug_layers=false: each result EXR holds Reflection and Composite only, the same
    values as a default run's (frame 2 on its own history), and is smaller."""
    cam = look_at_camera((0, -10, 2), (0, 0, 1), width=20, height=12)
    paths = [str(write_blender_like_exr(tmp_path / f"frame_{i:04d}.exr", blender_like_passes(12, 20, seed=i), cam,
                                        frame=i)) for i in (1, 2)]
    full, lean = tmp_path / "full", tmp_path / "lean"
    assert _cli("run", *paths, "--out", str(full)).returncode == 0
    r = _cli("run", *paths, "--out", str(lean), "--set", "debug_layers=false")
    assert r.returncode == 0, r.stderr
    for i in (1, 2):
        name = f"frame_{i:04d}.sssr.exr"
        a, _ = exr.read_channels(full / name)
        b, _ = exr.read_channels(lean / name)
        assert {c.split(".")[0] for c in b} == {"Reflection", "Composite"}
        assert {"TileClass", "Confidence", "HitDistance"} <= {c.split(".")[0] for c in a}
        for c in b:
            np.testing.assert_array_equal(a[c], b[c])
        assert (lean / name).stat().st_size < (full / name).stat().st_size
        assert json.loads((lean / f"frame_{i:04d}.sssr.json").read_text())["config"]["debug_layers"] is False


def test_pass_through_layers_reach_the_result_unchanged(tmp_path):
    """Layers the header names in sssrPassThrough (the scene's AOVs and light groups) are read from
    the SSSR view layer and written into the result as they are, NaN included (the report counts it)."""
    from core.io.exr import read_channels
    from core.runner import run_files
    from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr
    passes = blender_like_passes(moving=False)
    mask = np.random.default_rng(3).random((12, 20, 1))
    mask[0, 0, 0] = np.nan
    passes["Mask"] = (("X",), mask)
    passes["Combined_Key"] = (("R", "G", "B"), np.full((12, 20, 3), 0.5))
    passes["Reflection"] = (("R", "G", "B"), np.full((12, 20, 3), 2.0))  # a user AOV named like an SSSR layer
    src = write_blender_like_exr(tmp_path / "f.exr", passes,
                                 extra_header={"sssrPassThrough": json.dumps(["Mask", "Combined_Key", "Reflection"])})
    frame = read_frame(src)
    assert list(frame.pass_through) == ["Mask", "Combined_Key", "Reflection"]
    assert frame.pass_through["Combined_Key"][0] == ("R", "G", "B")
    run_files([str(src)], tmp_path / "out", SSSRConfig())
    ch, _ = read_channels(str(tmp_path / "out" / "f.sssr.exr"))
    np.testing.assert_array_equal(ch["Mask.X"], mask[..., 0].astype(np.float32))
    np.testing.assert_array_equal(ch["Combined_Key.G"], np.full((12, 20), 0.5, np.float32))
    np.testing.assert_array_equal(ch["Input Reflection.R"], np.full((12, 20), 2.0, np.float32))
    assert not np.array_equal(ch["Reflection.R"], ch["Input Reflection.R"])  # SSSR's own layer kept its name
    report = json.loads((tmp_path / "out" / "f.sssr.json").read_text())
    assert report["pass_through"]["Mask"] == {"pass": "Mask", "channels": "X", "nonfinite": 1}


@pytest.mark.parametrize("header, says", [('["Missing"]', "has no such layer"), ("not json", "neither a JSON object"),
                                           ('{"ViewLayer": 3}', "neither a JSON object")])
def test_a_bad_pass_through_list_is_one_sentence(tmp_path, header, says):
    from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr
    src = write_blender_like_exr(tmp_path / "f.exr", blender_like_passes(), extra_header={"sssrPassThrough": header})
    with pytest.raises(SSSRInputError, match=says):
        read_frame(src)


def test_every_view_layer_is_its_own_sequence(tmp_path):
    """Two view layers in one file (a scene rendering both): each gets SSSR with its own history,
    its results as '<view layer>.<layer>', equal to running that layer alone."""
    from core.io.exr import read_channels
    from core.runner import run_files
    from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr
    both, alone = [], {"A": [], "B": []}
    for f in (1, 2):
        a, b = blender_like_passes(seed=f), blender_like_passes(seed=10 + f)
        both.append(write_blender_like_exr(tmp_path / f"both_{f}.exr", None, frame=f,
                                           layers={"A": a, "B": b}))
        for name, passes in (("A", a), ("B", b)):
            alone[name].append(write_blender_like_exr(tmp_path / f"{name}_{f}.exr", None, frame=f, layers={name: passes}))
    assert info(both[0])["view_layers"] == ["A", "B"]
    run_files([str(p) for p in both], tmp_path / "both", SSSRConfig())
    for name in ("A", "B"):
        run_files([str(p) for p in alone[name]], tmp_path / name, SSSRConfig())
        for f in (1, 2):
            got, _ = read_channels(str(tmp_path / "both" / f"both_{f}.sssr.exr"))
            ref, _ = read_channels(str(tmp_path / name / f"{name}_{f}.sssr.exr"))
            for k, v in ref.items():
                np.testing.assert_array_equal(got[f"{name}.{k}"], v, err_msg=f"{name} frame {f} {k}")
    report = json.loads((tmp_path / "both" / "both_2.sssr.json").read_text())
    assert sorted(report["view_layers"]) == ["A", "B"]
    assert report["rays_traced"] == sum(r["rays_traced"] for r in report["view_layers"].values()) > 0
    assert report["view_layers"]["A"]["stages"]["temporal"]["reason"] == "ran"  # frame 2 had its history
