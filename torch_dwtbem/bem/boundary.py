"""Boundaries for the BEM: polylines (2D contours and curves, 3D curves) and surface meshes.

A :class:`Boundary` holds batched node positions and an element connectivity shared by the
batch. Occlusion is an element mask (B, E), so a batch whose scenes see different parts of the
boundary is still one static tensor program.

Orientation contract (method.md section 1 and architecture.md): contours have positive
shoelace area, i.e. they run counter-clockwise in their (x, y) coordinates, and the outward
normal of a segment is its tangent rotated clockwise, n = (t_y, -t_x). A hole runs the other
way. Rather than trusting the caller, :meth:`Boundary.polyline` measures each closed loop's
signed area per scene and flips normals so that the loop of largest area is the outer boundary
(normals out of the body) and every other closed loop is a hole (normals into the hole, i.e.
out of the body). Open 2D curves keep n = (t_y, -t_x): the body lies to the left of the
direction of travel. Mesh faces are counter-clockwise seen from outside (right-hand normal);
a closed mesh with negative signed volume is flipped per scene.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import torch
from torch import Tensor

from .._caching import normal_tensors
from .._checks import (
    ShapeError,
    as_float_tensor,
    as_tensor_argument,
    check_finite,
    check_flag,
    check_mask,
    check_scenes,
    check_shape,
)

__all__ = ["Boundary"]


@dataclasses.dataclass(frozen=True, eq=False)
class Boundary:
    """Batched boundary: nodes (B, N, d), elements (E, 2 | 3 | 4), element_mask (B, E).

    Attributes:
        nodes: (B, N, d) node positions (d = 2 or 3).
        elements: (E, k) int64 node ids shared by the batch; k = 2 segments, 3 triangles,
            4 quadrilaterals (counter-clockwise seen from outside).
        element_mask: (B, E) bool, False = element dropped (occluded).
        closed: True when every loop is closed (polylines) or every mesh edge is shared by
            exactly two faces (meshes), before masking.
        kind: "polyline" or "mesh".
        element_loop: (E,) int64 loop index of each element (all 0 for meshes).
        orientation: (B, E) +1 / -1 normal sign per scene (see the module docstring).

    A Boundary keeps what it derives from its nodes and mask (element geometry, the closed
    forms' coefficients), keyed on their tensors' version counters: an in-place write that
    bypasses them (through ``.data``, or to a NumPy array shared with ``torch.from_numpy``)
    is not seen. Make a new Boundary after such a write.
    """

    nodes: Tensor
    elements: Tensor
    element_mask: Tensor
    closed: bool
    kind: Literal["polyline", "mesh"]
    element_loop: Tensor
    orientation: Tensor

    # ------------------------------------------------------------------ constructors
    @classmethod
    def polyline(
        cls,
        nodes: Tensor,
        closed: bool = True,
        *,
        element_mask: Tensor | None = None,
        loops=None,
    ) -> Boundary:
        """Segments between consecutive nodes, in one or several loops.

        Args:
            nodes: (B, N, d), d = 2 (contour or curve) or 3 (space curve).
            closed: close every loop (last node back to the first).
            element_mask: optional (B, E) bool, False drops the segment.
            loops: optional sequence of node counts summing to N (e.g. ``[128, 128]`` for an
                annulus: outer loop first or not, the larger one becomes the outer boundary).

        Returns:
            Boundary with E = N (closed) or N - n_loops (open) segments, loop by loop.

        Raises:
            ShapeError: wrong shapes, non-finite nodes, fewer than 3 nodes (per closed loop),
                zero-length segments, consecutive segments folding back on each other, or (2D
                closed, up to 2048 segments) crossing segments.

        Example:
            >>> th = torch.linspace(0, 6.283185, 33, dtype=torch.float64)[:-1]
            >>> b = Boundary.polyline(torch.stack([th.cos(), th.sin()], -1)[None] * 50, True)
            >>> b.num_elements, b.dim
            (32, 2)
        """
        check_shape(nodes, ["B", "N", "2|3"], "nodes")
        check_flag(closed, "closed")
        check_scenes(nodes, "nodes")
        nodes = as_float_tensor(nodes, "nodes")  # (integers: float64; complex: refused)
        check_finite(nodes, "nodes")
        B, N, d = nodes.shape
        counts = [N] if loops is None else [int(c) for c in loops]
        if sum(counts) != N or any(c < 1 for c in counts):
            raise ShapeError(f"loops: expected positive node counts summing to N = {N}, got {counts}")
        minimum = 3 if closed else 2
        if N < 3 or any(c < minimum for c in counts):
            raise ShapeError(
                f"nodes: expected at least 3 nodes (and {minimum} per loop), got N = {N}, "
                f"loops {counts}"
            )
        elements, element_loop = _polyline_topology(tuple(counts), bool(closed), str(nodes.device))
        E = elements.shape[0]
        mask = _element_mask(element_mask, B, E, nodes.device)
        if d == 2 and closed:
            x = nodes[..., 0]
            y = nodes[..., 1]
            nxt = elements[:, 1]
            cross = x * y[:, nxt] - y * x[:, nxt]  # (B, N): element e starts at node e
            if len(counts) == 1:  # one loop: it is the outer boundary
                area = cross.sum(-1, keepdim=True)  # twice the signed area
                orient = torch.where(area >= 0, 1.0, -1.0).to(nodes.dtype).expand(B, E)
            else:
                area = torch.zeros(B, len(counts), dtype=nodes.dtype, device=nodes.device)
                area.index_add_(1, element_loop, 0.5 * cross)
                outer = area.abs().argmax(-1, keepdim=True)
                want = torch.where(
                    torch.arange(len(counts), device=nodes.device)[None] == outer, 1.0, -1.0
                )
                sign = torch.where(area >= 0, 1.0, -1.0) * want  # flip where the sign is wrong
                orient = sign.to(nodes.dtype)[:, element_loop]
        else:
            orient = torch.ones(B, E, dtype=nodes.dtype, device=nodes.device)
        b = cls(nodes, elements, mask, bool(closed), "polyline", element_loop, orient)
        b._validate_polyline(counts, all_active=True if element_mask is None else None)
        if element_mask is None and not mask.is_inference():  # known all True (see all_active)
            b.__dict__["_all_active"] = mask._version
        return b

    @classmethod
    def slab(cls, grid: Tensor, offset: Tensor) -> Boundary:
        """Closed slab under an organised surface grid: the grid, a copy moved by ``offset``
        and side walls along the grid's border (quads, consistently oriented).

        The servo's body for surface feedback (a seen surface is an open sheet held by the
        grippers; see ``docs/method.md``). Node ids: the grid's ``h * w`` nodes row-major,
        then their copies.

        Args:
            grid: (B, h, w, 3) surface nodes.
            offset: (B, 3) extrusion (e.g. thickness times the viewing direction).
        """
        check_shape(grid, ["B", "h", "w", 3], "grid")
        B, h, w, _ = grid.shape
        check_shape(offset, [B, 3], "offset")
        top = grid.reshape(B, h * w, 3)
        faces = _slab_faces(h, w, str(grid.device))
        return cls.mesh(torch.cat([top, top + offset[:, None]], 1), faces)

    @classmethod
    def mesh(cls, nodes: Tensor, faces: Tensor, *, element_mask: Tensor | None = None) -> Boundary:
        """Surface mesh of triangles or quadrilaterals (open or closed).

        Args:
            nodes: (B, N, 3).
            faces: (F, 3) or (F, 4) int node ids, counter-clockwise seen from outside.
            element_mask: optional (B, F) bool.

        Raises:
            ShapeError: bad shapes or ids, non-finite nodes, fewer than 3 nodes, degenerate
                (zero-area) faces.
        """
        check_shape(nodes, ["B", "N", 3], "nodes")
        check_scenes(nodes, "nodes")
        nodes = as_float_tensor(nodes, "nodes")  # (integers: float64; complex: refused)
        check_finite(nodes, "nodes")
        faces = as_tensor_argument(faces, "faces", "(F, 3) or (F, 4) integer node ids")
        check_shape(faces, ["F", "3|4"], "faces")
        if faces.shape[0] == 0:
            raise ShapeError(f"faces: expected at least one face, got {tuple(faces.shape)}")
        if faces.is_floating_point():
            raise ShapeError(f"faces: expected integer node ids, got {faces.dtype}")
        faces = faces.to(device=nodes.device, dtype=torch.int64)
        B, N, _ = nodes.shape
        if N < 3:
            raise ShapeError(f"nodes: expected at least 3 nodes, got N = {N}")
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= N):
            raise ShapeError(f"faces: expected node ids in [0, {N}), got [{int(faces.min())}, {int(faces.max())}]")
        F = faces.shape[0]
        mask = _element_mask(element_mask, B, F, nodes.device)
        k = faces.shape[1]
        edges = torch.stack([faces, torch.roll(faces, -1, 1)], -1).reshape(-1, 2)
        # consistently oriented faces traverse a shared edge in opposite directions: a
        # directed edge met twice is a flipped (or repeated) face, which changed A by ~20 %
        # on a closed mesh without a word
        directed, dcounts = torch.unique(edges, dim=0, return_counts=True)
        if bool((dcounts > 1).any()):
            a, b_ = directed[dcounts > 1][0].tolist()
            hits = ((faces == a) & (torch.roll(faces, -1, 1) == b_)).any(1).nonzero().flatten()
            raise ShapeError(
                f"faces: expected consistently oriented faces (each shared edge traversed once "
                f"each way), got edge ({a}, {b_}) traversed the same way by faces "
                f"{hits.tolist()}: flip one of them, or drop a repeated face")
        edges = torch.sort(edges, -1).values
        _, counts = torch.unique(edges, dim=0, return_counts=True)
        closed = bool((counts == 2).all())
        orient = torch.ones(B, F, dtype=nodes.dtype, device=nodes.device)
        if closed:
            x = nodes[:, faces]  # (B, F, k, 3)
            vol = sum(
                (x[:, :, 0] * torch.linalg.cross(x[:, :, i], x[:, :, i + 1])).sum(-1)
                for i in range(1, k - 1)
            ).sum(-1) / 6
            orient = torch.where(vol >= 0, 1.0, -1.0).to(nodes.dtype)[:, None].expand(B, F)
        loop = torch.zeros(F, dtype=torch.int64, device=nodes.device)
        b = cls(nodes, faces, mask, closed, "mesh", loop, orient.contiguous())
        area = b.sizes()
        scale = (nodes.amax(1) - nodes.amin(1)).norm(dim=-1)[:, None]
        if bool(((area <= 1e-12 * scale**2) & mask).any()):
            raise ShapeError("faces: expected faces of nonzero area, got degenerate faces")
        return b

    @classmethod
    def from_shape(cls, shape, level: int, *, threshold: float = 0.5) -> Boundary:
        """Boundary from a WaveletShape's nodes at reconstruction level ``level``.

        contour -> closed polyline, curve -> open polyline (2D or 3D), surface -> quad mesh over
        the (h, w) node grid (faces (i, j), (i+1, j), (i+1, j+1), (i, j+1): normal towards a
        camera looking along +z with rows along +y). Elements touching a node whose
        ``shape.node_mask(level, threshold)`` is False are masked out.
        """
        kind = shape.signal.kind
        nodes = shape.nodes(level)
        vis = shape.node_mask(level, threshold)
        if kind in ("contour", "curve"):
            closed = kind == "contour"
            N = nodes.shape[1]
            idx = torch.arange(N, device=nodes.device)
            a, b = (idx, torch.roll(idx, -1)) if closed else (idx[:-1], idx[1:])
            emask = vis[:, a] & vis[:, b]
            return cls.polyline(nodes, closed, element_mask=emask)
        if kind == "surface":
            B, h, w, _ = nodes.shape
            ids = torch.arange(h * w, device=nodes.device).reshape(h, w)
            faces = torch.stack(
                [ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], -1
            ).reshape(-1, 4)
            vflat = vis.reshape(B, h * w)
            emask = vflat[:, faces].all(-1)
            return cls.mesh(nodes.reshape(B, h * w, 3), faces, element_mask=emask)
        raise ValueError(f"shape.signal.kind: expected contour, curve or surface, got {kind!r}")

    # ------------------------------------------------------------------ properties
    @property
    def batch_size(self) -> int:
        return self.nodes.shape[0]

    @property
    def num_nodes(self) -> int:
        return self.nodes.shape[1]

    @property
    def num_elements(self) -> int:
        return self.elements.shape[0]

    @property
    def dim(self) -> int:
        return self.nodes.shape[2]

    @property
    def element_kind(self) -> str:
        return {2: "segment", 3: "triangle", 4: "quad"}[self.elements.shape[1]]

    @property
    def is_space_curve(self) -> bool:
        """3D polyline: a curve treated as a thin rod (see :mod:`torch_dwtbem.bem.model`)."""
        return self.kind == "polyline" and self.dim == 3

    def element_nodes(self) -> Tensor:
        """(B, E, k, d) node positions of every element (do not modify the result in place:
        for 2D polylines it is kept for the next call while the nodes are unchanged)."""
        nodes = self.nodes
        if (self.kind != "polyline" or nodes.shape[-1] != 2 or nodes.requires_grad
                or nodes.is_inference()):  # (inference tensors have no version counter)
            return nodes[:, self.elements]
        hit = self.__dict__.get("_element_nodes")  # (nodes version, X); not a dataclass field
        if hit is not None and hit[0] == nodes._version:
            return hit[1]
        X = nodes[:, self.elements]
        self.__dict__["_element_nodes"] = (nodes._version, X)
        return X

    def _segment_geometry(self) -> tuple[Tensor, Tensor, Tensor]:
        """Polylines: (tangents (B, E, d) = end - start, lengths (B, E), bounding-box
        diagonal (B, 1) of the nodes); kept with the element geometry of 2D polylines (see
        :meth:`element_nodes`: the validation, the capacity screen and the closed forms share
        them; do not modify)."""
        x = self.element_nodes()
        hit = self.__dict__.get("_segment_geometry_cache")
        if hit is not None and hit[0] is x:
            return hit[1]
        tang = x[:, :, 1] - x[:, :, 0]
        length = torch.linalg.vector_norm(tang, dim=-1)
        lo, hi = torch.aminmax(self.nodes, dim=1)
        scale = torch.linalg.vector_norm(hi - lo, dim=-1)[:, None]
        out = (tang, length, scale)
        kept = self.__dict__.get("_element_nodes")
        if kept is not None and kept[1] is x:  # x is the kept (current) element geometry
            self.__dict__["_segment_geometry_cache"] = (x, out)
        return out

    def centroids(self) -> Tensor:
        """(B, E, d) collocation points (mean of the element's nodes; for a flat quad equal to
        the parametric centre)."""
        return self.element_nodes().mean(2)

    def sizes(self) -> Tensor:
        """(B, E) segment length or face area."""
        if self.element_kind == "segment" and self.kind == "polyline" and self.dim == 2:
            return self._segment_geometry()[1]  # the same norm (kept)
        x = self.element_nodes()
        if self.element_kind == "segment":
            return (x[:, :, 1] - x[:, :, 0]).norm(dim=-1)
        if self.element_kind == "triangle":
            return 0.5 * torch.linalg.cross(x[:, :, 1] - x[:, :, 0], x[:, :, 2] - x[:, :, 0]).norm(dim=-1)
        return 0.5 * torch.linalg.cross(x[:, :, 2] - x[:, :, 0], x[:, :, 3] - x[:, :, 1]).norm(dim=-1)

    def diameters(self) -> Tensor:
        """(B, E) largest distance between two nodes of an element."""
        x = self.element_nodes()
        return (x[:, :, :, None] - x[:, :, None, :]).norm(dim=-1).flatten(2).amax(-1)

    def averaging_matrix(self) -> Tensor:
        """(E, N) element value = mean of its nodes' values (cached per polyline topology and
        dtype; do not modify the result in place)."""
        if self.kind != "polyline":  # mesh faces are the caller's tensor: no caching
            return self._averaging_matrix()
        key = (id(self.elements), self.num_nodes, self.nodes.dtype, str(self.nodes.device))
        hit = _AVG_CACHE.get(key)
        if hit is not None and hit[0] is self.elements:
            return hit[1]
        P = normal_tensors(self._averaging_matrix)()
        if len(_AVG_CACHE) > 64:
            _AVG_CACHE.clear()
        _AVG_CACHE[key] = (self.elements, P)
        return P

    def _averaging_matrix(self) -> Tensor:
        E, k = self.elements.shape
        P = torch.zeros(E, self.num_nodes, dtype=self.nodes.dtype, device=self.nodes.device)
        rows = torch.arange(E, device=self.nodes.device)[:, None].expand(E, k)
        P.index_put_((rows.reshape(-1), self.elements.reshape(-1)),
                     torch.full((E * k,), 1.0 / k, dtype=P.dtype, device=P.device), accumulate=True)
        return P

    def adjacency(self) -> Tensor:
        """(P, 2) pairs of neighbouring elements (sharing a node for segments, an edge for
        faces), used by the first-difference regulariser."""
        el = self.elements
        if self.element_kind == "segment":
            return _segment_adjacency(el)
        edges = torch.stack([el, torch.roll(el, -1, 1)], -1)  # (F, k, 2)
        F, k, _ = edges.shape
        edges = torch.sort(edges, -1).values.reshape(-1, 2)
        owner = torch.arange(F, device=el.device).repeat_interleave(k)
        key = edges[:, 0] * (int(edges.max()) + 1) + edges[:, 1]
        order = torch.argsort(key)
        ks, os = key[order], owner[order]
        same = ks[1:] == ks[:-1]
        return torch.stack([os[:-1][same], os[1:][same]], -1)

    def all_active(self) -> bool:
        """Every element of every scene is active (one host read, or none for a polyline
        built without a mask whose mask was not modified since)."""
        known = self.__dict__.get("_all_active")
        if known is not None and not self.element_mask.is_inference() and (
                known == self.element_mask._version):
            return True
        return bool(self.element_mask.all())

    def scene_closed(self) -> Tensor:
        """(B,) bool: closed and with every element active (the rigid-body rule applies)."""
        return self.element_mask.all(-1) & self.closed

    def to(self, *args, **kwargs) -> Boundary:
        nodes = self.nodes.to(*args, **kwargs)
        dev = nodes.device
        return dataclasses.replace(
            self, nodes=nodes, elements=self.elements.to(dev), element_mask=self.element_mask.to(dev),
            element_loop=self.element_loop.to(dev), orientation=self.orientation.to(device=dev, dtype=nodes.dtype),
        )

    # ------------------------------------------------------------------ validation
    def _validate_polyline(self, counts, all_active: bool | None = None) -> None:
        """Raise ShapeError on zero-length segments, fold-backs and (2D closed) crossings.

        The common case (a valid polyline) costs one host sync: the per-element tests and the
        star-shape test are reduced together, and only a failure re-runs them one by one for
        the message. ``all_active``: the element mask is known to be all True."""
        x = self.element_nodes()  # (B, E, 2, d)
        tang, length, scale = self._segment_geometry()
        mask = self.element_mask
        if all_active is None:
            all_active = bool(mask.all())
        bad = length <= 1e-12 * scale
        if not all_active:
            bad = bad & mask
        bad = bad.any()
        pairs = self.adjacency()  # consecutive elements: j starts where i ends
        # cos(t_i, t_j) < -0.999 without the division (lengths are nonzero unless raised)
        if self.closed and len(counts) == 1:  # pairs (e, e + 1 mod E): rolls, no gathers
            fold = _dot(tang, tang.roll(-1, 1)) < -0.999 * (
                length * length.roll(-1, 1))
            if not all_active:
                fold = fold & mask & mask.roll(-1, 1)
            bad = bad | fold.any()
        elif pairs.numel():
            i, j = pairs[:, 0], pairs[:, 1]
            fold = (tang[:, i] * tang[:, j]).sum(-1) < -0.999 * (length[:, i] * length[:, j])
            if not all_active:
                fold = fold & mask[:, i] & mask[:, j]
            bad = bad | fold.any()
        E = self.num_elements
        star_case = self.dim == 2 and self.closed and len(counts) == 1 and all_active
        if star_case:
            # one closed loop from Boundary.polyline: element e runs from node e to e + 1
            bad_any, star = torch.stack([bad, _star_shaped_scenes(x, True).all()]).tolist()
        else:
            bad_any, star = bool(bad), False
        if bad_any:
            self._raise_invalid(x, tang, length, scale, pairs)
        if star:
            return  # simple by construction: no O(E^2) crossing test needed
        if self.dim == 2 and self.closed and E <= _CROSSING_MAX_ELEMENTS:
            # all-pairs crossing test, in batch chunks of bounded memory (skipped for very long
            # polylines: consecutive fold-backs are still caught above)
            per = max(1, _CROSSING_CHUNK // (E * E))
            for s in range(0, self.batch_size, per):
                _check_no_crossing(x[s:s + per], self.elements, mask[s:s + per], offset=s)

    def _raise_invalid(self, x, tang, length, scale, pairs) -> None:
        """The per-element tests of :meth:`_validate_polyline` one by one, with messages."""
        mask = self.element_mask
        if bool(((length <= 1e-12 * scale) & mask).any()):
            b, e = [int(v) for v in torch.nonzero((length <= 1e-12 * scale) & mask)[0]]
            raise ShapeError(
                f"nodes: expected distinct consecutive nodes, got a zero-length element {e} in scene {b}"
            )
        unit = tang / length.clamp_min(torch.finfo(length.dtype).tiny)[..., None]
        if pairs.numel():
            i, j = pairs[:, 0], pairs[:, 1]
            cos = (unit[:, i] * unit[:, j]).sum(-1)
            bad = (cos < -0.999) & mask[:, i] & mask[:, j]
            if bool(bad.any()):
                b, p = [int(v) for v in torch.nonzero(bad)[0]]
                raise ShapeError(
                    "nodes: expected a polyline without fold-backs, got consecutive segments "
                    f"{int(i[p])} and {int(j[p])} in scene {b} folding back (crossing consecutive nodes)"
                )


@functools.lru_cache(maxsize=64)
@normal_tensors
def _polyline_topology(counts: tuple, closed: bool, device: str) -> tuple[Tensor, Tensor]:
    """(elements (E, 2), element_loop (E,)) of consecutive-node segments, loop by loop."""
    elems, loop_id, start = [], [], 0
    for li, c in enumerate(counts):
        idx = torch.arange(start, start + c)
        nxt = torch.roll(idx, -1) if closed else idx[1:]
        cur = idx if closed else idx[:-1]
        elems.append(torch.stack([cur, nxt], -1))
        loop_id.append(torch.full((len(cur),), li, dtype=torch.int64))
        start += c
    return torch.cat(elems).to(device), torch.cat(loop_id).to(device)


@functools.lru_cache(maxsize=32)
@normal_tensors
def _slab_faces(h: int, w: int, device: str) -> Tensor:
    """Quads of :meth:`Boundary.slab`: top (0..hw-1), bottom (hw..2hw-1, reversed) and side
    walls on the top's border edges (each taken against its own face's direction)."""
    ids = torch.arange(h * w).reshape(h, w)
    top = torch.stack([ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], -1).reshape(-1, 4)
    bottom = (top + h * w)[:, [0, 3, 2, 1]]
    edges = torch.cat([top[:, [k, (k + 1) % 4]] for k in range(4)])  # directed (u, v)
    key_uv = edges[:, 0] * (h * w) + edges[:, 1]
    key_vu = edges[:, 1] * (h * w) + edges[:, 0]
    border = edges[~torch.isin(key_uv, key_vu)]  # edges of one face only
    u, v = border[:, 0], border[:, 1]
    sides = torch.stack([v, u, u + h * w, v + h * w], -1)
    return torch.cat([top, bottom, sides]).to(device)


_CROSSING_MAX_ELEMENTS = 2048  # all-pairs self-intersection test up to this many segments
_CROSSING_CHUNK = 1 << 22  # segment pairs per batch chunk of that test
_ADJ_CACHE: dict = {}
_AVG_CACHE: dict = {}
_NONADJ_CACHE: dict = {}


def _segment_adjacency(el: Tensor) -> Tensor:
    """(P, 2) pairs (i, j) of segments with i ending where j starts (cached per topology)."""
    key = (el.data_ptr(), el.shape[0], str(el.device))
    hit = _ADJ_CACHE.get(key)
    if hit is not None and hit[0] is el:
        return hit[1]
    with torch.inference_mode(False):  # cached: a normal tensor (see _caching)
        E = el.shape[0]
        a = torch.arange(E, device=el.device)
        share = el[:, None, 1] == el[None, :, 0]  # element i ends where j starts
        i, j = torch.nonzero(share, as_tuple=True)
        out = torch.stack([a[i], a[j]], -1)
    if len(_ADJ_CACHE) > 64:
        _ADJ_CACHE.clear()
    _ADJ_CACHE[key] = (el, out)
    return out


@functools.lru_cache(maxsize=64)
@normal_tensors
def _non_adjacent(el_key: tuple, device: str) -> Tensor:
    """(E, E) bool: segments sharing no node (cached per topology)."""
    el = torch.tensor(el_key, dtype=torch.int64).reshape(-1, 2)
    share = (el[:, None, :, None] == el[None, :, None, :]).flatten(2).any(-1)
    return (~share).to(device)


def _element_mask(mask, B: int, E: int, device) -> Tensor:
    if mask is None:
        return torch.ones(B, E, dtype=torch.bool, device=device)
    return check_mask(mask, (B, E), "element_mask").to(device)


def _dot(u: Tensor, v: Tensor) -> Tensor:
    """``vecdot(u, v)`` over the last dim; for d = 2 as ``u0 v0 + u1 v1`` (the same values
    as its reduction, about 8x faster than it for (256, 32, 2))."""
    if u.shape[-1] != 2:
        return torch.linalg.vecdot(u, v)
    (ux, uy), (vx, vy) = u.unbind(-1), v.unbind(-1)
    return ux * vx + uy * vy


def _star_shaped_scenes(x: Tensor, chained: bool = False) -> Tensor:
    """(B,) bool: the scene's closed loop (segments x (B, E, 2, 2), all active) is
    star-shaped about its vertex mean c: every segment turns strictly the same way about c and
    the turns add up to one full turn. Then each ray from c meets the loop exactly once, so
    the loop is simple (an O(E) sufficient test; False means "run the full test").
    ``chained``: segment e + 1 starts where segment e ends (the ends are then a roll)."""
    c = x[:, :, 0].mean(1, keepdim=True)  # (B, 1, 2)
    a = x[:, :, 0] - c
    b = a.roll(-1, 1) if chained else x[:, :, 1] - c  # (segment e ends where e + 1 starts)
    (ax, ay), (bx, by) = a.unbind(-1), b.unbind(-1)
    cr = ax * by - ay * bx
    dot = _dot(a, b)
    lo, hi = torch.aminmax(cr, dim=-1)  # all of one strict sign (NaN: False)
    turn = torch.atan2(cr, dot).sum(-1).abs()  # (B,) total turn, 2 pi once around
    return ((lo > 0) | (hi < 0)) & ((turn - 2 * math.pi).abs() < 1e-6)


def _check_no_crossing(x: Tensor, elements: Tensor, mask: Tensor, offset: int = 0) -> None:
    """Raise if two non-adjacent active segments of a 2D polyline intersect.

    With d_i = b_i - a_i and s_i = d_i x a_i, segment j's end points lie on opposite sides of
    segment i's line iff (d_i x a_j - s_i)(d_i x b_j - s_i) < 0: two small matmuls give all
    pairs, and the pair crosses iff that holds for (i, j) and for (j, i)."""
    a, b = x[:, :, 0], x[:, :, 1]  # (B, E, 2)
    dvec = b - a
    rot_a = torch.stack([a[..., 1], -a[..., 0]], -1)  # d x p = d . (p_y, -p_x)
    rot_b = torch.stack([b[..., 1], -b[..., 0]], -1)
    ca = dvec @ rot_a.transpose(1, 2)  # (B, E, E): d_i x a_j
    cb = dvec @ rot_b.transpose(1, 2)
    si = torch.diagonal(ca, dim1=1, dim2=2)[..., None]
    side = (ca - si) * (cb - si) < 0
    cross = side & side.transpose(1, 2)
    hit = _NONADJ_CACHE.get(id(elements))
    if hit is None or hit[0] is not elements:
        if len(_NONADJ_CACHE) > 64:
            _NONADJ_CACHE.clear()
        hit = (elements, _non_adjacent(tuple(elements.reshape(-1).tolist()), str(elements.device)))
        _NONADJ_CACHE[id(elements)] = hit
    cross &= hit[1][None]
    if not bool(mask.all()):
        cross &= mask[:, :, None] & mask[:, None, :]
    if bool(cross.any()):
        s, i, j = [int(v) for v in torch.nonzero(cross)[0]]
        s += offset
        raise ShapeError(
            f"nodes: expected a simple (non-self-intersecting) closed polyline, got segments {i} "
            f"and {j} crossing in scene {s}"
        )
