"""Write EXRs laid out the way Blender 5.0 + the SSSR add-on write them (multi-part, one part per
pass, channels '<ViewLayer>.<Pass>.<c>', camera in the header), without needing bpy."""
from __future__ import annotations

import numpy as np
import OpenEXR

from core.io.camera import Camera, look_at_camera

LAYER = "ViewLayer"


def blender_like_passes(h=12, w=20, seed=0, moving=True):
    rng = np.random.default_rng(seed)
    passes = {
        "Combined": (("R", "G", "B", "A"), np.concatenate([rng.random((h, w, 3)), np.ones((h, w, 1))], -1)),
        "Depth": (("Z",), rng.uniform(1.0, 20.0, (h, w, 1))),
        "Normal": (("X", "Y", "Z"), np.broadcast_to(np.array([0.0, 0.0, 1.0]), (h, w, 3)).copy()),
        "Roughness": (("X",), rng.uniform(0.0, 1.0, (h, w, 1))),
        "Glossy Color": (("R", "G", "B"), rng.random((h, w, 3))),
        "Glossy Direct": (("R", "G", "B"), rng.random((h, w, 3))),
        "Glossy Indirect": (("R", "G", "B"), rng.random((h, w, 3))),
    }
    if moving:
        passes["Vector"] = (("X", "Y", "Z", "W"), rng.normal(0, 2, (h, w, 4)))
    return passes


def write_blender_like_exr(path, passes, camera: Camera | None = None, frame=1, extra_header=None,
                           sizes=None, layers=None):
    """sizes: optional {pass: (h, w)} to make parts disagree (bad input tests). layers: optional
    {view layer: passes} for a scene rendering several view layers (then `passes` is ignored)."""
    layers = layers or {LAYER: passes}
    passes = next(iter(layers.values()))
    any_arr = next(iter(passes.values()))[1]
    h, w = any_arr.shape[:2]
    camera = camera or look_at_camera((0, -10, 2), (0, 0, 1), width=w, height=h)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(camera.to_header())
    header.update({"sssrFrame": int(frame), "sssrWorldColor": (0.1, 0.2, 0.4),
                   "sssrGlossySplit": "emitters-world-glossy-invisible"})
    header.update(extra_header or {})
    parts = []
    for layer, pname, (chans, arr) in ((l, n, v) for l, ps in layers.items() for n, v in ps.items()):
        ph = dict(header)
        if sizes and pname in sizes:
            arr = np.zeros((*sizes[pname], len(chans)))
            # Same display window (OpenEXR insists), smaller data window: what a broken writer makes.
            ph["displayWindow"] = (np.array([0, 0], np.int32), np.array([w - 1, h - 1], np.int32))
            ph["dataWindow"] = (np.array([0, 0], np.int32), np.array([sizes[pname][1] - 1, sizes[pname][0] - 1], np.int32))
        ch = {f"{layer}.{pname}.{c}": np.ascontiguousarray(arr[..., i], np.float32) for i, c in enumerate(chans)}
        parts.append(OpenEXR.Part(ph, ch, name=f"{layer}.{pname}"))
    OpenEXR.File(parts).write(str(path))
    return path
