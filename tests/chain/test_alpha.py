"""The Composite keeps Combined's alpha (film transparent): sky and background stay transparent in
the finished frame; non-finite alpha counts as opaque."""
import numpy as np

from core.config import SSSRConfig
from core.io.camera import look_at_camera
from core.pipeline import run_frame
from tools import analytic


def _frame(alpha=None):
    cam = look_at_camera((0.3, -6.5, 2.3), (0.0, 2.5, 0.9), width=48, height=27, fov_x_deg=55.0,
                         clip_start=0.1, clip_end=100.0)
    f = analytic.render(analytic.demo_scene(), cam, frame_number=1)
    if alpha is None:
        return f
    return type(f).from_arrays(depth=f.depth, normal=f.normal, roughness=f.roughness, radiance=f.radiance,
                               camera=f.camera, glossy_color=f.glossy_color, glossy_direct=f.glossy_direct,
                               glossy_indirect=f.glossy_indirect, environment=f.environment, frame_number=1,
                               alpha=alpha(f))


def test_composite_carries_the_combined_alpha():
    def transparent_sky(f):
        a = np.where(f.sky, 0.0, 1.0).astype(np.float32)
        a[0, 0] = np.nan  # a damaged pixel: opaque, never NaN in the output
        return a
    f = _frame(transparent_sky)
    comp = run_frame(f, SSSRConfig()).layers["Composite"]
    assert comp.shape == (27, 48, 4)
    expected = np.where(f.sky, 0.0, 1.0)
    expected[0, 0] = 1.0
    np.testing.assert_array_equal(comp[..., 3], expected)
    assert f.sanitized["alpha"] == {"nonfinite": 1, "replaced": 1}
    assert f.sky.any() and (~f.sky).any()


def test_an_opaque_frame_has_an_rgb_composite():
    comp = run_frame(_frame(), SSSRConfig()).layers["Composite"]
    assert comp.shape == (27, 48, 3)
