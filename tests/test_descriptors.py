"""WaveletShape: coefficients vs PyWavelets, nodes = block means, masks, metrics."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import pywt
import torch
from conftest import tolerance

from torch_dwtbem import ShapeError, WaveletShape
from torch_dwtbem.signals import ShapeSignal


def _signal(values, mask=None, kind="contour"):
    if mask is None:
        mask = torch.ones((values.shape[0], *values.shape[2:]), dtype=torch.bool,
                          device=values.device)
    comp = mask.flatten(1).to(values.dtype).mean(1)
    return ShapeSignal(values, mask, comp, kind)


def _block_means_1d(values, q):  # (B, C, N) -> (B, N / 2**q, C)
    b, c, n = values.shape
    return values.reshape(b, c, n >> q, 2**q).mean(-1).movedim(1, -1)


def _block_means_2d(values, q):  # (B, C, H, W) -> (B, H / 2**q, W / 2**q, C)
    b, c, h, w = values.shape
    k = 2**q
    return values.reshape(b, c, h // k, k, w // k, k).mean((3, 5)).movedim(1, -1)


def test_coeffs_and_masks_1d(device, dtype):
    v = torch.randn(3, 2, 64, dtype=dtype, device=device)
    mask = torch.rand(3, 64, device=device) > 0.3
    shape = WaveletShape.from_signal(_signal(v, mask), 4)
    ref = pywt.wavedec(v.cpu().double().numpy(), "haar", level=4)
    for a, b in zip(shape.coeffs, ref, strict=True):
        torch.testing.assert_close(a, torch.as_tensor(b, dtype=dtype, device=device),
                                   **tolerance(dtype))
    assert len(shape.masks) == 5
    for i, m in enumerate(shape.masks):
        j = 4 if i == 0 else 5 - i
        ref_m = mask.to(dtype).reshape(3, -1, 2**j).mean(-1)
        torch.testing.assert_close(m, ref_m)
        assert m.shape == (3, shape.coeffs[i].shape[-1])


@pytest.mark.parametrize("levels", [1, 3, 5])
def test_nodes_are_block_means_1d(device, dtype, levels):
    v = torch.randn(2, 3, 32, dtype=dtype, device=device)
    shape = WaveletShape.from_signal(_signal(v, kind="curve"), levels)
    # level J: 2^(-J/2) a_J equals the block means
    torch.testing.assert_close(2.0 ** (-levels / 2) * shape.coeffs[0].movedim(1, -1),
                               _block_means_1d(v, levels), **tolerance(dtype))
    for q in range(levels + 1):  # finer levels: inverse transform with details down to Q
        nodes = shape.nodes(q)
        assert nodes.shape == (2, 32 >> q, 3)
        torch.testing.assert_close(nodes, _block_means_1d(v, q), **tolerance(dtype))
    torch.testing.assert_close(shape.nodes(0), v.movedim(1, -1), **tolerance(dtype))


def test_nodes_and_masks_2d(device, dtype):
    v = torch.randn(2, 3, 16, 8, dtype=dtype, device=device)
    mask = torch.rand(2, 16, 8, device=device) > 0.5
    shape = WaveletShape.from_signal(_signal(v, mask, "surface"), 3)
    ref = pywt.wavedec2(v.cpu().double().numpy(), "haar", level=3)
    torch.testing.assert_close(shape.coeffs[0], torch.as_tensor(ref[0], dtype=dtype,
                                                                device=device), **tolerance(dtype))
    for q in range(4):
        torch.testing.assert_close(shape.nodes(q), _block_means_2d(v, q), **tolerance(dtype))
        k = 2**q
        frac = mask.to(dtype).reshape(2, 16 // k, k, 8 // k, k).mean((2, 4))
        torch.testing.assert_close(shape.fraction(q), frac)
        assert torch.equal(shape.node_mask(q), frac > 0.5)
        assert torch.equal(shape.node_mask(q, threshold=0.0), frac > 0)


def test_node_mask_hand_case():
    v = torch.randn(1, 2, 8, dtype=torch.float64)
    mask = torch.tensor([[1, 1, 1, 0, 0, 0, 0, 1]], dtype=torch.bool)
    shape = WaveletShape.from_signal(_signal(v, mask), 2)
    assert shape.node_mask(2).tolist() == [[True, False]]  # fractions 0.75, 0.25
    assert shape.node_mask(1).tolist() == [[True, False, False, False]]  # 1, .5, 0, .5
    assert shape.node_mask(1, threshold=0.4).tolist() == [[True, True, False, True]]
    assert shape.node_mask(0).tolist() == mask.tolist()


def test_duck_typed_signal_and_missing_mask():
    v = torch.randn(2, 2, 16, dtype=torch.float64)
    sig = SimpleNamespace(values=v, mask=None, kind="contour", completeness=torch.ones(2))
    shape = WaveletShape.from_signal(sig, 2)
    assert shape.node_mask(2).all() and shape.fraction(0).shape == (2, 16)
    assert shape.dim == 1 and shape.kind == "contour" and shape.batch_size == 2


def test_distances_identity_translation_and_rms(dtype):
    v = torch.randn(3, 2, 64, dtype=dtype) * 10
    a = WaveletShape.from_signal(_signal(v), 4)
    torch.testing.assert_close(a.distance(a), torch.zeros(3, dtype=dtype))
    torch.testing.assert_close(a.rms_distance(a), torch.zeros(3, dtype=dtype))
    t = torch.tensor([3.0, -4.0], dtype=dtype)
    b = WaveletShape.from_signal(_signal(v + t[:, None]), 4)
    # translation: only the approximation differs, by |t| in every block
    torch.testing.assert_close(a.distance(b), torch.full((3,), 5.0, dtype=dtype),
                               **tolerance(dtype, 100))
    torch.testing.assert_close(a.rms_distance(b), torch.full((3,), 5.0, dtype=dtype),
                               **tolerance(dtype, 100))
    w = torch.randn(3, 2, 64, dtype=dtype)
    c = WaveletShape.from_signal(_signal(v + w), 4)
    ref = (w.square().sum(1).mean(1)).sqrt()
    torch.testing.assert_close(a.rms_distance(c), ref, **tolerance(dtype, 100))
    assert (a.distance(c) > 0).all()
    # explicit weights: only the approximation = RMS of block-mean differences
    only_a = a.distance(c, weights=[1, 0, 0, 0, 0])
    ref_a = (_block_means_1d(w, 4).square().sum(-1).mean(1)).sqrt()
    torch.testing.assert_close(only_a, ref_a, **tolerance(dtype, 100))
    per = a.level_distances(c)
    assert per.shape == (3, 5)
    torch.testing.assert_close(a.distance(c), per @ a.default_weights(), **tolerance(dtype))


def test_masked_samples_are_ignored():
    torch.manual_seed(1)
    v = torch.randn(2, 2, 64, dtype=torch.float64)
    mask = torch.ones(2, 64, dtype=torch.bool)
    mask[:, 16:32] = False  # one whole level-4 block unobserved
    a = WaveletShape.from_signal(_signal(v, mask), 4)
    target = WaveletShape.from_signal(_signal(v + 0.1 * torch.randn_like(v)), 4)
    d0, r0 = a.distance(target), a.rms_distance(target)
    v2 = v.clone()
    v2[:, :, 16:32] += 100.0 * torch.randn(2, 2, 16, dtype=torch.float64)
    a2 = WaveletShape.from_signal(_signal(v2, mask), 4)
    torch.testing.assert_close(a2.distance(target), d0)
    torch.testing.assert_close(a2.rms_distance(target), r0)
    # the mask of either side counts: swapping the roles gives the same numbers
    torch.testing.assert_close(target.distance(a2), d0)
    # a fully unobserved shape contributes 0, not NaN
    none = WaveletShape.from_signal(_signal(v, torch.zeros(2, 64, dtype=torch.bool)), 4)
    assert torch.equal(none.distance(target), torch.zeros(2, dtype=torch.float64))
    assert torch.equal(none.rms_distance(target), torch.zeros(2, dtype=torch.float64))


def test_surface_distance_and_broadcast_batch():
    v = torch.randn(3, 3, 8, 8, dtype=torch.float64)
    a = WaveletShape.from_signal(_signal(v, kind="surface"), 2)
    tgt = WaveletShape.from_signal(_signal(v[:1] + 0.5, kind="surface"), 2)
    d = a.distance(tgt)
    assert d.shape == (3,) and torch.isfinite(d).all()
    torch.testing.assert_close(d[0], torch.tensor(0.5 * 3**0.5, dtype=torch.float64))
    loop = torch.stack([WaveletShape.from_signal(_signal(v[i:i + 1], kind="surface"), 2)
                        .distance(tgt)[0] for i in range(3)])
    torch.testing.assert_close(d, loop)
    # translation in 3D gives its length for the RMS distance
    torch.testing.assert_close(a.rms_distance(tgt)[0], torch.tensor(0.5 * 3**0.5,
                                                                    dtype=torch.float64))


def test_distances_are_differentiable():
    v = torch.randn(2, 2, 16, dtype=torch.float64, requires_grad=True)
    mask = torch.ones(2, 16, dtype=torch.bool)
    mask[0, :3] = False
    tgt = WaveletShape.from_signal(_signal(torch.randn(2, 2, 16, dtype=torch.float64)), 2)

    def f(x):
        s = WaveletShape.from_signal(_signal(x, mask), 2)
        return s.distance(tgt), s.rms_distance(tgt), s.nodes(1)

    assert torch.autograd.gradcheck(f, (v,))
    # at zero distance the gradient is zero, not NaN
    x = tgt.signal.values.clone().requires_grad_()
    s = WaveletShape.from_signal(_signal(x), 2)
    (s.distance(tgt).sum() + s.rms_distance(tgt).sum()).backward()
    assert torch.equal(x.grad, torch.zeros_like(x))


def test_bad_inputs():
    v = torch.randn(2, 2, 16)
    with pytest.raises(ShapeError, match=r"signal.mask: expected \(2, 16\), got \(2, 8\)"):
        WaveletShape.from_signal(SimpleNamespace(values=v, mask=torch.ones(2, 8, dtype=bool),
                                                 kind="curve"), 2)
    with pytest.raises(ShapeError, match="signal.values: expected"):
        WaveletShape.from_signal(SimpleNamespace(values=torch.randn(2, 16), mask=None,
                                                 kind="curve"), 2)
    with pytest.raises(ShapeError, match="signal: expected an object with a .values"):
        WaveletShape.from_signal(np.zeros((2, 2, 16)), 2)
    with pytest.raises(ShapeError, match="signal.values: expected a length divisible"):
        WaveletShape.from_signal(_signal(torch.randn(2, 2, 12)), 3)
    with pytest.raises(ShapeError, match="levels: expected an int >= 1"):
        WaveletShape.from_signal(_signal(v), 0)
    a = WaveletShape.from_signal(_signal(v), 2)
    with pytest.raises(ShapeError, match="other: expected a WaveletShape with levels=2"):
        a.distance(WaveletShape.from_signal(_signal(v), 3))
    with pytest.raises(ShapeError, match=r"weights: expected \(3,\), got \(2,\)"):
        a.distance(a, weights=[1.0, 0.5])
    for bad in ([1.0, float("nan"), 1.0], [1.0, -0.5, 1.0]):  # (NaN gave a NaN distance)
        with pytest.raises(ShapeError, match="weights: expected finite values >= 0"):
            a.distance(a, weights=bad)
    with pytest.raises(ShapeError, match=r"level: expected an int in \[0, 2\], got 3"):
        a.nodes(3)
    with pytest.raises(ShapeError, match="other: expected a WaveletShape, got"):
        a.rms_distance(v)
