"""GGX VNDF ray generation: the kernel's directions follow the visible-normal density."""
import numpy as np
import pytest

from core.passes.vndf import (ggx_d, sample_ggx_vndf_np, sample_reflection_batch, sample_reflection_np,
                              tangent_frame_np, vndf_density)

N_VIEW = np.array([0.2, 0.3, 0.9]) / np.linalg.norm([0.2, 0.3, 0.9])


def _view_dir(n, angle_deg, rng):
    """Unit camera->point direction v with angle between -v and n."""
    u, b, _ = tangent_frame_np(n[None])
    az = rng.uniform(0, 2 * np.pi)
    th = np.radians(angle_deg)
    ve = np.sin(th) * (np.cos(az) * u[0] + np.sin(az) * b[0]) + np.cos(th) * n
    return -ve


def _kernel_half_vectors(alpha, angle_deg, count, seed):
    """Microfacet normals implied by the kernel's reflected directions, in the FFX tangent frame."""
    rng = np.random.default_rng(seed)
    v = _view_dir(N_VIEW, angle_deg, rng)
    vs = np.broadcast_to(v * 7.0, (count, 3)).copy()  # any length: the kernel normalises
    ns = np.broadcast_to(N_VIEW, (count, 3)).copy()
    u = rng.random((count, 2))
    L = sample_reflection_batch(vs, ns, np.full(count, alpha), u)
    h = L - v
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    t, b, nn = tangent_frame_np(N_VIEW[None])
    to_t = lambda x: np.stack([x @ t[0], x @ b[0], x @ nn[0]], -1)
    return to_t(h), to_t(-v), L, u, vs, ns


def _bins(alpha):
    xi = np.linspace(0, 1, 17)
    theta = np.arctan(alpha * np.sqrt(xi[:-1] / (1 - xi[:-1])))
    return np.concatenate([theta, [np.pi / 2]]), np.linspace(0, 2 * np.pi, 9)


def _expected(alpha, ve, th_edges, ph_edges, sub=64):
    """Bin probabilities of the analytic VNDF. Integrated in (xi, phi), where xi is the CDF of the
    GGX NDF pdf D(m) cos(theta): there the integrand D_V / (D cos) = G1 max(0, v.m) / (v.z cos) is smooth."""
    xi_edges = np.tan(th_edges) ** 2 / alpha ** 2
    xi_edges = np.where(np.isfinite(xi_edges), xi_edges / (1 + xi_edges), 1.0)
    e = np.zeros((len(th_edges) - 1, len(ph_edges) - 1))
    for i in range(len(th_edges) - 1):
        # xi = 1 - s^2 removes the 1/cos(theta) endpoint singularity of the ratio at theta -> 90 deg
        s0, s1 = np.sqrt(1 - xi_edges[i + 1]), np.sqrt(1 - xi_edges[i])
        ss = s0 + (np.arange(sub) + 0.5) / sub * (s1 - s0)
        xs = 1 - ss * ss
        jac = 2 * ss * (s1 - s0) / (xi_edges[i + 1] - xi_edges[i])
        th = np.arctan(alpha * np.sqrt(xs / (1 - xs)))
        for j in range(len(ph_edges) - 1):
            ps = ph_edges[j] + (np.arange(sub) + 0.5) / sub * (ph_edges[j + 1] - ph_edges[j])
            T, P = np.meshgrid(th, ps, indexing="ij")
            m = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
            ratio = vndf_density(m, ve, alpha) / (ggx_d(m[..., 2], alpha) * m[..., 2]) * jac[:, None]
            e[i, j] = ratio.mean() * (xi_edges[i + 1] - xi_edges[i]) * (ph_edges[j + 1] - ph_edges[j]) / (2 * np.pi)
    return e


def _chi2(m, ve, alpha):
    th_e, ph_e = _bins(alpha)
    th = np.arccos(np.clip(m[:, 2], -1, 1))
    ph = np.mod(np.arctan2(m[:, 1], m[:, 0]), 2 * np.pi)
    obs, _, _ = np.histogram2d(th, ph, bins=[th_e, ph_e])
    exp = _expected(alpha, ve, th_e, ph_e)
    assert abs(exp.sum() - 1.0) < 2e-3, exp.sum()  # the density integrates to 1
    exp *= m.shape[0]
    keep = exp >= 5
    stat = np.sum((obs[keep] - exp[keep]) ** 2 / exp[keep]) + (obs[~keep].sum() - exp[~keep].sum()) ** 2 / max(exp[~keep].sum(), 1)
    return stat, int(keep.sum())


@pytest.mark.parametrize("alpha,angle", [(0.05, 30.0), (0.2, 60.0), (0.5, 75.0), (0.9, 40.0)])
def test_kernel_directions_follow_vndf_density(alpha, angle):
    m, ve, *_ = _kernel_half_vectors(alpha, angle, 200_000, seed=int(alpha * 1000 + angle))
    stat, dof = _chi2(m, ve, alpha)
    assert stat < dof + 6 * np.sqrt(2 * dof), (stat, dof)
    # first moment: E[m . Ve] against quadrature of the analytic density (same substitution)
    sub = 600
    ss = (np.arange(sub) + 0.5) / sub
    xs = 1 - ss * ss
    th = np.arctan(alpha * np.sqrt(xs / (1 - xs)))
    ps = (np.arange(sub) + 0.5) / sub * 2 * np.pi
    T, P = np.meshgrid(th, ps, indexing="ij")
    mm = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    w = vndf_density(mm, ve, alpha) / (ggx_d(mm[..., 2], alpha) * mm[..., 2]) * (2 * ss)[:, None]
    mean_true = np.sum((mm @ ve) * w) / np.sum(w)
    sample = m @ ve
    assert abs(sample.mean() - mean_true) < 5 * sample.std() / np.sqrt(len(sample)) + 1e-4


def test_chi2_rejects_plain_ndf_sampling():
    """Negative control: normals drawn from D(m) cos(theta) instead of the VNDF fail the check."""
    alpha, rng = 0.5, np.random.default_rng(3)
    xi1, xi2 = rng.random(200_000), rng.random(200_000)
    th = np.arctan(alpha * np.sqrt(xi1 / (1 - xi1)))
    m = np.stack([np.sin(th) * np.cos(2 * np.pi * xi2), np.sin(th) * np.sin(2 * np.pi * xi2), np.cos(th)], -1)
    ve = np.array([np.sin(np.radians(75)), 0.0, np.cos(np.radians(75))])
    stat, dof = _chi2(m, ve, alpha)
    assert stat > 10 * (dof + 6 * np.sqrt(2 * dof))


def test_numba_matches_numpy_oracle():
    rng = np.random.default_rng(7)
    n = 5000
    v = rng.normal(size=(n, 3))
    v[:, 2] = -np.abs(v[:, 2]) - 0.1
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.where((np.sum(nrm * v, 1) > 0)[:, None], -nrm, nrm)
    alpha = rng.uniform(0, 1, n) ** 2
    alpha[:100] = 0.0
    u = rng.random((n, 2))
    got = sample_reflection_batch(v, nrm, alpha, u)
    want, _ = sample_reflection_np(v, nrm, alpha, u[:, 0], u[:, 1])
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_mirror_is_exact_reflection():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(1000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    n = rng.normal(size=(1000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where((np.sum(n * v, 1) > 0)[:, None], -n, n)
    L = sample_reflection_batch(v, n, np.zeros(1000), rng.random((1000, 2)))
    np.testing.assert_allclose(L, v - 2 * np.sum(v * n, 1, keepdims=True) * n, atol=1e-12)


def test_samples_never_below_the_surface_for_valid_input():
    """Valid input = the camera sees the front side (N.V < 0). Heitz's sampler then only returns
    microfacet normals in the upper hemisphere that face the viewer, and L mirrors Ve about them.
    (No horizon check on L itself, as in FFX: L may dip below the macro surface for rough lobes.)"""
    for alpha, angle in [(0.01, 10.0), (0.3, 50.0), (1.0, 85.0), (0.6, 89.9)]:
        m, ve, L, *_ = _kernel_half_vectors(alpha, angle, 50_000, seed=11)
        assert np.all(m[:, 2] >= -1e-9)
        assert np.all(m @ ve >= -1e-9)
        mt = sample_ggx_vndf_np(np.broadcast_to(ve, (50_000, 3)), np.full(50_000, alpha),
                                *np.random.default_rng(2).random((2, 50_000)))
        assert np.all(mt[:, 2] >= 0) and np.all(mt @ ve >= -1e-9)
        assert np.all(np.isfinite(L)) and np.allclose(np.linalg.norm(L, axis=1), 1.0)


def test_degenerate_inputs_stay_finite():
    v = np.array([[0, 0, -1.0], [0, 0, -1.0], [0, 0, 0.0], [1, 0, 0], [0, 0, -1.0]])
    n = np.array([[0, 0, 0.0], [0, 0, -1.0], [0, 0, 1.0], [1, 0, 0], [1, 0, 0]])  # zero, back-facing, ...
    for alpha in (0.0, 1e-6, 0.3, 1.0):
        for u in ([0.0, 0.0], [1.0, 1.0], [0.5, 0.999999]):
            L = sample_reflection_batch(v, n, np.full(5, alpha), np.tile(u, (5, 1)))
            assert np.all(np.isfinite(L))
            np.testing.assert_allclose(np.linalg.norm(L, axis=1), 1.0, atol=1e-9)


# ---- blue noise driving the samples --------------------------------------------------------------
@pytest.mark.slow
def test_blue_noise_tile_is_uniform_deterministic_and_blue():
    from core.passes.blue_noise import blue_noise_for_frame, blue_noise_tile, generate
    tile = blue_noise_tile()
    assert tile.shape == (128, 128, 2) and tile.dtype == np.float32
    for ch in range(2):  # each channel is a permutation of the 16384 ranks: exactly uniform
        np.testing.assert_allclose(np.sort(tile[..., ch].ravel()), (np.arange(16384) + 0.5) / 16384, atol=1e-7)
        spec = np.abs(np.fft.fft2(tile[..., ch] - tile[..., ch].mean())) ** 2
        fy, fx = np.meshgrid(np.fft.fftfreq(128), np.fft.fftfreq(128), indexing="ij")
        radius = np.hypot(fx, fy)
        low = spec[(radius > 0) & (radius < 0.08)].mean()
        high = spec[radius > 0.35].mean()
        assert low < 0.05 * high  # white noise would give ~1
    assert not np.array_equal(tile[..., 0], tile[..., 1])
    # regenerating from the committed generator gives the cached tile
    np.testing.assert_array_equal(((generate(1) + 0.5) / 16384).astype(np.float32), tile[..., 0])
    # golden-ratio per-frame shift, period 256
    f3 = blue_noise_for_frame(3)
    np.testing.assert_allclose(f3, np.mod(tile.astype(np.float64) + np.mod(3 * 1.61803398875, 1.0), 1.0), atol=1e-6)
    np.testing.assert_array_equal(blue_noise_for_frame(3), blue_noise_for_frame(3 + 256))
    assert np.all((f3 >= 0) & (f3 < 1))
