"""A first call under ``torch.inference_mode()`` must not break later calls.

The library caches constants, topology tensors and buffers at module level; a cache first
filled inside inference mode used to hold inference tensors, after which every call outside
it failed ("Inplace update to inference tensor outside InferenceMode", "Inference tensors
cannot be saved for backward"). Run in a fresh interpreter: the caches must start empty.
"""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import math, torch
    from torch_dwtbem import BEM, ShapeServo, ShapeSignal
    from torch_dwtbem.bem import Boundary

    D = torch.float64
    th = torch.arange(32, dtype=D) * (2 * math.pi / 32)
    ring = torch.stack([40 * th.cos(), 25 * th.sin()], -1)[None]
    p = torch.tensor([[[0.0, 0.0], [10.0, 5.0]]], dtype=D)

    def cube(n=3):  # a closed quad surface around the origin, outward faces
        g = torch.linspace(-1, 1, n + 1, dtype=D).tolist()
        nodes, faces, index = [], [], {}
        def node(x):
            key = tuple(round(v, 9) for v in x)
            if key not in index:
                index[key] = len(nodes)
                nodes.append(list(key))
            return index[key]
        for axis in range(3):
            other = [a for a in range(3) if a != axis]
            for sign in (-1.0, 1.0):
                for i in range(n):
                    for j in range(n):
                        quad = []
                        for a, b in ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)):
                            x = [0.0, 0.0, 0.0]
                            x[axis], x[other[0]], x[other[1]] = sign, g[a], g[b]
                            quad.append(node(x))
                        # (e_o0 x e_o1 = -e_1 for axis 1: flip it to face outward)
                        outward = sign * (-1.0 if axis == 1 else 1.0) > 0
                        faces.append(quad if outward else quad[::-1])
        return torch.tensor(nodes, dtype=D)[None], torch.tensor(faces)

    def contour(shift=0.0):
        t = torch.arange(512, dtype=D) * (2 * math.pi / 512)
        pts = torch.stack([150 * t.cos() + 400 + shift,
                           100 * (1 + 0.04 * torch.cos(3 * t)) * t.sin() + 300], -1)[None]
        return ShapeSignal.contour(pts, 128)

    grippers = torch.tensor([[[400.0, 300.0], [460.0, 320.0], [340.0, 270.0]]], dtype=D)

    def run_all():
        out = []
        closed = Boundary.polyline(ring, True)
        out.append(BEM(nu=0.3, learnable=False).jacobian(closed, p))
        out.append(BEM(nu=0.3).jacobian(closed, p))
        out.append(BEM(nu=0.3).precompute(closed, p).jacobian(0.3))
        out.append(BEM(nu=0.3).jacobian(Boundary.polyline(ring[:, :20], False), p))
        nodes, faces = cube()
        out.append(BEM(nu=0.3).jacobian(Boundary.mesh(nodes, faces), torch.zeros(1, 1, 3, dtype=D)))
        servo = ShapeServo(levels=3, gain=2.0)  # online gain and nu: the estimator's path
        for k in range(3):
            command, _ = servo(contour(2.0 * k), contour(10.0), grippers)
        out.append(command.linear)
        fixed = ShapeServo(levels=3, gain=2.0, adapt_gain=False, estimator=None)
        out.append(fixed(contour(), contour(10.0), grippers)[0].linear)
        return out

    with torch.inference_mode():
        first = run_all()
    later = run_all()  # raised before the fix
    for a, b in zip(first, later, strict=True):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12), float((a - b).abs().max())
    bem = BEM(nu=0.3)  # autograd through cached tensors first built in inference mode
    bem.jacobian(Boundary.polyline(ring, True), p).sum().backward()
    grads = [q.grad for q in bem.parameters()]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    print("ok")
""")


def test_first_call_in_inference_mode_leaves_later_calls_working():
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().endswith("ok")


def test_servo_episode_steps_in_and_out_of_inference_mode():
    """An episode stepped partly under inference_mode (an evaluation pass) crashed on its next
    ordinary step: its levels, counters and windows were inference tensors updated in place.
    The mixed episode now gives the commands of an ordinary one, for every servo option."""
    import math

    import torch

    from torch_dwtbem import ShapeServo, ShapeSignal

    P = 64
    th = torch.arange(P, dtype=torch.float64) * (2 * math.pi / P)

    def outline(r2):
        r = 100 + r2 * torch.cos(2 * th)
        return torch.stack([1.3 * r * th.cos() + 300, r * th.sin() + 200], -1)[None]

    tgt = ShapeSignal.contour(outline(8.0), P)
    for kw in ({}, dict(adapt_gain=False, estimator=None), dict(model_update="broyden"),
               dict(momentum=0.5, hold_margin=0.25)):
        mixed = ShapeServo(levels=3, gain=2.0, max_step=20.0, **kw)
        plain = ShapeServo(levels=3, gain=2.0, max_step=20.0, **kw)
        cur = outline(0.0)
        grip = torch.tensor([[[300.0, 200.0], [350.0, 220.0], [260.0, 180.0]]],
                            dtype=torch.float64)
        for k in range(7):
            with torch.inference_mode(k % 3 == 0):
                cmd, _ = mixed(ShapeSignal.contour(cur.clone(), P), tgt, grip.clone())
            ref, _ = plain(ShapeSignal.contour(cur, P), tgt, grip)
            torch.testing.assert_close(cmd.linear.clone(), ref.linear, rtol=0, atol=0)
            cur = cur + 0.3 * (outline(8.0) - cur)
            grip = grip + ref.linear


def test_gradient_rows_and_kept_boundaries_under_inference_mode():
    """The BEM's displacement gradient (and so the servo's "bem" rotation) failed under
    inference_mode: its forward-mode derivatives got no tangents there. And a Boundary first
    used under inference_mode kept inference coefficients, so a later call through it that
    autograd records failed ("Inference tensors cannot be saved for backward")."""
    import math

    import torch

    from torch_dwtbem import BEM
    from torch_dwtbem.bem import Boundary

    th = torch.arange(32, dtype=torch.float64) * (2 * math.pi / 32)
    nodes = torch.stack([40 * th.cos(), 25 * th.sin()], -1)[None]
    pts = torch.tensor([[[0.0, 0.0], [10.0, 5.0]]], dtype=torch.float64)
    u = torch.randn(1, 32, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    bem = BEM(nu=0.3)
    with torch.no_grad():
        ref = bem.displacement_gradient(Boundary.polyline(nodes, True), u, pts)
    bnd = Boundary.polyline(nodes, True)
    with torch.inference_mode():
        got = bem.displacement_gradient(bnd, u, pts)
        bem.jacobian(bnd, pts)
    torch.testing.assert_close(got.clone(), ref, rtol=0, atol=0)
    p = pts.clone().requires_grad_()
    (g,) = torch.autograd.grad(bem(bnd, u, p).sum(), p)  # through the kept boundary
    (g_ref,) = torch.autograd.grad(bem(Boundary.polyline(nodes, True), u, p).sum(), p)
    torch.testing.assert_close(g, g_ref, rtol=0, atol=0)
