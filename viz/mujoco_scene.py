"""A MuJoCo model as viser scene nodes: one frame per body, the body's geoms as child meshes in the
body frame, posed from recorded (qpos, qvel) with mj_forward.

Geoms are built once (plane, box, sphere, capsule, cylinder, ellipsoid, mesh); each frame only
the body frames move (nbody position + orientation updates), which the caller wraps in
`server.atomic()` so a pose arrives whole.
"""

from __future__ import annotations

from typing import Optional

import mujoco
import numpy as np
import viser

from viz import shapes

PLANE_HALF_SIZE_INFINITE = 20.0  # a plane of size 0 is infinite in MuJoCo: draw it this large
VISIBLE_GROUPS = (0, 1, 2)  # MuJoCo's default visible geom groups


def geom_mesh(model: mujoco.MjModel, g: int) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(vertices [V, 3] f32, faces [F, 3] u32) of geom g in its own frame, or None if the type
    has no surface here (heightfields, SDFs, lines)."""
    t, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], dtype=np.float64)
    G = mujoco.mjtGeom
    if t == G.mjGEOM_PLANE:
        return shapes.plane(size[0] if size[0] > 0 else PLANE_HALF_SIZE_INFINITE,
                            size[1] if size[1] > 0 else PLANE_HALF_SIZE_INFINITE)
    if t == G.mjGEOM_SPHERE:
        return shapes.sphere(size[0])
    if t == G.mjGEOM_BOX:
        return shapes.box(size)
    if t == G.mjGEOM_CAPSULE:
        return shapes.capsule(size[0], size[1])
    if t == G.mjGEOM_CYLINDER:
        return shapes.cylinder(size[0], size[1])
    if t == G.mjGEOM_ELLIPSOID:
        return shapes.ellipsoid(size)
    if t == G.mjGEOM_MESH:
        mid = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        fa, fn = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        return (np.asarray(model.mesh_vert[va:va + vn], dtype=np.float32),
                np.asarray(model.mesh_face[fa:fa + fn], dtype=np.uint32))
    return None


DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)


def geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    """The geom's colour as MuJoCo's renderer picks it: the geom's own rgba, unless it is left
    at the default and the geom has a material (then the material's)."""
    mat = int(model.geom_matid[g])
    own = np.asarray(model.geom_rgba[g], dtype=np.float32)
    rgba = model.mat_rgba[mat] if 0 <= mat < model.nmat and np.allclose(own, DEFAULT_GEOM_RGBA) else own
    return np.clip(np.asarray(rgba, dtype=np.float64), 0.0, 1.0)


class MujocoScene:
    """Body frames under `root` (e.g. "/world/robot"), each with its geoms as child meshes.

    `tint` (RGB 0-255) and `opacity` draw a translucent copy (the predicted-state ghost);
    `static=False` leaves out the world body's geoms (the floor) for such copies.
    """

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, root: str,
                 opacity: Optional[float] = None, tint: Optional[tuple[int, int, int]] = None,
                 static: bool = True):
        self.model = model
        self.data = mujoco.MjData(model)
        self.root = root
        self.frames: dict[int, viser.FrameHandle] = {}
        self.meshes: list[viser.MeshHandle] = []
        server.scene.add_frame(root, show_axes=False)
        for b in range(model.nbody):
            geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) == b
                     and int(model.geom_group[g]) in VISIBLE_GROUPS and geom_rgba(model, g)[3] > 0]
            if b == 0 and not static:
                continue
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
            path = f"{root}/{_clean(name)}_{b}"
            self.frames[b] = server.scene.add_frame(path, show_axes=False)
            for g in geoms:
                mesh = geom_mesh(model, g)
                if mesh is None:
                    continue
                rgba = geom_rgba(model, g)
                color = tint if tint is not None else tuple(int(c * 255) for c in rgba[:3])
                alpha = opacity if opacity is not None else (None if rgba[3] >= 1 else float(rgba[3]))
                is_plane = int(model.geom_type[g]) == mujoco.mjtGeom.mjGEOM_PLANE
                gname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
                self.meshes.append(server.scene.add_mesh_simple(
                    f"{path}/{_clean(gname)}_{g}", mesh[0], mesh[1], color=color, opacity=alpha,
                    position=np.asarray(model.geom_pos[g], dtype=np.float64),
                    wxyz=np.asarray(model.geom_quat[g], dtype=np.float64),
                    side="double" if is_plane else "front", cast_shadow=not is_plane,
                    receive_shadow=True))

    def forward(self, qpos: np.ndarray, qvel: Optional[np.ndarray] = None) -> mujoco.MjData:
        """mj_forward at (qpos, qvel); returns the MjData holding xpos / xquat."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = 0.0 if qvel is None else qvel
        mujoco.mj_forward(self.model, self.data)
        return self.data

    def pose(self, qpos: np.ndarray, qvel: Optional[np.ndarray] = None) -> None:
        """Move every body frame to its pose at (qpos, qvel). Call inside server.atomic()."""
        d = self.forward(qpos, qvel)
        for b, frame in self.frames.items():
            if b == 0:
                continue
            frame.position = d.xpos[b].copy()
            frame.wxyz = d.xquat[b].copy()

    def body_positions(self) -> np.ndarray:
        """[nbody, 3] positions of the frames as the server last sent them."""
        out = np.zeros((self.model.nbody, 3))
        for b, f in self.frames.items():
            out[b] = f.position
        return out

    def set_visible(self, visible: bool) -> None:
        for b, f in self.frames.items():
            f.visible = visible


def scene_bounds(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """(lo, hi) corners of the agent's visible geoms at qpos (from their local AABBs; the world
    body's geoms, floors and rails, are left out), and whether the model has a floor plane."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    lo, hi, plane = np.full(3, np.inf), np.full(3, -np.inf), False
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    for g in range(model.ngeom):
        if int(model.geom_group[g]) not in VISIBLE_GROUPS or geom_rgba(model, g)[3] <= 0:
            continue
        if int(model.geom_type[g]) == mujoco.mjtGeom.mjGEOM_PLANE:
            plane = True
            continue
        if int(model.geom_bodyid[g]) == 0:
            continue
        c, h = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        pts = (c + signs * h) @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    if not np.isfinite(lo).all():
        lo, hi = np.full(3, -0.5), np.full(3, 0.5)
    return lo, hi, plane


def _clean(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name)


# ---- what the observation holds (gymnasium MuJoCo envs) ------------------------------------

def root_joint_body(model: mujoco.MjModel) -> Optional[int]:
    """The body a locomotion env's root joint moves (free joint or a slide joint named rootx),
    or None for fixed-base systems (the pendulums' cart is not followed)."""
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
        if int(model.jnt_type[j]) == mujoco.mjtJoint.mjJNT_FREE or name == "rootx":
            return int(model.jnt_bodyid[j])
    return None


def obs_qpos_skip(model: mujoco.MjModel, obs_dim: int, raw_obs: np.ndarray, qpos: np.ndarray,
                  qvel: np.ndarray) -> Optional[int]:
    """How many leading qpos entries the observation omits, if obs = [qpos[skip:], qvel] (as in
    gymnasium's MuJoCo envs; qvel may be clipped), checked against the recorded data; None when
    the observation is laid out otherwise (then no predicted-state ghost can be drawn)."""
    skip = model.nq + model.nv - obs_dim
    if skip < 0 or skip > model.nq or len(qpos) == 0:
        return None
    npos = model.nq - skip
    if not np.allclose(raw_obs[:, :npos], qpos[:, skip:], atol=1e-5):
        return None
    v = raw_obs[:, npos:]
    clipped = (np.sign(v) == np.sign(qvel)) & (np.abs(qvel) > np.abs(v))  # Hopper clips qvel to +-10
    ok = np.isclose(v, qvel, atol=1e-5) | clipped
    return skip if ok.all() else None


def obs_to_qpos_qvel(obs: np.ndarray, skip: int, root_qpos: np.ndarray, nq: int) -> tuple[np.ndarray, np.ndarray]:
    """Invert obs = [qpos[skip:], qvel]: the omitted root coordinates come from `root_qpos`
    (the actual frame's). Quaternions of free joints are renormalised by mj_forward's caller."""
    npos = nq - skip
    qpos = np.concatenate([root_qpos[:skip], obs[:npos]])
    return qpos, obs[npos:]


def normalise_quats(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """qpos with the quaternions of free and ball joints scaled to unit length (a predicted qpos
    has them slightly off; a zero one becomes the identity)."""
    q = np.array(qpos, dtype=np.float64)
    for j in range(model.njnt):
        t = int(model.jnt_type[j])
        a = int(model.jnt_qposadr[j])
        if t == mujoco.mjtJoint.mjJNT_FREE:
            sl = slice(a + 3, a + 7)
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            sl = slice(a, a + 4)
        else:
            continue
        n = np.linalg.norm(q[sl])
        q[sl] = q[sl] / n if n > 1e-9 else np.array([1.0, 0, 0, 0])
    return q


def joint_obs_names(model: mujoco.MjModel, obs_dim: int, skip: Optional[int]) -> list[str]:
    """Readable names of the observation dimensions ("qpos rootz", "qvel thigh_joint", ...)."""
    if skip is None:
        return [f"obs[{i}]" for i in range(obs_dim)]
    names_q, names_v = [], []
    for j in range(model.njnt):
        jn = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        t = int(model.jnt_type[j])
        nq = {0: 7, 1: 4}.get(t, 1)
        nv = {0: 6, 1: 3}.get(t, 1)
        names_q += [jn] if nq == 1 else [f"{jn}[{k}]" for k in range(nq)]
        names_v += [jn] if nv == 1 else [f"{jn}[{k}]" for k in range(nv)]
    out = [f"qpos {n}" for n in names_q[skip:]] + [f"qvel {n}" for n in names_v]
    return out if len(out) == obs_dim else [f"obs[{i}]" for i in range(obs_dim)]
