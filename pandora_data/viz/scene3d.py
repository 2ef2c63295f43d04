"""The 3D panel, in the piano frame (m): RoboPianist's keyboard lit by key state, the human and the
robot fingertips with short trails, the IK targets, and the two Shadow Hands posed by the replay.

The hands are robopianist's own MJCF meshes (:func:`pandora_data.robot.scene.hands_scene`, whose
world frame is the piano frame): each visual mesh is logged once (static, simplified by vertex
clustering to keep recordings small) and per step only its pose, from forward kinematics of the
replay's joint positions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from pandora_data import piano
from pandora_data.viz import style
from pandora_data.viz.timeline import Clock

SCENE = "scene"
KEYS = f"{SCENE}/keyboard"
TRAIL_SUFFIX = "trail"  # entities whose view shows a short time window (see layout.py)
FINGERTIP_RADIUS_M = 0.006
TARGET_RADIUS_M = 0.004
_TRAIL_RADIUS_M = 0.0012
# Vertex clustering cell: 2 mm keeps the Shadow Hand's shape (phalanges are ~20 mm wide) at about
# a tenth of its 82k vertices.
_MESH_CELL_M = 0.002
_SIDE_TINT = 0.5
_MESH_ALPHA = 170  # see-through enough to show the human fingertips the hands cover
_MUJOCO_MESH = 7  # mjtGeom.mjGEOM_MESH
_HAND_PREFIXES = {"rh_": "right", "lh_": "left"}


def log_keyboard(rec: Any, clock: Clock, key_colors: np.ndarray | None) -> int:
    """The 88 key boxes (static, labelled with pitch names), coloured per step by key state."""
    import rerun as rr

    geo = piano.geometry()
    idle = style.idle_key_colors()
    rec.log(KEYS, rr.Boxes3D(centers=geo.center, half_sizes=geo.half_size,
                             labels=style.key_names(), show_labels=False, fill_mode="solid"),
            static=True)
    if key_colors is None:
        rec.log(KEYS, rr.Boxes3D.from_fields(colors=idle), static=True)
        return piano.NUM_KEYS
    if clock.start_precedes_steps():
        rec.send_columns(KEYS, indexes=clock.start(),
                         columns=rr.Boxes3D.columns(colors=idle).partition([piano.NUM_KEYS]))
    rec.send_columns(KEYS, indexes=clock.at_steps(np.arange(len(key_colors))),
                     columns=rr.Boxes3D.columns(colors=key_colors.reshape(-1, 3))
                     .partition(np.full(len(key_colors), piano.NUM_KEYS)))
    return piano.NUM_KEYS


def log_fingertips(rec: Any, path: str, at: Callable[[np.ndarray], list[Any]], points: np.ndarray,
                   valid: np.ndarray | None, radius: float, colors: np.ndarray | None = None,
                   trail: bool = True) -> int:
    """Ten fingertips per row (labelled with finger names), and a trail of segments.

    Args:
        path: entity path; the trail goes to ``path/trail``.
        at: row numbers -> their time columns (e.g. ``clock.at_steps``).
        points: (R, 10, 3) positions (m).
        valid: (R, 10) which to show (None: the finite ones).
        radius: point radius (m).
        colors: (10, 3) or None for the finger colours.
        trail: also log each row's segment from the previous row (the blueprint shows the last
            second of them).

    Returns:
        The number of rows.
    """
    import rerun as rr

    ok = np.isfinite(points).all(axis=-1)
    if valid is not None:
        ok &= valid
    colors = style.FINGER_COLORS if colors is None else np.broadcast_to(colors, (10, 3))
    names = np.array(style.FINGER_NAMES)
    rec.log(path, rr.Points3D.from_fields(radii=radius, show_labels=False), static=True)
    lengths = ok.sum(axis=1)
    rows = np.arange(len(points))
    if ok.all():  # every finger in every row: names and colours once
        rec.log(path, rr.Points3D.from_fields(colors=colors, labels=list(names)), static=True)
        rec.send_columns(path, indexes=at(rows),
                         columns=rr.Points3D.columns(positions=points.reshape(-1, 3))
                         .partition(lengths))
    else:
        rec.send_columns(path, indexes=at(rows), columns=[
            *rr.Points3D.columns(positions=points[ok]).partition(lengths),
            *rr.Points3D.columns(colors=np.broadcast_to(colors, (*ok.shape, 3))[ok],
                                 labels=list(names[np.nonzero(ok)[1]])).partition(lengths),
        ])
    if trail and len(points) > 1:
        seg_ok = ok[1:] & ok[:-1]
        segs = np.stack([points[:-1], points[1:]], axis=2)[seg_ok]  # (S, 2, 3)
        seg_len = seg_ok.sum(axis=1)
        tpath = f"{path}/{TRAIL_SUFFIX}"
        rec.log(tpath, rr.LineStrips3D.from_fields(radii=_TRAIL_RADIUS_M), static=True)
        rec.send_columns(tpath, indexes=at(rows[1:]), columns=[
            *rr.LineStrips3D.columns(strips=list(segs)).partition(seg_len),
            *rr.LineStrips3D.columns(colors=np.broadcast_to(colors, (*seg_ok.shape, 3))[seg_ok]
                                     ).partition(seg_len),
        ])
    return int(len(points))


def log_robot_hands(rec: Any, clock: Clock, joints: np.ndarray) -> int:
    """Both Shadow Hands as meshes (static) posed per step by ``joints`` ((T, 52), state order).

    Returns:
        The number of mesh parts.
    """
    import mujoco
    import rerun as rr

    from pandora_data.robot.scene import hands_scene

    sc = hands_scene()
    m = sc.model
    data = mujoco.MjData(m)
    geoms = [g for g in range(m.ngeom)
             if m.geom_type[g] == _MUJOCO_MESH and m.geom_contype[g] == 0
             and m.geom_conaffinity[g] == 0]  # the visual meshes, not the collision shapes
    paths = []
    seen: dict[str, int] = {}
    for g in geoms:
        body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) or "body"
        body = body.rsplit("/", 1)[-1]
        side = next((s for p, s in _HAND_PREFIXES.items() if body.startswith(p)), "hand")
        part = body.split("_", 1)[-1]
        n = seen.get(f"{side}/{part}", 0)
        seen[f"{side}/{part}"] = n + 1
        path = f"{SCENE}/robot/{side}/{part}" + (f"_{n}" if n else "")
        paths.append(path)
        verts, faces = _mesh(m, int(m.geom_dataid[g]))
        verts, faces = cluster_vertices(verts, faces, _MESH_CELL_M)
        mat = int(m.geom_matid[g])
        rgb = np.asarray(m.mat_rgba[mat] if mat >= 0 else m.geom_rgba[g])[:3] * 255
        # Tinted by side, so that the two hands read as left and right (and the black parts
        # show on a dark background).
        rgb = (1 - _SIDE_TINT) * rgb + _SIDE_TINT * np.asarray(style.SIDE_COLORS.get(side, rgb))
        rec.log(path, rr.Mesh3D(vertex_positions=verts, triangle_indices=faces,
                                vertex_normals=vertex_normals(verts, faces),
                                albedo_factor=(*np.round(rgb).astype(np.uint8), _MESH_ALPHA)),
                static=True)
    qpos_of_state = np.asarray(sc.qpos_of_state)
    pos = np.zeros((len(joints), len(geoms), 3), np.float32)
    quat = np.zeros((len(joints), len(geoms), 4), np.float32)
    q = np.zeros(4)
    for t, state in enumerate(joints):
        data.qpos[qpos_of_state] = state
        mujoco.mj_kinematics(m, data)
        pos[t] = data.geom_xpos[geoms]
        for i, g in enumerate(geoms):
            mujoco.mju_mat2Quat(q, data.geom_xmat[g])
            quat[t, i] = q[[1, 2, 3, 0]]  # MuJoCo w-first, Rerun x-first
    index = clock.at_steps(np.arange(len(joints)))
    for i, path in enumerate(paths):
        rec.send_columns(path, indexes=index,
                         columns=rr.Transform3D.columns(translation=pos[:, i],
                                                        quaternion=quat[:, i]))
    return len(paths)


def _mesh(m: Any, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    """A MuJoCo mesh's vertices (in its geom's frame) and triangles."""
    v0, nv = int(m.mesh_vertadr[mesh_id]), int(m.mesh_vertnum[mesh_id])
    f0, nf = int(m.mesh_faceadr[mesh_id]), int(m.mesh_facenum[mesh_id])
    return (np.asarray(m.mesh_vert[v0:v0 + nv], np.float32),
            np.asarray(m.mesh_face[f0:f0 + nf], np.int64))


def cluster_vertices(verts: np.ndarray, faces: np.ndarray, cell: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Simplifies a triangle mesh by merging the vertices in each ``cell``-sized grid cube.

    Args:
        verts: (V, 3) positions (m). faces: (F, 3) vertex indices. cell: grid spacing (m).

    Returns:
        (V', 3) cell-mean positions and (F', 3) triangles without the collapsed ones.
    """
    cells = np.floor(verts / cell).astype(np.int64)
    _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=len(first)).astype(np.float64)
    new = np.zeros((len(first), 3))
    for d in range(3):
        new[:, d] = np.bincount(inverse, weights=verts[:, d], minlength=len(first)) / counts
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = np.unique(np.sort(f[keep], axis=1), axis=0, return_index=True)[1]
    tri = inverse[faces][keep][np.sort(f)]  # keep each surviving triangle's winding
    return new.astype(np.float32), tri.astype(np.uint32)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals."""
    v = verts.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)
