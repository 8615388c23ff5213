"""Baseline controllers: Fourier features, Broyden/data-driven Jacobian, DWT-Jac, online FEM."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import torch
from conftest import tolerance

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.baselines import (
    DataDrivenServo,
    DWTJacServo,
    FourierFeatures,
    FourierServo,
    OnlineFEMServo,
    assemble_stiffness,
    broyden_update,
    fit_jacobian,
    fourier_features,
    fourier_reconstruct,
    gripper_responses,
    wavelet_features,
)


def make_signal(values, kind="contour", mask=None):
    """A ShapeSignal if signals.py is there, else a stand-in with the same fields."""
    B = values.shape[0]
    spatial = values.shape[2:]
    if mask is None:
        mask = torch.ones(B, *spatial, dtype=torch.bool, device=values.device)
    comp = mask.flatten(1).to(values.dtype).mean(1)
    try:
        from torch_dwtbem.signals import ShapeSignal

        return ShapeSignal(values, mask, comp, kind)
    except ImportError:  # pragma: no cover - signals written in parallel
        return types.SimpleNamespace(values=values, mask=mask, completeness=comp, kind=kind)


def series(coef_a, coef_b, a0, n):
    """Reference Fourier series (numpy): a0 + sum a_k cos(2 pi k t / n) + b_k sin(...)."""
    t = np.arange(n)
    x = np.full(n, a0, dtype=np.float64)
    for k, (a, b) in enumerate(zip(coef_a, coef_b, strict=True), start=1):
        x += a * np.cos(2 * np.pi * k * t / n) + b * np.sin(2 * np.pi * k * t / n)
    return x


# ------------------------------------------------------------------------------ Fourier
def test_fourier_features_band_limited_exact(device, dtype):
    rng = np.random.default_rng(1)
    K, N, B = 5, 64, 3
    values = np.zeros((B, 2, N))
    expected = np.zeros((B, 2, 2 * K + 1))
    for b in range(B):
        for c in range(2):
            a0 = rng.normal() * 50
            a, bb = rng.normal(size=K) * 10, rng.normal(size=K) * 10
            values[b, c] = series(a, bb, a0, N)
            expected[b, c] = np.concatenate([[a0], a, bb])
    x = torch.tensor(values, dtype=dtype, device=device)
    feats = fourier_features(x, K)
    assert feats.shape == (B, 2 * (2 * K + 1))
    tol = tolerance(dtype, 1e3)
    torch.testing.assert_close(feats, torch.tensor(expected.reshape(B, -1), dtype=dtype,
                                                   device=device), **tol)
    # band-limited: reconstruction is exact, at any sampling
    torch.testing.assert_close(fourier_reconstruct(feats, N), x, **tol)
    fine = fourier_reconstruct(feats, 4 * N)
    torch.testing.assert_close(fine[..., ::4], x, **tol)
    torch.testing.assert_close(FourierFeatures(K)(x), feats)


def test_fourier_reconstructs_bumpy_ellipse():
    N = 256
    s = torch.arange(N, dtype=torch.float64) * 2 * math.pi / N
    r = 1 + 0.08 * torch.exp(-((s - 1.0) ** 2) / 0.05) + 0.05 * torch.exp(-((s - 4.0) ** 2) / 0.1)
    x = torch.stack([300 + 120 * r * s.cos(), 200 + 70 * r * s.sin()])[None]
    errors = []
    spectrum = np.fft.fft(x[0].numpy(), axis=-1)
    for K in (2, 4, 8, 16, 32):
        rec = fourier_reconstruct(fourier_features(x, K), N)
        err = (rec - x).pow(2).sum().item()
        # Parseval (independent numpy FFT): the residual is the energy above harmonic K
        keep = np.zeros(N, dtype=bool)
        keep[: K + 1] = True
        keep[N - K:] = True
        expected = (np.abs(spectrum[:, ~keep]) ** 2).sum() / N
        assert err == pytest.approx(expected, rel=1e-8, abs=1e-9)
        errors.append(math.sqrt(err / N))
    assert all(a >= b for a, b in zip(errors, errors[1:], strict=False))
    assert errors[0] > 1.0  # a 2-harmonic series misses the bumps (px)
    assert errors[-1] < 1e-3  # 32 harmonics: sub-millipixel RMS


def test_fourier_open_curve_mirror():
    # a band-limited cosine series on an open curve is recovered exactly
    N = 33
    t = torch.arange(N, dtype=torch.float64) / (N - 1)
    curve = torch.stack([50 + 30 * torch.cos(math.pi * t) - 4 * torch.cos(3 * math.pi * t),
                         10 * torch.cos(2 * math.pi * t)])[None]
    feats = FourierFeatures(4, mirror=True)(curve)
    rec = fourier_reconstruct(feats, 2 * N - 2)[..., :N]
    torch.testing.assert_close(rec, curve)
    # a ramp (not band-limited) has no Gibbs jump at the ends: max error O(1/K)
    ramp = torch.stack([100 * t, 0 * t])[None]
    err = [(fourier_reconstruct(FourierFeatures(K, mirror=True)(ramp), 2 * N - 2)[..., :N]
            - ramp).abs().max().item() for K in (4, 16)]
    assert err[1] < 0.35 * err[0]  # periodic (jump) extension: Gibbs, no decay
    assert FourierServo(4)._signal_features(make_signal(curve, "curve")).shape == (1, 18)


# ---------------------------------------------------------------------------- Broyden
def test_broyden_secant_and_excited_subspace(dtype):
    torch.manual_seed(3)
    B, F, D = 2, 8, 4
    J_true = torch.randn(B, F, D, dtype=dtype)
    J = J_true + torch.randn(B, F, D, dtype=dtype)
    # full step: the new J reproduces the secant pair exactly
    dp = torch.randn(B, D, dtype=dtype)
    J1, upd = broyden_update(J, dp, torch.einsum("bfd,bd->bf", J_true, dp), alpha=1.0)
    torch.testing.assert_close(torch.einsum("bfd,bd->bf", J1, dp),
                               torch.einsum("bfd,bd->bf", J_true, dp), **tolerance(dtype, 100))
    assert upd.all()
    # random moves restricted to a 2D subspace: the error there vanishes, elsewhere it stays
    basis = torch.linalg.qr(torch.randn(D, D, dtype=dtype)).Q
    S, P = basis[:, :2], basis[:, 2:]
    err0 = ((J - J_true) @ S).norm()
    norms = []
    for _ in range(60):
        dp = torch.randn(B, 2, dtype=dtype) @ S.T
        J, _ = broyden_update(J, dp, torch.einsum("bfd,bd->bf", J_true, dp), alpha=0.7)
        norms.append(((J - J_true) @ S).norm().item())
    assert norms[-1] < 1e-3 * err0
    assert norms[10] < norms[0] and norms[30] < norms[10]
    # the complementary subspace is untouched by rank-one updates along S
    J0 = J_true + torch.randn(B, F, D, dtype=dtype)
    Jx, _ = broyden_update(J0, torch.randn(B, 2, dtype=dtype) @ S.T,
                           torch.randn(B, F, dtype=dtype))
    torch.testing.assert_close(Jx @ P, J0 @ P, **tolerance(dtype, 100))


def test_broyden_skips_tiny_motion_and_masked_rows():
    J = torch.zeros(2, 3, 2, dtype=torch.float64)
    dp = torch.tensor([[1e-9, 0.0], [1.0, 0.0]], dtype=torch.float64)
    df = torch.ones(2, 3, dtype=torch.float64)
    w = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]], dtype=torch.float64)
    J2, upd = broyden_update(J, dp, df, alpha=1.0, weights=w, min_motion=1e-6)
    assert upd.tolist() == [False, True]
    assert J2[0].abs().max() == 0
    assert J2[1, :, 0].tolist() == [1.0, 0.0, 1.0]


def test_fit_jacobian_recovers_linear_plant():
    torch.manual_seed(0)
    J_true = torch.randn(2, 10, 6, dtype=torch.float64)
    dp = torch.randn(2, 9, 6, dtype=torch.float64)
    df = torch.einsum("bfd,bpd->bpf", J_true, dp)
    torch.testing.assert_close(fit_jacobian(dp, df), J_true)


class LinearPlant:
    """features = J p + c, with p the gripper positions (B, G, d); moves can be scaled."""

    def __init__(self, J, c, G, d, follow=1.0):
        self.J, self.c, self.G, self.d, self.follow = J, c, G, d, follow
        self.p = torch.zeros(J.shape[0], G, d, dtype=J.dtype)

    def signal(self, p=None):
        p = self.p if p is None else p
        f = torch.einsum("bfd,bd->bf", self.J, p.flatten(1)) + self.c
        return make_signal(f[:, None, :], "curve")

    def move(self, command):
        self.p = self.p + self.follow * command


def flat(sig):
    return sig.values.flatten(1)


@pytest.mark.parametrize("follow", [1.0, 0.5])
def test_data_driven_servo_linear_plant(follow):
    torch.manual_seed(1)
    B, G, d, F = 2, 3, 2, 16
    J_true = torch.randn(B, F, G * d, dtype=torch.float64)
    plant = LinearPlant(J_true, torch.randn(B, F, dtype=torch.float64), G, d, follow=follow)
    target = plant.signal(torch.randn(B, G, d, dtype=torch.float64) * 3)
    servo = DataDrivenServo(flat, gain=0.6, exploration_size=0.5, broyden_alpha=0.5)
    errors, conds = [], []
    for it in range(60):
        cmd, info = servo(plant.signal(), target, plant.p)
        assert cmd.shape == (B, G, d)
        assert info.error.shape == (B,) and info.jacobian_condition.shape == (B,)
        if it < G * d:
            assert info.status == ("exploring",) * B
            assert torch.isnan(info.jacobian_condition).all()
            assert cmd.abs().sum() == pytest.approx(0.5 * B)
        else:
            assert info.status == ("servoing",) * B
            torch.testing.assert_close(info.jacobian_condition, torch.linalg.cond(info.jacobian))
            conds.append(info.jacobian_condition)
        if it == G * d:
            # the fit uses the MEASURED motion (the plant followed only `follow` of it)
            torch.testing.assert_close(info.jacobian, J_true)
        errors.append(info.error)
        plant.move(cmd)
    errors = torch.stack(errors)
    assert (errors[-1] < 1e-6 * errors[G * d]).all()
    assert len(conds) == 60 - G * d


def test_data_driven_servo_device_dtype(device, dtype):
    torch.manual_seed(5)
    B, G, d, F = 2, 2, 3, 10
    J_true = torch.randn(B, F, G * d, dtype=dtype, device=device)
    p = torch.zeros(B, G, d, dtype=dtype, device=device)
    p_star = torch.randn(B, G, d, dtype=dtype, device=device)

    def sig(q):
        f = torch.einsum("bfd,bd->bf", J_true, q.flatten(1))
        return make_signal(f[:, None, :], "curve")

    servo = DataDrivenServo(flat, gain=0.7, exploration_size=0.3)
    for _ in range(40):
        cmd, info = servo(sig(p), sig(p_star), p)
        assert cmd.device == p.device and cmd.dtype == dtype
        p = p + cmd
    assert info.jacobian_condition.device == p.device
    torch.testing.assert_close(p, p_star, **tolerance(dtype, 1e3))


def test_data_driven_servo_broyden_from_wrong_jacobian():
    """No exploration: start from a wrong J; Broyden corrects it along the motion taken."""
    torch.manual_seed(2)
    B, G, d, F = 3, 2, 3, 12
    J_true = torch.randn(B, F, G * d, dtype=torch.float64)
    plant = LinearPlant(J_true, torch.zeros(B, F, dtype=torch.float64), G, d)
    target = plant.signal(torch.randn(B, G, d, dtype=torch.float64))
    servo = DataDrivenServo(flat, gain=0.5, exploration_steps=0, broyden_alpha=1.0,
                            max_step=0.5)
    J0 = J_true + 0.3 * torch.randn_like(J_true)
    servo.reset(jacobian=J0)
    first_err = None
    for _ in range(200):
        cmd, info = servo(plant.signal(), target, plant.p)
        assert (cmd.norm(dim=-1) <= 0.5 + 1e-12).all()  # saturation per gripper
        first_err = info.error if first_err is None else first_err
        plant.move(cmd)
    assert (info.error < 1e-6 * first_err).all()
    assert info.updated.any() or (info.error < 1e-9).all()


def test_hidden_features_drop_out_of_the_solve():
    """A weight-0 feature is no "keep still" constraint on the command, and the condition
    number is that of the weighted Jacobian actually solved with."""

    def masked(sig):
        return sig.values.flatten(1), sig.mask.to(sig.values.dtype)

    def sig(values, mask):
        v = torch.tensor([[values]], dtype=torch.float64)
        return make_signal(v, "curve", torch.tensor([mask]))

    servo = DataDrivenServo(masked, gain=1.0, exploration_steps=0, damping=0.0)
    # 1 DOF seen by both features, feature 1 hidden: the visible one asks for +1
    servo.reset(jacobian=torch.tensor([[[1.0], [1.0]]], dtype=torch.float64))
    cmd, info = servo(sig([0.0, 0.0], [True, False]), sig([1.0, 1.0], [True, True]),
                      torch.zeros(1, 1, 1, dtype=torch.float64))
    assert cmd.item() == pytest.approx(1.0, abs=1e-12)  # 0.5 with the hidden row kept
    # 2 DOF, the third feature (moved by both) hidden: each DOF follows its own feature
    J = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]], dtype=torch.float64)
    servo.reset(jacobian=J)
    cmd, info = servo(sig([0.0, 0.0, 0.0], [True, True, False]),
                      sig([1.0, 1.0, 1.0], [True] * 3), torch.zeros(1, 2, 1, dtype=torch.float64))
    torch.testing.assert_close(cmd.flatten(), torch.tensor([1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(info.jacobian_condition, torch.ones(1, dtype=torch.float64))
    torch.testing.assert_close(info.jacobian, J)  # the estimate itself stays unweighted


def test_data_driven_servo_bad_input():
    servo = DataDrivenServo(flat)
    sig = make_signal(torch.zeros(2, 1, 8, dtype=torch.float64), "curve")
    pts = torch.zeros(2, 3, 2, dtype=torch.float64)
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(sig, sig, torch.zeros(2, 6))
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(sig, sig, torch.zeros(3, 3, 2))
    with pytest.raises(ShapeError, match="kind"):
        servo(sig, make_signal(torch.zeros(2, 1, 8, dtype=torch.float64), "contour"), pts)
    with pytest.raises(ShapeError, match="target.values"):
        servo(sig, make_signal(torch.zeros(2, 1, 16, dtype=torch.float64), "curve"), pts)
    bad = make_signal(torch.full((2, 1, 8), float("nan"), dtype=torch.float64), "curve")
    with pytest.raises(ShapeError, match="finite"):
        servo(bad, sig, pts)
    # a NaN or negative gain or damping would give NaN commands or servo away from the target
    nan = float("nan")
    for kwargs, name in ((dict(gain=nan), "gain"), (dict(gain=-1.0), "gain"),
                         (dict(damping=nan), "damping"), (dict(tolerance=-1.0), "tolerance"),
                         (dict(min_motion=-1.0), "min_motion")):
        with pytest.raises(ShapeError, match=name):
            DataDrivenServo(flat, **kwargs)
    with pytest.raises(ShapeError, match="ShapeSignal"):
        servo(torch.zeros(2, 1, 8), sig, pts)
    servo(sig, sig, pts)
    with pytest.raises(ShapeError, match="reset"):
        servo(sig, sig, torch.zeros(2, 2, 2, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="initial Jacobian"):
        DataDrivenServo(flat, exploration_steps=0)(sig, sig, pts)
    with pytest.raises(ValueError):
        DataDrivenServo(flat, broyden_alpha=0.0)
    with pytest.raises(ShapeError, match="harmonics"):
        fourier_features(torch.zeros(1, 2, 8), 4)
    with pytest.raises(ShapeError, match="contour"):
        FourierServo(3)(*(2 * [make_signal(torch.zeros(1, 3, 4, 4), "surface")]),
                        torch.zeros(1, 3, 3))
    with pytest.raises(ShapeError, match="features"):
        fourier_reconstruct(torch.zeros(1, 12), 16)


# ------------------------------------------------------------- contour plant closed loop
def contour_plant(p, n=64):
    """Ellipse with bumps; gripper g drags the contour around s_g with a Gaussian falloff."""
    s = torch.arange(n, dtype=p.dtype) * 2 * math.pi / n
    r = 1 + 0.06 * torch.cos(5 * s)
    base = torch.stack([320 + 120 * r * s.cos(), 240 + 80 * r * s.sin()])  # (2, n)
    centres = torch.tensor([0.3, 2.4, 4.4], dtype=p.dtype)
    dist = torch.remainder(s[None] - centres[:, None] + math.pi, 2 * math.pi) - math.pi
    phi = torch.exp(-(dist**2) / (2 * 0.6**2))  # (G, n)
    values = base[None] + torch.einsum("gn,bgc->bcn", phi, p)
    grip = base[:, (centres / (2 * math.pi) * n).long()].T[None] + p  # (B, G, 2)
    return make_signal(values, "contour"), grip


@pytest.mark.parametrize("kind", ["fourier", "dwt"])
def test_feature_servo_takes_the_target_to_the_observations_dtype(kind):
    """A float64 target with a float32 observation: the error and the command follow the
    observation (the target's features had made the error float64 beside a float32 command),
    as ShapeServo takes a target."""
    target, _ = contour_plant(torch.full((1, 3, 2), 2.0, dtype=torch.float64))
    current, grip = contour_plant(torch.zeros(1, 3, 2, dtype=torch.float64))
    current = current.to(dtype=torch.float32)
    servo = FourierServo(6) if kind == "fourier" else DWTJacServo(3, level=1)
    cmd, info = servo(current, target, grip.float())
    assert cmd.dtype == info.error.dtype == torch.float32
    assert float(info.error[0]) > 0


@pytest.mark.parametrize("kind", ["fourier", "dwt"])
def test_feature_servo_reaches_contour_target(kind):
    torch.manual_seed(4)
    B = 2
    target_p = torch.randn(B, 3, 2, dtype=torch.float64) * 8
    target, _ = contour_plant(target_p)
    opts = dict(gain=0.5, exploration_size=1.0, max_step=5.0)
    servo = FourierServo(6, **opts) if kind == "fourier" else DWTJacServo(3, level=1, **opts)
    p = torch.zeros(B, 3, 2, dtype=torch.float64)
    for _ in range(45):
        sig, grip = contour_plant(p)
        cmd, info = servo(sig, target, grip)
        p = p + cmd
    rms = (contour_plant(p)[0].values - target.values).pow(2).sum(1).mean(-1).sqrt()
    assert (rms < 1e-3).all(), rms
    assert torch.isfinite(info.jacobian_condition).all()


def test_wavelet_features_match_pywavelets():
    pywt = pytest.importorskip("pywt")
    x = torch.randn(2, 2, 32, dtype=torch.float64)
    feats, w = wavelet_features(x, levels=3, level=1)
    ref = np.concatenate(pywt.wavedec(x.numpy(), "haar", level=3)[:3], axis=-1)
    np.testing.assert_allclose(feats.numpy(), ref.reshape(2, -1), atol=1e-12)
    assert feats.shape == (2, 2 * 16) and (w == 1).all()
    # hidden samples: coefficients whose support is mostly hidden get weight 0
    mask = torch.ones(2, 32, dtype=torch.bool)
    mask[0, :8] = False
    _, w = wavelet_features(x, mask, levels=3, level=1)
    w = w.view(2, 2, 16)
    assert w[0, :, :1].sum() == 0 and w[0, :, 1:4].sum() == 6  # cA_3: blocks of 8
    assert w[0, :, 4:5].sum() == 0  # cD_3
    assert w[0, :, 8:10].sum() == 0 and w[0, :, 10:].sum() == 12  # cD_2: blocks of 4
    assert (w[1] == 1).all()
    # surfaces
    g = torch.randn(1, 3, 8, 8, dtype=torch.float64)
    feats2, _ = wavelet_features(g, levels=2, level=0)
    c = pywt.wavedec2(g.numpy(), "haar", level=2)
    ref2 = [c[0].reshape(1, 3, -1)] + [b.reshape(1, 3, -1) for lev in c[1:] for b in lev]
    np.testing.assert_allclose(feats2.numpy(), np.concatenate(ref2, -1).reshape(1, -1),
                               atol=1e-12)
    with pytest.raises(ShapeError):
        wavelet_features(torch.zeros(1, 2, 12), levels=3)


# ------------------------------------------------------------------------- online FEM
def box_problem():
    skfem = pytest.importorskip("skfem")
    mesh = skfem.MeshTet.init_tensor(np.linspace(0, 0.04, 5), np.linspace(0, 0.02, 3),
                                     np.linspace(0, 0.02, 3))
    p = mesh.p.T
    fixed = np.flatnonzero(p[:, 0] < 1e-9)
    top = p[:, 2] > 0.02 - 1e-9
    g0 = np.flatnonzero(top & (p[:, 0] > 0.04 - 1e-9) & (p[:, 1] < 1e-9))
    g1 = np.flatnonzero(top & (p[:, 0] > 0.04 - 1e-9) & (p[:, 1] > 0.02 - 1e-9))
    g2 = np.flatnonzero(top & (np.abs(p[:, 0] - 0.02) < 1e-9) & (np.abs(p[:, 1] - 0.01) < 1e-9))
    return skfem, mesh, fixed, [g0, g1, g2]


def skfem_solve(skfem, mesh, fixed, gripped, moves, nu=0.4):
    """Independent plant: scikit-fem linear elasticity, grippers moved by moves (G, 3)."""
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()))
    K = skfem.asm(linear_elasticity(*lame_parameters(2 * (1 + nu), nu)), basis)  # mu = 1
    nd = basis.nodal_dofs  # (3, V)
    x = np.zeros(K.shape[0])
    D = [nd[:, fixed].ravel()]
    for ids, mv in zip(gripped, moves, strict=True):
        for i in range(3):
            x[nd[i, ids]] = mv[i]
        D.append(nd[:, ids].ravel())
    u = skfem.solve(*skfem.condense(K, np.zeros(K.shape[0]), x=x, D=np.concatenate(D)))
    return u[nd].T  # (V, 3)


def test_stiffness_matches_scikit_fem():
    skfem, mesh, _, _ = box_problem()
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    nu = 0.3
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()))
    K_ref = skfem.asm(linear_elasticity(*lame_parameters(2 * (1 + nu), nu)), basis).toarray()
    perm = basis.nodal_dofs.T.reshape(-1)  # our DOF 3 v + i -> scikit-fem's
    nodes = torch.tensor(mesh.p.T)[None]
    K = assemble_stiffness(nodes, torch.tensor(mesh.t.T), mu=1.0, nu=nu)[0].numpy()
    np.testing.assert_allclose(K, K_ref[np.ix_(perm, perm)], atol=1e-10 * np.abs(K_ref).max())


def test_online_fem_jacobian_equals_plant_finite_differences():
    skfem, mesh, fixed, gripped = box_problem()
    nodes0 = torch.tensor(mesh.p.T)
    tets = torch.tensor(mesh.t.T)
    watch = torch.tensor([10, 20, 30, 44])

    def observe(x):  # pinhole projection of a few nodes (nonlinear in x)
        pts = x[:, watch]
        cam = pts - torch.tensor([0.02, 0.01, 0.3], dtype=x.dtype)
        return (800.0 * cam[..., :2] / -cam[..., 2:]).flatten(1)

    servo = OnlineFEMServo(tets, fixed, gripped, observe, nu=0.4, eps=1e-6)
    for kwargs, name in ((dict(gain=-1.0), "gain"), (dict(damping=-1.0), "damping"),
                         (dict(max_step=0.0), "max_step")):
        with pytest.raises(ShapeError, match=name):
            OnlineFEMServo(tets, fixed, gripped, observe, nu=0.4, **kwargs)
    blind = OnlineFEMServo(tets, fixed, gripped, lambda x: observe(x) * float("nan"), nu=0.4)
    with pytest.raises(ShapeError, match=r"observe\(nodes\): expected finite"):
        blind.interaction_jacobian(nodes0[None])
    J, f0 = servo.interaction_jacobian(nodes0[None].repeat(2, 1, 1))
    assert J.shape == (2, 8, 9)
    # the plant, moved by eps along each gripper DOF, finite differences taken here
    eps = 1e-6
    J_fd = np.zeros((8, 9))
    base = observe(nodes0[None])[0].numpy()
    for k in range(9):
        moves = np.zeros((3, 3))
        moves[k // 3, k % 3] = eps
        u = skfem_solve(skfem, mesh, fixed, gripped, moves)
        J_fd[:, k] = (observe((nodes0 + torch.tensor(u))[None])[0].numpy() - base) / eps
    np.testing.assert_allclose(J[0].numpy(), J_fd, rtol=1e-5, atol=1e-5 * np.abs(J_fd).max())
    torch.testing.assert_close(J[0], J[1])
    # the nodal responses themselves (linear: exact), sparse and dense solvers agree
    U = gripper_responses(nodes0[None], tets, fixed, gripped, nu=0.4)
    Ud = gripper_responses(nodes0[None], tets, fixed, gripped, nu=0.4, solver="dense")
    ref = skfem_solve(skfem, mesh, fixed, gripped, np.array([[0, 0, 0], [0, 1.0, 0], [0, 0, 0]]))
    np.testing.assert_allclose(U[0, 4].numpy(), ref, atol=1e-12)
    torch.testing.assert_close(U, Ud)
    # mu cancels in displacement control
    torch.testing.assert_close(
        gripper_responses(nodes0[None], tets, fixed, gripped, mu=1234.5, nu=0.4), U)


def test_online_fem_servo_closed_loop_and_cond():
    skfem, mesh, fixed, gripped = box_problem()
    nodes0 = torch.tensor(mesh.p.T)
    tets = torch.tensor(mesh.t.T)
    watch = torch.tensor([i for i in range(nodes0.shape[0]) if i not in set(fixed.tolist())])

    def observe(x):
        return x[:, watch].flatten(1)

    # linear plant from the independent solver: nodes = rest + sum_k U_k p_k
    U = np.stack([skfem_solve(skfem, mesh, fixed, gripped, np.eye(9)[k].reshape(3, 3))
                  for k in range(9)])  # (9, V, 3)
    U = torch.tensor(U)

    def plant(p):  # p (B, 3, 3)
        return nodes0 + torch.einsum("kvc,bk->bvc", U, p.flatten(1))

    p_target = torch.tensor([[[0.002, -0.001, 0.003], [0.0, 0.002, -0.001],
                              [0.001, 0.0, 0.002]]], dtype=torch.float64)
    target = observe(plant(p_target))
    servo = OnlineFEMServo(tets, fixed, gripped, observe, nu=0.4, gain=0.8, max_step=0.002,
                           rest_nodes=nodes0, linearize="rest")
    p = torch.zeros(1, 3, 3, dtype=torch.float64)
    errs = []
    for _ in range(25):
        cmd, info = servo(None, target, p, nodes=plant(p))
        torch.testing.assert_close(info.jacobian_condition, torch.linalg.cond(info.jacobian))
        errs.append(info.error.item())
        p = p + cmd
    assert errs[-1] < 1e-8 * errs[0]
    assert all(b <= a + 1e-15 for a, b in zip(errs, errs[1:], strict=False))
    # re-linearising about the current (deformed) nodes still converges on this plant
    servo_c = OnlineFEMServo(tets, fixed, gripped, observe, nu=0.4, gain=0.8)
    p = torch.zeros(1, 3, 3, dtype=torch.float64)
    for _ in range(25):
        cmd, info = servo_c(None, target, p, nodes=plant(p))
        p = p + cmd
    assert info.error.item() < 1e-6 * errs[0]
    with pytest.raises(ShapeError, match="nodes"):
        servo(None, target, p, nodes=nodes0)
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(None, target, torch.zeros(1, 2, 3), nodes=plant(p))
    with pytest.raises(ShapeError, match="target"):
        servo(None, make_signal(torch.zeros(1, 2, 8)), p, nodes=plant(p))
    # non-finite gripper points or observations raise (they gave a finite command, or NaN
    # reached the SVD)
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(None, target, torch.full_like(p, math.nan), nodes=plant(p))
    nan_view = OnlineFEMServo(tets, fixed, gripped, lambda x: observe(x) * math.nan, nu=0.4,
                              rest_nodes=nodes0, linearize="rest")
    with pytest.raises(ShapeError, match=r"observe\(nodes\)"):
        nan_view(None, target, p, nodes=plant(p))


def test_online_fem_from_sim_scene():
    """The Jacobian equals finite differences of the library's own linear plant."""
    try:
        from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
        mesh = TetMesh.load(default_mesh_path("liver"))
        scene = Scene(mesh, material="linear", nu=0.4, batch_size=1)
    except (ImportError, AttributeError, FileNotFoundError) as exc:  # written in parallel
        pytest.skip(f"sim plant not available: {exc}")
    surf = torch.as_tensor(mesh.surface_nodes()[:40])

    def observe(x):
        return x[:, surf].flatten(1)

    servo = OnlineFEMServo.from_scene(scene, observe, eps=1e-4)
    base_nodes = torch.as_tensor(scene.nodes, dtype=torch.float64)
    J, f0 = servo.interaction_jacobian(base_nodes)
    G = len(scene.gripped_nodes)
    eps = 1e-4
    cols = []
    for k in range(3 * G):
        delta = torch.zeros(1, G, 3, dtype=torch.float64)
        delta[0, k // 3, k % 3] = eps
        moved = torch.as_tensor(scene.move_grippers(delta), dtype=torch.float64)
        cols.append((observe(moved) - f0) / eps)
        scene.move_grippers(-delta)
    J_fd = torch.stack(cols, -1)
    torch.testing.assert_close(J, J_fd, rtol=1e-5, atol=1e-6 * J_fd.abs().max().item())
    # the comparison is sensitive: a wrong Poisson's ratio gives a different Jacobian
    J_wrong, _ = OnlineFEMServo.from_scene(scene, observe, nu=0.2).interaction_jacobian(
        base_nodes)
    assert (J_wrong - J_fd).abs().max() > 1e-3 * J_fd.abs().max()



def test_dwt_jac_threshold_and_exploration_within_max_step():
    """threshold >= 1 trusted no coefficient (the controller sat still, no error); the
    exploration moves ignored max_step (5 px with max_step = 1)."""
    from torch_dwtbem.baselines import DWTJacServo

    for bad in (1.0, 2.0, -0.1, float("nan")):
        with pytest.raises(ShapeError, match=r"threshold: expected a number in \[0, 1\)"):
            DWTJacServo(threshold=bad)
    servo = DWTJacServo(levels=2, exploration_size=5.0, max_step=1.0)
    move = servo._exploration_move(0, 1, 3, 2, torch.zeros(1, dtype=torch.float64))
    assert float(move.norm(dim=-1).max()) == 1.0
