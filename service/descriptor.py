"""The paper's box descriptor (Section 4.1), one definition for segments and objects alike.

Segments (``service.pipeline``) and objects (``service.mapping``) both carry ``descriptor``, and the GNN's node
encoder reads both the same way, so both come from :func:`box_descriptor` / :func:`box_descriptors`: the box
is gravity-aligned (yawed about world z), and ``h`` is its height.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int

from service.records import DESCRIPTOR_DIM


def box_descriptor(points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "11"]:
    """The paper's descriptor [c, std, l, w, h, L, V] of a gravity-aligned oriented box around ``points``.

    The box is rotated about the world z axis by the principal axis of the horizontal spread (objects rest on
    the floor, so yaw is the only free angle): ``c`` is its centre, ``std`` the spread of the points about
    their mean along the box's axes (long side, short side, z), ``l >= w`` its horizontal sides, ``h`` its
    height (not the smallest side), ``L`` the largest of l, w, h and ``V = l * w * h``. One cloud of
    :func:`box_descriptors` (the same values, bit for bit).

    Shapes:
        points: (N, 3) -> (11,) float32.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return np.zeros(DESCRIPTOR_DIM, dtype=np.float32)
    return box_descriptors(p, np.zeros(1, dtype=np.int64))[0]


def box_descriptors(
    points: Float[np.ndarray, "N 3"], starts: Int[np.ndarray, "K"]
) -> Float[np.ndarray, "K 11"]:
    """:func:`box_descriptor` of K clouds stored one after the other, in one vectorised pass.

    Cloud k is ``points[starts[k]:starts[k + 1]]`` (the last one runs to the end); every cloud must hold at
    least one point. Each cloud's row depends on its own points alone (per-cloud reductions in point order), so
    it is the same whichever clouds share the call: the mapper refreshes all the objects a frame changed at once.

    Shapes:
        points: (N, 3) float64, starts: (K,) increasing, starts[0] == 0 -> (K, 11) float32.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    st = np.asarray(starts, dtype=np.int64).reshape(-1)
    k = st.shape[0]
    n = np.diff(np.append(st, p.shape[0]))
    if k == 0:
        return np.zeros((0, DESCRIPTOR_DIM), dtype=np.float32)
    if st[0] != 0 or np.any(n < 1):
        raise ValueError(
            f"every cloud needs a point and starts must begin at 0, got starts {st.tolist()[:8]}"
        )
    seg = np.repeat(np.arange(k), n)
    nf = n.astype(np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    # Principal horizontal axis in closed form (2x2 covariance), cheaper than an eigen-solver per object.
    dx = x - (np.add.reduceat(x, st) / nf)[seg]
    dy = y - (np.add.reduceat(y, st) / nf)[seg]
    cxx = np.add.reduceat(dx * dx, st)
    cyy = np.add.reduceat(dy * dy, st)
    cxy = np.add.reduceat(dx * dy, st)
    # A footprint without a principal axis (a square, a disc) has no yaw: its covariance is isotropic up to
    # round-off, which would otherwise pick the angle. Such clouds get yaw 0, whatever the summation order.
    aniso = np.hypot(cxx - cyy, 2.0 * cxy)
    theta = np.where(aniso > 1e-9 * (cxx + cyy), 0.5 * np.arctan2(2.0 * cxy, cxx - cyy), 0.0)
    m0, m1 = np.cos(theta), np.sin(theta)
    # Sign convention so that the same cloud always gives the same frame.
    flip = (m0 < 0) | ((m0 == 0) & (m1 < 0))
    m0, m1 = np.where(flip, -m0, m0), np.where(flip, -m1, m1)
    n0, n1 = -m1, m0  # the minor axis
    local = np.empty((p.shape[0], 3), dtype=np.float64)
    local[:, 0] = x * m0[seg] + y * m1[seg]
    local[:, 1] = x * n0[seg] + y * n1[seg]
    local[:, 2] = z
    lo = np.minimum.reduceat(local, st, axis=0)
    hi = np.maximum.reduceat(local, st, axis=0)
    mid = (lo + hi) / 2.0
    out = np.empty((k, DESCRIPTOR_DIM), dtype=np.float64)
    out[:, 0] = mid[:, 0] * m0 + mid[:, 1] * n0
    out[:, 1] = mid[:, 0] * m1 + mid[:, 1] * n1
    out[:, 2] = mid[:, 2]
    local -= mid[seg]
    local -= (np.add.reduceat(local, st, axis=0) / nf[:, None])[seg]
    np.square(local, out=local)
    out[:, 3:6] = np.sqrt(np.add.reduceat(local, st, axis=0) / nf[:, None])
    out[:, 6:9] = hi - lo
    out[:, 9] = out[:, 6:9].max(axis=1)
    out[:, 10] = out[:, 6] * out[:, 7] * out[:, 8]
    return out.astype(np.float32)
