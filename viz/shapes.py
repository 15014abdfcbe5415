"""Triangle meshes of MuJoCo's primitive shapes in their own frames (z is the axis of capsules and
cylinders), counter-clockwise seen from outside. Plain numpy: importing trimesh costs seconds."""

from __future__ import annotations

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]  # vertices [V, 3] float32, faces [F, 3] uint32


def _rings_mesh(rings: list[tuple[float, float]], n_lon: int) -> Mesh:
    """A surface of revolution about z: `rings` are (z, radius) from bottom to top; the first and
    last have radius 0 (poles, one vertex each)."""
    th = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    verts = [np.array([[0.0, 0.0, rings[0][0]]])]
    for z, r in rings[1:-1]:
        verts.append(np.stack([r * c, r * s, np.full(n_lon, z)], axis=1))
    verts.append(np.array([[0.0, 0.0, rings[-1][0]]]))
    v = np.concatenate(verts)
    n_ring = len(rings) - 2
    faces = []
    j = np.arange(n_lon)
    jn = (j + 1) % n_lon
    first, top = 1, 1 + n_ring * n_lon
    faces.append(np.stack([np.zeros(n_lon, int), first + jn, first + j], axis=1))  # bottom fan
    for k in range(n_ring - 1):
        a, b = 1 + k * n_lon, 1 + (k + 1) * n_lon
        faces.append(np.stack([a + j, a + jn, b + jn], axis=1))
        faces.append(np.stack([a + j, b + jn, b + j], axis=1))
    last = 1 + (n_ring - 1) * n_lon
    faces.append(np.stack([last + j, last + jn, np.full(n_lon, top)], axis=1))  # top fan
    return v.astype(np.float32), np.concatenate(faces).astype(np.uint32)


def sphere(radius: float, n_lat: int = 12, n_lon: int = 24) -> Mesh:
    phi = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
    return _rings_mesh([(radius * np.sin(p), radius * np.cos(p)) for p in phi], n_lon)


def ellipsoid(radii, n_lat: int = 16, n_lon: int = 32) -> Mesh:
    v, f = sphere(1.0, n_lat, n_lon)
    return (v * np.asarray(radii, dtype=np.float32)).astype(np.float32), f


def capsule(radius: float, half_length: float, n_cap: int = 6, n_lon: int = 24) -> Mesh:
    """Cylinder of half-length `half_length` along z with hemispherical caps (MuJoCo's size)."""
    lo = np.linspace(-np.pi / 2, 0.0, n_cap + 1)
    hi = np.linspace(0.0, np.pi / 2, n_cap + 1)
    rings = [(radius * np.sin(p) - half_length, radius * np.cos(p)) for p in lo]
    rings += [(radius * np.sin(p) + half_length, radius * np.cos(p)) for p in hi]
    return _rings_mesh(rings, n_lon)


def cylinder(radius: float, half_length: float, n_lon: int = 32) -> Mesh:
    """Closed cylinder along z; caps have their own vertices so they shade flat."""
    th = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    ring = np.stack([radius * np.cos(th), radius * np.sin(th)], axis=1)
    h = half_length
    side = np.concatenate([np.c_[ring, np.full(n_lon, -h)], np.c_[ring, np.full(n_lon, h)]])
    bot = np.concatenate([[[0, 0, -h]], np.c_[ring, np.full(n_lon, -h)]])
    top = np.concatenate([[[0, 0, h]], np.c_[ring, np.full(n_lon, h)]])
    j = np.arange(n_lon)
    jn = (j + 1) % n_lon
    f_side = np.concatenate([np.stack([j, jn, n_lon + jn], 1), np.stack([j, n_lon + jn, n_lon + j], 1)])
    o_b, o_t = 2 * n_lon, 3 * n_lon + 1
    f_bot = np.stack([np.full(n_lon, o_b), o_b + 1 + jn, o_b + 1 + j], 1)
    f_top = np.stack([np.full(n_lon, o_t), o_t + 1 + j, o_t + 1 + jn], 1)
    v = np.concatenate([side, bot, top]).astype(np.float32)
    return v, np.concatenate([f_side, f_bot, f_top]).astype(np.uint32)


def box(half_sizes) -> Mesh:
    """24 vertices (4 per face) so every face shades flat."""
    hx, hy, hz = (float(x) for x in half_sizes)
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u, w = [a for a in range(3) if a != axis]
            quad = []
            for du, dw in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = [0.0, 0.0, 0.0]
                p[axis], p[u], p[w] = sign, du, dw
                quad.append(p)
            quad = np.array(quad)
            n0 = len(verts) * 4
            # (u, w, axis) is right-handed for axis 0 and 2 and left-handed for axis 1
            ccw = (sign > 0) == (axis != 1)
            faces += [[n0, n0 + 1, n0 + 2], [n0, n0 + 2, n0 + 3]] if ccw else [[n0, n0 + 2, n0 + 1], [n0, n0 + 3, n0 + 2]]
            verts.append(quad)
    v = np.concatenate(verts) * np.array([hx, hy, hz])
    return v.astype(np.float32), np.asarray(faces, dtype=np.uint32)


def plane(half_x: float, half_y: float) -> Mesh:
    v = np.array([[-half_x, -half_y, 0], [half_x, -half_y, 0], [half_x, half_y, 0], [-half_x, half_y, 0]], np.float32)
    return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)


def signed_volume(mesh: Mesh) -> float:
    """Volume by the divergence theorem: positive when the faces wind counter-clockwise from outside."""
    v, f = mesh
    a, b, c = (v[f[:, i]].astype(np.float64) for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
