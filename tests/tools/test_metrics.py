"""Metrics on hand-made images with known answers."""
import numpy as np

from tools import metrics


def img(h=24, w=32, seed=0):
    return np.random.default_rng(seed).random((h, w, 3))


def test_identical_images():
    a = img()
    m = np.ones(a.shape[:2], bool)
    assert metrics.rmse(a, a, m) == 0.0
    assert metrics.psnr(a, a, m) == float("inf")
    assert abs(metrics.ssim(a, a, m) - 1.0) < 1e-9


def test_known_offset():
    a = img()
    m = np.ones(a.shape[:2], bool)
    assert abs(metrics.rmse(a + 0.25, a, m) - 0.25) < 1e-12
    peak = a.max()
    assert abs(metrics.psnr(a + 0.25, a, m) - 20 * np.log10(peak / 0.25)) < 1e-9


def test_mask_selects_pixels():
    a = np.zeros((4, 4, 3))
    b = a.copy()
    b[0, 0] = 3.0
    m = np.zeros((4, 4), bool)
    m[1:, 1:] = True
    assert metrics.rmse(b, a, m) == 0.0
    m[0, 0] = True
    assert abs(metrics.rmse(b, a, m) - np.sqrt(9.0 / 10.0)) < 1e-12
    assert metrics.rmse(b, a, np.zeros((4, 4), bool)) == 0.0  # empty mask: no division by zero


def test_constant_images_and_ssim_drops_with_noise():
    c = np.full((20, 20, 3), 0.5)
    m = np.ones((20, 20), bool)
    assert abs(metrics.ssim(c, c, m) - 1.0) < 1e-9
    a = img(40, 40)
    noisy = a + np.random.default_rng(1).normal(0, 0.2, a.shape)
    assert metrics.ssim(noisy, a, np.ones((40, 40), bool)) < 0.9


def test_flicker():
    a = img()
    assert metrics.flicker([a, a, a]) == 0.0
    b = a * 1.1
    f = metrics.flicker([a, b])
    assert abs(f - 0.1) < 0.01  # luminance changes by 10% of its value


def test_error_report_offscreen_share():
    a = np.zeros((4, 4, 3))
    m = np.ones((4, 4), bool)
    off = np.zeros((4, 4), bool)
    off[:1] = True
    r = metrics.error_report(a, a, m, off)
    assert r["offscreen_share"] == 0.25 and r["pixels"] == 16
