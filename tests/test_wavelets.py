"""Haar DWT/IDWT against PyWavelets, round trips, paths, modules, gradients, mask propagation."""

from __future__ import annotations

import numpy as np
import pytest
import pywt
import torch
from conftest import tolerance

from torch_dwtbem import (
    HaarDWT1d,
    HaarDWT2d,
    HaarIDWT1d,
    HaarIDWT2d,
    ShapeError,
    haar_dwt1d,
    haar_dwt2d,
    haar_idwt1d,
    haar_idwt2d,
    propagate_mask1d,
    propagate_mask2d,
)
from torch_dwtbem.wavelets import Detail2d, haar_filters2d

PATHS_1D = ["slice", "conv", "matrix"]
PATHS_2D = ["slice", "conv"]


def _close(a: torch.Tensor, b, dtype) -> None:
    b = torch.as_tensor(np.asarray(b), dtype=a.dtype, device=a.device)
    torch.testing.assert_close(a, b, **tolerance(dtype))


def _flat2d(coeffs):
    yield coeffs[0]
    for det in coeffs[1:]:
        yield from det


# ---------------------------------------------------------------- PyWavelets reference


@pytest.mark.parametrize("path", ["auto", *PATHS_1D])
def test_dwt1d_matches_pywt_every_level(device, dtype, path):
    n = 64
    x = torch.randn(3, 2, n, dtype=dtype, device=device)
    ref_in = x.cpu().double().numpy()
    for levels in range(1, int(np.log2(n)) + 1):
        out = haar_dwt1d(x, levels, path=path)
        ref = pywt.wavedec(ref_in, "haar", level=levels)
        assert len(out) == len(ref) == levels + 1
        for a, b in zip(out, ref, strict=True):
            assert a.device == x.device and a.dtype == dtype
            _close(a, b, dtype)
        back = haar_idwt1d(out, path=path)
        _close(back, pywt.waverec(ref, "haar"), dtype)
        torch.testing.assert_close(back, x, **tolerance(dtype))


@pytest.mark.parametrize("path", ["auto", *PATHS_2D])
def test_dwt2d_matches_pywt_every_level(device, dtype, path):
    h, w = 16, 32
    x = torch.randn(2, 3, h, w, dtype=dtype, device=device)
    ref_in = x.cpu().double().numpy()
    for levels in range(1, int(np.log2(min(h, w))) + 1):
        out = haar_dwt2d(x, levels, path=path)
        ref = pywt.wavedec2(ref_in, "haar", level=levels)
        assert len(out) == len(ref) == levels + 1
        _close(out[0], ref[0], dtype)
        for det, rdet in zip(out[1:], ref[1:], strict=True):
            assert isinstance(det, Detail2d)
            for a, b in zip(det, rdet, strict=True):
                assert a.device == x.device and a.dtype == dtype
                _close(a, b, dtype)
        back = haar_idwt2d(out, path=path)
        _close(back, pywt.waverec2(ref, "haar"), dtype)
        torch.testing.assert_close(back, x, **tolerance(dtype))


def test_pywt_style_unpacking_and_hand_values():
    # one level by hand: a = (x0 + x1) / sqrt 2, d = (x0 - x1) / sqrt 2
    cA, cD = haar_dwt1d(torch.tensor([1.0, 3.0, 4.0, 8.0], dtype=torch.float64), 1)
    s = 2**-0.5
    torch.testing.assert_close(cA, torch.tensor([4 * s, 12 * s], dtype=torch.float64))
    torch.testing.assert_close(cD, torch.tensor([-2 * s, -4 * s], dtype=torch.float64))
    x = torch.tensor([[1.0, 2.0], [3.0, 5.0]], dtype=torch.float64)
    cA, (cH, cV, cD) = haar_dwt2d(x, 1)
    # cH: high-pass along rows, cV: along columns (PyWavelets' dwt2 convention)
    assert cA.item() == pytest.approx(11 / 2)
    assert cH.item() == pytest.approx((1 + 2 - 3 - 5) / 2)
    assert cV.item() == pytest.approx((1 - 2 + 3 - 5) / 2)
    assert cD.item() == pytest.approx((1 - 2 - 3 + 5) / 2)


def test_any_leading_dims_and_batch_equals_loop():
    x = torch.randn(2, 3, 4, 32, dtype=torch.float64)
    out = haar_dwt1d(x, 3)
    assert [c.shape for c in out] == [(2, 3, 4, 4), (2, 3, 4, 4), (2, 3, 4, 8), (2, 3, 4, 16)]
    for idx in np.ndindex(2, 3, 4):
        single = haar_dwt1d(x[idx], 3)
        for a, b in zip(out, single, strict=True):
            torch.testing.assert_close(a[idx], b, rtol=1e-12, atol=1e-12)
    x1 = torch.randn(32, dtype=torch.float64)  # no batch dim at all
    torch.testing.assert_close(haar_idwt1d(haar_dwt1d(x1, 5)), x1)
    y = torch.randn(3, 2, 8, 8, dtype=torch.float64)
    out2 = haar_dwt2d(y, 2)
    for i in range(3):
        for a, b in zip(_flat2d(out2), _flat2d(haar_dwt2d(y[i], 2)), strict=True):
            torch.testing.assert_close(a[i], b, rtol=1e-12, atol=1e-12)
    y1 = torch.randn(8, 16, dtype=torch.float64)
    torch.testing.assert_close(haar_idwt2d(haar_dwt2d(y1, 3)), y1)


def test_batch_sizes_one_and_three(dtype):
    for b in (1, 3):
        x = torch.randn(b, 2, 16, dtype=dtype)
        assert haar_dwt1d(x, 2)[0].shape == (b, 2, 4)
        assert haar_dwt2d(torch.randn(b, 3, 8, 8, dtype=dtype), 2)[0].shape == (b, 3, 2, 2)


# ---------------------------------------------------------------- paths, modules, gradients


def test_paths_agree(device, dtype):
    x = torch.randn(5, 2, 128, dtype=dtype, device=device)
    ref = haar_dwt1d(x, 4, path="slice")
    for p in ("conv", "matrix"):
        for a, b in zip(haar_dwt1d(x, 4, path=p), ref, strict=True):
            torch.testing.assert_close(a, b, **tolerance(dtype))
        torch.testing.assert_close(haar_idwt1d(ref, path=p), haar_idwt1d(ref, path="slice"),
                                   **tolerance(dtype))
    y = torch.randn(2, 3, 16, 16, dtype=dtype, device=device)
    ref2 = haar_dwt2d(y, 3, path="slice")
    for a, b in zip(_flat2d(haar_dwt2d(y, 3, path="conv")), _flat2d(ref2), strict=True):
        torch.testing.assert_close(a, b, **tolerance(dtype))
    torch.testing.assert_close(haar_idwt2d(ref2, path="conv"), haar_idwt2d(ref2, path="slice"),
                               **tolerance(dtype))


@pytest.mark.parametrize("path", ["auto", *PATHS_1D])
def test_modules_equal_functions(device, dtype, path):
    x = torch.randn(3, 2, 32, dtype=dtype, device=device)
    dwt, idwt = HaarDWT1d(3, path=path).to(device), HaarIDWT1d(path=path).to(device)
    c = dwt(x)
    for a, b in zip(c, haar_dwt1d(x, 3, path=path), strict=True):
        torch.testing.assert_close(a, b, **tolerance(dtype))
    torch.testing.assert_close(idwt(c), haar_idwt1d(c, path=path), **tolerance(dtype))
    if path != "matrix":
        y = torch.randn(2, 3, 8, 16, dtype=dtype, device=device)
        dwt2, idwt2 = HaarDWT2d(2, path=path).to(device), HaarIDWT2d(path=path).to(device)
        c2 = dwt2(y)
        for a, b in zip(_flat2d(c2), _flat2d(haar_dwt2d(y, 2, path=path)), strict=True):
            torch.testing.assert_close(a, b, **tolerance(dtype))
        torch.testing.assert_close(idwt2(c2), y, **tolerance(dtype))


def test_module_buffers_repr_and_to():
    m = HaarDWT1d(4, path="conv")
    assert "levels=4" in repr(m) and "conv" in repr(m)
    assert "levels=2" in repr(HaarDWT2d(2))
    assert dict(m.named_buffers())["weight"].shape == (2, 1, 2)
    assert HaarIDWT2d().weight.shape == (4, 1, 2, 2)
    m64 = m.to(torch.float64)
    assert m64.weight.dtype == torch.float64
    # the buffers are the PyWavelets filters (reversed for correlation)
    w = pywt.Wavelet("haar")
    torch.testing.assert_close(m64.weight[0, 0], torch.tensor(w.dec_lo[::-1], dtype=torch.float64))
    torch.testing.assert_close(m64.weight[1, 0], torch.tensor(w.dec_hi[::-1], dtype=torch.float64))
    if torch.cuda.is_available():
        assert HaarDWT2d(1).to("cuda").weight.device.type == "cuda"


@pytest.mark.parametrize("path", PATHS_1D)
def test_gradcheck_1d(path):
    x = torch.randn(2, 16, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: tuple(haar_dwt1d(t, 3, path=path)), (x,))
    c = [t.detach().requires_grad_() for t in haar_dwt1d(x.detach(), 2)]
    assert torch.autograd.gradcheck(lambda *cs: haar_idwt1d(list(cs), path=path), tuple(c))


@pytest.mark.parametrize("path", PATHS_2D)
def test_gradcheck_2d(path):
    x = torch.randn(2, 8, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: tuple(_flat2d(haar_dwt2d(t, 2, path=path))), (x,))
    cA, (cH, cV, cD) = [c.detach() if isinstance(c, torch.Tensor) else c
                        for c in haar_dwt2d(x.detach(), 1)]
    ins = tuple(t.clone().requires_grad_() for t in (cA, cH, cV, cD))
    assert torch.autograd.gradcheck(
        lambda a, h, v, d: haar_idwt2d([a, (h, v, d)], path=path), ins)


def test_integer_and_numpy_inputs_become_float64():
    out = haar_dwt1d(torch.arange(8), 1)
    assert out[0].dtype == torch.float64
    out = haar_dwt1d(np.arange(8.0), 2)
    _close(out[0], pywt.wavedec(np.arange(8.0), "haar", level=2)[0], torch.float64)


# ---------------------------------------------------------------- bad input


def test_bad_inputs_raise_shape_error():
    with pytest.raises(ShapeError, match=r"x: expected a length divisible by 2\*\*levels = 8"):
        haar_dwt1d(torch.randn(2, 12), 3)
    with pytest.raises(ShapeError, match="levels: expected an int >= 1, got 0"):
        haar_dwt1d(torch.randn(2, 16), 0)
    with pytest.raises(ShapeError, match="levels: expected an int >= 1, got 1.5"):
        haar_dwt1d(torch.randn(2, 16), 1.5)
    with pytest.raises(ShapeError, match="levels"):
        HaarDWT1d(0)
    with pytest.raises(ShapeError, match=r"x: expected \(\.\.\., N\)"):
        haar_dwt1d(torch.tensor(1.0), 1)
    with pytest.raises(ShapeError, match=r"x: expected \(\.\.\., H, W\)"):
        haar_dwt2d(torch.randn(8), 1)
    with pytest.raises(ShapeError, match=r"x \(width\): expected a length divisible"):
        haar_dwt2d(torch.randn(8, 6), 2)
    for path in ("slice", "conv", "matrix"):
        bad = torch.randn(2, 16)
        bad[1, 3] = float("nan")
        with pytest.raises(ShapeError, match="x: expected finite values"):
            haar_dwt1d(bad, 2, path=path)
    bad = torch.randn(4, 4)
    bad[0, 0] = float("inf")
    with pytest.raises(ShapeError, match="x: expected finite values"):
        haar_dwt2d(bad, 1)
    with pytest.raises(ShapeError, match="path: expected one of"):
        haar_dwt1d(torch.randn(4), 1, path="fft")
    with pytest.raises(ShapeError, match="path"):
        haar_dwt2d(torch.randn(4, 4), 1, path="matrix")
    with pytest.raises(ShapeError, match="x: expected a real floating tensor"):
        haar_dwt1d(torch.randn(4, dtype=torch.complex64), 1)
    # huge but finite values are not mistaken for NaN by the cheap finiteness check: they
    # are named as an overflow (inf used to come back), in a detail band too
    big = torch.full((4,), 1e308, dtype=torch.float64)
    with pytest.raises(ShapeError, match="x: the Haar transform overflowed torch.float64"):
        haar_dwt1d(big, 2, path="slice")
    with pytest.raises(ShapeError, match="overflowed torch.float32"):
        haar_dwt1d(torch.tensor([3e38, -3e38, 0.0, 0.0]), 1)  # cA finite, cD inf
    with pytest.raises(ShapeError, match="overflowed torch.float32"):
        haar_dwt2d(torch.full((2, 2), 3e38), 1)
    with pytest.raises(ShapeError, match="coeffs: the Haar transform overflowed"):
        haar_idwt1d([torch.full((2,), 3e38), torch.full((2,), -3e38)])
    with pytest.raises(ShapeError, match="coeffs: the Haar transform overflowed"):
        haar_idwt2d([torch.full((1, 1), 3e38), (torch.full((1, 1), 3e38),) * 3])
    large = haar_dwt1d(torch.full((4,), 1e307, dtype=torch.float64), 2)  # no overflow
    assert bool(torch.isfinite(large[0]).all())


def test_modules_cast_to_float64_keep_float64_filters():
    """Found by an ML user's audit: ``.double()`` cast the float32-rounded sqrt(1/2) buffer
    up, and the 1D conv path then ran at float32 accuracy (round trip 2.8e-7)."""
    x = torch.randn(4, 2, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ref = pywt.wavedec(x.numpy(), "haar", level=3)
    loaded = HaarDWT1d(3, path="conv").double()
    loaded.load_state_dict(HaarDWT1d(3).state_dict())  # a float32 checkpoint
    for fwd in (HaarDWT1d(3, path="conv").double(), HaarDWT1d(3, path="conv").to(torch.float64),
                loaded):
        assert fwd.weight.dtype == torch.float64
        for got, want in zip(fwd(x), ref, strict=True):
            np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-13)
        inv = HaarIDWT1d(path="conv").double()
        assert float((inv(fwd(x)) - x).abs().max()) < 1e-13
    for two in (HaarDWT2d(2, path="conv").double(), HaarIDWT2d(path="conv").double()):
        assert torch.equal(two.weight, haar_filters2d(torch.float64))
    assert torch.equal(HaarDWT1d(2).double().float().weight, HaarDWT1d(2).weight)


def test_slice_path_does_not_overflow_where_the_coefficients_fit():
    """Its unscaled block sums reach 2^J |x| (the coefficients 2^(J/2) |x|): 64 float16
    contours at ~1,100 px with J = 6 raised an overflow that 2 contours (matrix path) did
    not."""
    y = torch.full((1, 8), 20000.0, dtype=torch.float16)
    for path in ("slice", "conv", "matrix"):
        assert float(haar_dwt1d(y, 2, path=path)[0][0, 0]) == 40000.0
    big = torch.full((1, 8), 1.2e38)
    torch.testing.assert_close(haar_dwt1d(big, 3, path="slice")[0], haar_dwt1d(big, 3, path="conv")[0])
    x = (1100 + 10 * torch.randn(64, 2, 256, generator=torch.Generator().manual_seed(0))).half()
    few, many = HaarDWT1d(6)(x[:2]), HaarDWT1d(6)(x)  # matrix, then slice
    for a, b in zip(few, many, strict=True):
        torch.testing.assert_close(a.float(), b[:2].float(), rtol=2e-3, atol=8.0)


def test_auto_path_follows_autocast_whatever_the_input_size():
    """Under autocast the slicing path (elementwise ops) kept float32 while the conv and matrix
    paths cast: the output dtype changed with the batch size."""
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for x in (torch.randn(4, 2, 64), torch.randn(64, 2, 1024)):
            c = HaarDWT1d(2)(x)
            assert c[0].dtype == torch.bfloat16 and HaarIDWT1d()(c).dtype == torch.bfloat16
        c2 = HaarDWT2d(2)(torch.randn(2, 3, 16, 16))
        assert c2[0].dtype == torch.bfloat16 and HaarIDWT2d()(c2).dtype == torch.bfloat16
    assert HaarDWT1d(2)(torch.randn(64, 2, 1024))[0].dtype == torch.float32


def test_bad_coefficient_lists_raise():
    c = haar_dwt1d(torch.randn(3, 16), 2)
    with pytest.raises(ShapeError, match=r"coeffs\[2\]: expected \(3, 8\), got \(3, 7\)"):
        haar_idwt1d([c[0], c[1], c[2][:, :7]])
    with pytest.raises(ShapeError, match=r"coeffs\[1\]: expected \(3, 4\), got \(2, 4\)"):
        haar_idwt1d([c[0], c[1][:2], c[2]])
    with pytest.raises(ShapeError, match="coeffs: expected a list"):
        haar_idwt1d([c[0]])
    with pytest.raises(ShapeError, match=r"coeffs\[1\]: expected dtype"):
        haar_idwt1d([c[0], c[1].double(), c[2]])
    c2 = haar_dwt2d(torch.randn(2, 8, 8), 2)
    with pytest.raises(ShapeError, match=r"coeffs\[1\]: expected a tuple \(cH, cV, cD\)"):
        haar_idwt2d([c2[0], c2[1][:2], c2[2]])
    with pytest.raises(ShapeError, match=r"coeffs\[2\] \(cV\): expected \(2, 4, 4\)"):
        haar_idwt2d([c2[0], c2[1], (c2[2][0], c2[2][1][:, :3], c2[2][2])])
    # cA_J alone wrong (the details agree among themselves): cA_J is blamed, not cD_J
    with pytest.raises(ShapeError, match=r"coeffs\[0\]: expected \(3, 4\) .*got \(2, 4\)"):
        haar_idwt1d([c[0][:2], c[1], c[2]])
    with pytest.raises(ShapeError, match=r"coeffs\[0\]: expected \(3, 4\) .*got \(3, 5\)"):
        haar_idwt1d([torch.zeros(3, 5), c[1], c[2]])
    with pytest.raises(ShapeError, match=r"coeffs\[0\]: expected \(2, 2, 2\) .*got \(3, 2, 2\)"):
        haar_idwt2d([torch.zeros(3, 2, 2), c2[1], c2[2]])
    nan = [t.clone() for t in c]
    nan[1][0, 0] = float("nan")
    with pytest.raises(ShapeError, match=r"coeffs\[1\]: expected finite values"):
        haar_idwt1d(nan)


# ---------------------------------------------------------------- mask propagation


def test_propagate_mask1d_hand_computation():
    m = torch.tensor([[1, 1, 1, 0, 0, 0, 1, 0]], dtype=torch.bool)
    f = propagate_mask1d(m, 2)
    assert len(f) == 3
    torch.testing.assert_close(f[2], torch.tensor([[1.0, 0.5, 0.0, 0.5]]))  # level 1 blocks
    torch.testing.assert_close(f[1], torch.tensor([[0.75, 0.25]]))  # level 2 blocks
    torch.testing.assert_close(f[0], f[1])
    # same structure as the coefficients for every level, and fractions are block means
    x = torch.randn(3, 2, 64)
    mask = torch.rand(3, 2, 64) > 0.4
    for levels in range(1, 7):
        fr = propagate_mask1d(mask, levels)
        co = haar_dwt1d(x, levels)
        assert [t.shape for t in fr] == [t.shape for t in co]
        j = levels
        ref = mask.float().reshape(3, 2, -1, 2**j).mean(-1)
        torch.testing.assert_close(fr[0], ref)
    # float masks in [0, 1] are fractions already
    torch.testing.assert_close(propagate_mask1d(torch.tensor([0.2, 0.6], dtype=torch.float64),
                                                1)[0], torch.tensor([0.4], dtype=torch.float64))


def test_propagate_mask2d_hand_computation():
    m = torch.ones(4, 4, dtype=torch.bool)
    m[0, 0] = m[0, 1] = m[3, 3] = False
    f = propagate_mask2d(m, 2)
    torch.testing.assert_close(f[0], torch.tensor([[13 / 16]]))
    assert isinstance(f[2], Detail2d)
    lvl1 = torch.tensor([[0.5, 1.0], [1.0, 0.75]])
    for band in f[2]:
        torch.testing.assert_close(band, lvl1)
    co = haar_dwt2d(torch.randn(2, 8, 16), 3)
    fr = propagate_mask2d(torch.rand(2, 8, 16) > 0.5, 3)
    assert [t.shape for t in _flat2d(fr)] == [t.shape for t in _flat2d(co)]


def test_propagate_mask_bad_input():
    with pytest.raises(ShapeError, match="mask: expected a length divisible"):
        propagate_mask1d(torch.ones(6, dtype=torch.bool), 2)
    with pytest.raises(ShapeError, match=r"mask: expected values in \[0, 1\]"):
        propagate_mask1d(torch.tensor([0.0, 2.0]), 1)
    with pytest.raises(ShapeError, match=r"mask: expected values in \[0, 1\]"):
        propagate_mask1d(torch.tensor([0.0, float("nan")]), 1)
    with pytest.raises(ShapeError, match=r"mask \(height\)"):
        propagate_mask2d(torch.ones(6, 8, dtype=torch.bool), 2)


def test_cached_matrix_first_built_in_inference_mode_supports_autograd():
    """The cached Haar analysis matrix (and conv filters) may first be built under
    torch.inference_mode; later differentiable calls must still work, and the gradient of
    sum(cA) is the analysis matrix's first-level column sums (checked against PyWavelets)."""
    n = 48  # a size no other test uses, so the cache entry is created here
    with torch.inference_mode():
        haar_dwt1d(torch.ones(1, n, dtype=torch.float64), 3, path="matrix")
        haar_dwt1d(torch.ones(1, n, dtype=torch.float64), 3, path="conv")
    for path in ("matrix", "conv"):
        x = torch.randn(2, n, dtype=torch.float64, requires_grad=True)
        cA = haar_dwt1d(x, 3, path=path)[0]
        cA.sum().backward()
        # d sum(cA_3) / dx = 2**(-3/2) for every sample (each sample is in one block)
        want = pywt.wavedec(np.ones(n), "haar", level=3)[0].sum() / n
        np.testing.assert_allclose(x.grad.numpy(), np.full((2, n), want), rtol=1e-12)


@pytest.mark.parametrize("path", ["conv", "slice", "matrix", "auto"])
def test_empty_inputs_give_empty_outputs_on_every_path(path):
    """An empty batch (or N = 0) gives PyWavelets' empty shapes (the conv path used to fail
    reshaping zero elements: "auto" picks it on a GPU)."""
    for shape in ((0, 2, 16), (3, 0)):
        x = torch.zeros(shape, dtype=torch.float64)
        coeffs = haar_dwt1d(x, 2, path=path)
        want = pywt.wavedec(x.numpy(), "haar", level=2) if x.shape[-1] else None
        if want is not None:
            assert [tuple(c.shape) for c in coeffs] == [w.shape for w in want]
        assert haar_idwt1d(coeffs, path=path).shape == x.shape
    if path != "matrix":
        x = torch.zeros(0, 8, 8, dtype=torch.float64)
        coeffs = haar_dwt2d(x, 2, path=path)
        assert coeffs[0].shape == (0, 2, 2)
        assert haar_idwt2d(coeffs, path=path).shape == x.shape


def test_python_sequences_become_float64():
    assert haar_dwt1d([1.0, 2.0, 3.0, 4.0], 1)[0].dtype == torch.float64


def test_propagate_mask_refuses_a_non_floating_dtype():
    """dtype="float32" failed as a device string; an integer dtype truncated the fractions
    to 0 and returned float32 anyway."""
    m = torch.tensor([[1.0, 0.5, 0.0, 1.0]])
    for dtype in ("float32", torch.int64):
        with pytest.raises(ShapeError, match="dtype: expected a floating torch.dtype"):
            propagate_mask1d(m, 1, dtype=dtype)
    assert propagate_mask1d(m, 1, dtype=torch.float64)[0].dtype == torch.float64


def test_transforms_run_on_meta_tensors():
    """Shape-only (meta) runs of the modules and inverses failed in the finiteness checks."""
    x = torch.zeros(2, 8, device="meta")
    assert [c.shape for c in HaarDWT1d(2)(x)] == [(2, 2), (2, 2), (2, 4)]
    assert haar_idwt1d(haar_dwt1d(x, 2)).shape == (2, 8)
    assert haar_idwt2d(haar_dwt2d(torch.zeros(1, 4, 4, device="meta"), 1)).shape == (1, 4, 4)
