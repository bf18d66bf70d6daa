"""The analytic scene generator itself: geometry, ground truth and motion vectors."""
import numpy as np

import tools.analytic as A
from core.io.camera import look_at_camera


def test_depth_and_normals_of_a_floor_are_exact():
    cam = look_at_camera((0, -4, 2), (0, 0, 1.5), width=64, height=48)
    scene = A.Scene([A.Object(A.Plane(), A.Material(roughness=0.1))])
    f = A.render(scene, cam)
    ground = ~f.sky
    assert ground.sum() > 1000 and f.sky.sum() > 100
    p = cam.view_to_world(cam.view_positions(f.depth.astype(np.float64)))
    np.testing.assert_allclose(p[ground][:, 2], 0.0, atol=1e-4)
    np.testing.assert_allclose(f.normal[ground], np.broadcast_to([0, 0, 1], (ground.sum(), 3)), atol=1e-6)
    assert np.all(f.roughness[ground] == np.float32(0.1)) and np.all(f.roughness[f.sky] == 1)
    np.testing.assert_allclose(f.radiance[f.sky], np.broadcast_to(scene.world_color, (f.sky.sum(), 3)), rtol=1e-5)


def test_mirror_ground_truth_matches_the_mirrored_camera():
    """Reflection in the z = 0 mirror = the wall seen by the camera mirrored below the floor."""
    scene, cam = A.mirror_wall_scene(), A.mirror_wall_camera(160, 90)
    gt = A.mirror_ground_truth(scene, cam)
    eye = cam.position
    ro, rd = A.camera_rays(cam)
    t = -eye[2] / np.where(rd[:, 2] != 0, rd[:, 2], 1e-30)
    pf = eye + np.where(t > 0, t, 0)[:, None] * rd
    floor = ((t > 0) & (pf[:, 1] < 5.0)).reshape(90, 160)  # in front of the wall
    dirm_y = pf[:, 1] - eye[1]
    assert np.all(dirm_y[floor.reshape(-1)] > 0)
    eye_m = eye * np.array([1, 1, -1])
    dirm = pf - eye_m
    with np.errstate(divide="ignore", invalid="ignore"):
        tw = (5.0 - eye_m[1]) / dirm[:, 1]  # wall plane y = 5
        pw = eye_m + tw[:, None] * dirm
    hit = floor.reshape(-1) & (pw[:, 2] >= 0) & (pw[:, 2] <= 6.0) & (tw > 1)
    got = gt["hit"].reshape(-1)
    assert np.array_equal(got[floor.reshape(-1)], hit[floor.reshape(-1)])
    px, py, _ = cam.world_to_pixel(pw[hit])
    np.testing.assert_allclose(gt["hit_pixel"].reshape(-1, 2)[hit], np.stack([px, py], -1), atol=1e-3)
    np.testing.assert_allclose(gt["distance"].reshape(-1)[hit], np.linalg.norm(pw[hit] - pf[hit], axis=1), rtol=1e-5)
    vis = (px >= 0) & (px < 160) & (py >= 0) & (py < 90)
    assert np.array_equal(gt["on_screen"].reshape(-1)[hit], vis)


def test_motion_vectors_point_to_the_previous_position():
    scene = A.demo_scene()
    cam0 = A.demo_camera(96, 54)
    cam1 = look_at_camera((0.5, -6.3, 2.35), (0.1, 2.5, 0.9), width=96, height=54, fov_x_deg=55.0,
                          clip_start=0.1, clip_end=100.0)
    moved = scene.moved({"metal_sphere": A.translate(0.5, 1.0, 0.7)})
    f1, info = A.render(moved, cam1, prev_camera=cam0, prev_scene=scene, return_info=True)
    assert f1.motion is not None and f1.motion.shape == (54, 96, 2)
    f0, info0 = A.render(scene, cam0, return_info=True)
    cx, cy = cam1.pixel_centres()
    prev_x, prev_y = cx + f1.motion[..., 0], cy + f1.motion[..., 1]
    inside = (prev_x >= 0) & (prev_x < 96) & (prev_y >= 0) & (prev_y < 54) & ~f1.sky
    ix, iy = prev_x.astype(int), prev_y.astype(int)
    # the previous frame sees the same object there (away from silhouettes: compare 3x3 majority)
    same = np.zeros_like(inside)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same |= info0["obj"][np.clip(iy + dy, 0, 53), np.clip(ix + dx, 0, 95)] == info["obj"]
    assert same[inside].mean() > 0.98
    # and the static surfaces map exactly: re-project their world points into the previous camera
    sphere = info["obj"] == [o.name for o in scene.objects].index("metal_sphere")
    static = inside & ~sphere
    ppx, ppy, _ = cam0.world_to_pixel(info["p_world"][static])
    np.testing.assert_allclose(prev_x[static], ppx, atol=1e-3)
    np.testing.assert_allclose(prev_y[static], ppy, atol=1e-3)
    # the moved sphere: its local point, placed by the previous transform
    sp = sphere & inside
    if sp.any():
        prev_world = info["p_local"][sp] + np.array([0.2, 1.0, 0.7])
        ppx, ppy, _ = cam0.world_to_pixel(prev_world)
        np.testing.assert_allclose(prev_x[sp], ppx, atol=1e-3)


def test_demo_layout():
    f = A.demo_frame(192, 108)
    assert f.sky[:10].mean() > 0.3 and f.sky[-10:].mean() == 0  # sky at the top only
    f, info = A.render(A.demo_scene(), A.demo_camera(192, 108), return_info=True)
    r = f.roughness[info["obj"] == 0]  # the floor ramps 0 .. 0.6 across the view
    assert r.min() == 0.0 and 0.55 < r.max() <= 0.6 + 1e-6
    assert (f.roughness == 0).sum() > 500  # floor's mirror end plus the mirror panel
    assert f.radiance.max() > 3  # emissive objects
