"""Batched, differentiable ShadowHand forward kinematics and hand geometry in torch.

Everything is read from the compiled MuJoCo model of :mod:`bidex_common.hand`: the body tree,
joint axes and limits, and the capsule/box collision geoms. Point sets used by the energies
(contact candidates, self-penetration keypoints, surface samples) are generated once on the
right hand by fixed rules and mirrored for the left hand, so the two hands' point sets are
exact mirror images (tested).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from bidex_common.hand import MIRROR, SIDES, hand_model
from bidex_common.rotations import axis_angle_to_matrix, quat_to_matrix

CONTACTS_PER_LINK = 10
N_SPEN_KEYPOINTS = 41
N_SURFACE_POINTS = 2048
PROBE_SPACING = 0.015  # m, grid of penetration probes on box geoms (palm)
_CONTACT_LINK_SUFFIXES = ("proximal", "middle", "distal")
# BimanGrasp puts no contact candidates on the thumb's proximal link (nor on the palm).
_CONTACT_LINK_EXCLUDED = ("thproximal",)
# Keypoints per collision capsule, by link suffix, for the self-penetration term (41 in all).
_SPEN_PER_CAPSULE = {"proximal": 3, "middle": 2, "distal": 2}


@dataclass(frozen=True)
class HandPointSet:
    """Points rigidly attached to hand bodies: ``body`` [P] indexes the kinematic bodies."""

    body: np.ndarray  # (P,) int
    local: np.ndarray  # (P, 3) position in the body frame
    normal: np.ndarray | None = None  # (P, 3) outward normal in the body frame
    radius: np.ndarray | None = None  # (P,) for sphere-like keypoints

    def mirrored(self) -> HandPointSet:
        return HandPointSet(
            body=self.body.copy(),
            local=self.local @ MIRROR.T,
            normal=None if self.normal is None else self.normal @ MIRROR.T,
            radius=None if self.radius is None else self.radius.copy(),
        )


@dataclass(frozen=True)
class _Geoms:
    cap_body: np.ndarray
    cap_p0: np.ndarray
    cap_p1: np.ndarray
    cap_radius: np.ndarray
    box_body: np.ndarray
    box_center: np.ndarray
    box_rot: np.ndarray
    box_half: np.ndarray


def _mat(quat: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, quat)
    return out.reshape(3, 3)


def _collision_geoms(m: mujoco.MjModel) -> _Geoms:
    caps: list[tuple[int, np.ndarray, np.ndarray, float]] = []
    boxes: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
    for g in range(m.ngeom):
        if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
            continue  # visual
        body = int(m.geom_bodyid[g]) - 1
        rot = _mat(m.geom_quat[g])
        pos = m.geom_pos[g].copy()
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            half = m.geom_size[g, 1] * rot[:, 2]
            caps.append((body, pos - half, pos + half, float(m.geom_size[g, 0])))
        elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            boxes.append((body, pos, rot, m.geom_size[g].copy()))
        else:
            raise NotImplementedError(f"hand collision geom type {m.geom_type[g]} unsupported")
    return _Geoms(
        cap_body=np.array([c[0] for c in caps]),
        cap_p0=np.array([c[1] for c in caps]),
        cap_p1=np.array([c[2] for c in caps]),
        cap_radius=np.array([c[3] for c in caps]),
        box_body=np.array([b[0] for b in boxes]),
        box_center=np.array([b[1] for b in boxes]),
        box_rot=np.array([b[2] for b in boxes]),
        box_half=np.array([b[3] for b in boxes]),
    )


def _pad_direction(m: mujoco.MjModel, body: int) -> np.ndarray:
    """Unit direction (body frame) in which the link moves when its finger flexes.

    Rule: the body's own hinge, signed toward its larger-magnitude limit (flexion); a
    symmetric joint (the thumb's THJ1) defers to its child's joint, which flexes the same way.
    """
    b = body
    while True:
        j = int(m.body_jntadr[b])
        lo, hi = m.jnt_range[j]
        if abs(abs(hi) - abs(lo)) > 1e-6:
            break
        b = next(c for c in range(m.nbody) if m.body_parentid[c] == b)
    axis = m.jnt_axis[j]
    # Axis of body b expressed in `body`'s frame (only a rest-pose offset between them).
    rel = np.eye(3)
    cur = b
    while cur != body:
        rel = _mat(m.body_quat[cur]) @ rel
        cur = int(m.body_parentid[cur])
    axis = rel @ axis
    sign = 1.0 if abs(hi) > abs(lo) else -1.0
    d = sign * np.cross(axis, [0.0, 0.0, 1.0])
    return d / np.linalg.norm(d)


def _right_hand_point_sets() -> dict[str, HandPointSet]:
    m = hand_model("right")
    geoms = _collision_geoms(m)
    names = [m.body(i + 1).name for i in range(m.nbody - 1)]

    # Contact candidates: 10 per finger link on the palmar side of its capsule:
    # 5 heights x 2 columns at +-35 degrees around the pad direction.
    cb, cp, cn = [], [], []
    for k, body in enumerate(geoms.cap_body):
        name = names[body]
        if not name.endswith(_CONTACT_LINK_SUFFIXES) or name in _CONTACT_LINK_EXCLUDED:
            continue
        p0, p1, r = geoms.cap_p0[k], geoms.cap_p1[k], geoms.cap_radius[k]
        axis = (p1 - p0) / np.linalg.norm(p1 - p0)
        e1 = _pad_direction(m, body + 1)
        e1 = e1 - axis * (e1 @ axis)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        for s in np.linspace(0.1, 0.9, CONTACTS_PER_LINK // 2):
            for phi in (-np.deg2rad(35), np.deg2rad(35)):
                n = np.cos(phi) * e1 + np.sin(phi) * e2
                cb.append(body)
                cp.append(p0 + s * (p1 - p0) + r * n)
                cn.append(n)
    contacts = HandPointSet(np.array(cb), np.array(cp), np.array(cn))

    # Self-penetration keypoints along capsule axes and on the palm boxes.
    sb, sp, sr = [], [], []
    for k, body in enumerate(geoms.cap_body):
        suffix = next(s for s in _SPEN_PER_CAPSULE if names[body].endswith(s))
        n_pts = _SPEN_PER_CAPSULE[suffix]
        for s in np.linspace(0.0, 1.0, n_pts + 2)[1:-1] if n_pts > 2 else (0.2, 0.8)[:n_pts]:
            sb.append(body)
            sp.append(geoms.cap_p0[k] + s * (geoms.cap_p1[k] - geoms.cap_p0[k]))
            sr.append(geoms.cap_radius[k])
    # The palm (largest box) gets a 2 x 2 grid, the other boxes their centre.
    order = np.argsort(-np.prod(geoms.box_half, axis=1))
    for rank, k in enumerate(order):
        c, rot, h = geoms.box_center[k], geoms.box_rot[k], geoms.box_half[k]
        offsets = [np.zeros(3)]
        if rank == 0:
            offsets = [np.array([sx * h[0] * 0.6, 0.0, sz * h[2] * 0.6])
                        for sx in (-1, 1) for sz in (-1, 1)]  # fmt: skip
        for off in offsets:
            sb.append(geoms.box_body[k])
            sp.append(c + rot @ off)
            sr.append(float(h[1]))
    if len(sb) != N_SPEN_KEYPOINTS:
        raise RuntimeError(f"expected {N_SPEN_KEYPOINTS} self-penetration keypoints, got {len(sb)}")
    spen = HandPointSet(np.array(sb), np.array(sp), radius=np.array(sr))

    # Surface samples, area-weighted over collision geoms, fixed seed.
    rng = np.random.default_rng(0)
    cap_area = 2 * np.pi * geoms.cap_radius * np.linalg.norm(geoms.cap_p1 - geoms.cap_p0, axis=1)
    cap_area += 4 * np.pi * geoms.cap_radius**2
    box_area = 8 * (
        geoms.box_half[:, 0] * geoms.box_half[:, 1]
        + geoms.box_half[:, 1] * geoms.box_half[:, 2]
        + geoms.box_half[:, 0] * geoms.box_half[:, 2]
    )
    area = np.concatenate([cap_area, box_area])
    counts = np.floor(area / area.sum() * N_SURFACE_POINTS).astype(int)
    counts[np.argmax(area)] += N_SURFACE_POINTS - counts.sum()
    ub, up, un = [], [], []
    for k in range(len(geoms.cap_body)):
        p0, p1, r = geoms.cap_p0[k], geoms.cap_p1[k], geoms.cap_radius[k]
        dirs = rng.normal(size=(counts[k], 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        axis = (p1 - p0) / np.linalg.norm(p1 - p0)
        # Cylinder part: project directions off the axis; caps: hemispheres at the ends.
        length = np.linalg.norm(p1 - p0)
        on_cyl = rng.random(counts[k]) < (2 * np.pi * r * length) / cap_area[k]
        t = rng.random(counts[k])
        radial = dirs - (dirs @ axis)[:, None] * axis
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        end = np.where((dirs @ axis)[:, None] > 0, p1, p0)
        pts = np.where(on_cyl[:, None], p0 + t[:, None] * (p1 - p0) + r * radial, end + r * dirs)
        nrm = np.where(on_cyl[:, None], radial, dirs)
        ub += [geoms.cap_body[k]] * counts[k]
        up.append(pts)
        un.append(nrm)
    for i, k in enumerate(range(len(geoms.box_body))):
        n = counts[len(geoms.cap_body) + i]
        h, rot, c = geoms.box_half[k], geoms.box_rot[k], geoms.box_center[k]
        face_area = np.array([h[1] * h[2], h[1] * h[2], h[0] * h[2], h[0] * h[2],
                              h[0] * h[1], h[0] * h[1]])  # fmt: skip
        face = rng.choice(6, size=n, p=face_area / face_area.sum())
        local = (rng.random((n, 3)) * 2 - 1) * h
        axis_idx, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
        local[np.arange(n), axis_idx] = sign * h[axis_idx]
        nrm = np.zeros((n, 3))
        nrm[np.arange(n), axis_idx] = sign
        ub += [geoms.box_body[k]] * n
        up.append(c + local @ rot.T)
        un.append(nrm @ rot.T)
    surface = HandPointSet(np.array(ub), np.concatenate(up), np.concatenate(un))

    # Penetration probes: points whose distance to the object must stay above their radius.
    # A capsule is exactly the set of points within r of its axis, so probes on the axis every
    # r/2 with radius r measure capsule penetration to within ~3% of r. Boxes (the palm) get
    # zero-radius probes on a grid over their surface, edges included: inscribed spheres
    # would leave the edges and corners of the palm uncovered by several millimetres.
    kb, kp, kr = [], [], []
    for k in range(len(geoms.cap_body)):
        p0, p1, r = geoms.cap_p0[k], geoms.cap_p1[k], geoms.cap_radius[k]
        n_probe = int(np.ceil(np.linalg.norm(p1 - p0) / (0.5 * r))) + 1
        for t in np.linspace(0.0, 1.0, n_probe):
            kb.append(geoms.cap_body[k])
            kp.append(p0 + t * (p1 - p0))
            kr.append(r)
    for k in range(len(geoms.box_body)):
        c, rot, h = geoms.box_center[k], geoms.box_rot[k], geoms.box_half[k]
        grids = [np.linspace(-h[i], h[i], max(2, int(np.ceil(2 * h[i] / PROBE_SPACING)) + 1))
                 for i in range(3)]  # fmt: skip
        gx, gy, gz = np.meshgrid(*grids, indexing="ij")
        local = np.stack([gx, gy, gz], -1).reshape(-1, 3)
        on_face = (np.isclose(np.abs(local), h).any(axis=1))
        for q in local[on_face]:
            kb.append(geoms.box_body[k])
            kp.append(c + rot @ q)
            kr.append(0.0)
    probes = HandPointSet(np.array(kb), np.array(kp), radius=np.array(kr))
    return {"contacts": contacts, "spen": spen, "surface": surface, "probes": probes}


@functools.lru_cache(maxsize=1)
def _cached_right_sets() -> dict[str, HandPointSet]:
    return _right_hand_point_sets()


@dataclass(frozen=True)
class PosedGeoms:
    """A batch of posed hands' collision geoms in world frame (see ``posed_geoms``); indexing
    picks hands, so a subset of (hand, point) pairs is evaluated without re-posing."""

    p0: torch.Tensor  # [B, C, 3] capsule segment starts
    p1: torch.Tensor  # [B, C, 3] capsule segment ends
    box_center: torch.Tensor  # [B, K, 3]
    box_rot: torch.Tensor  # [B, K, 3, 3] box-to-world rotations

    def __getitem__(self, index) -> PosedGeoms:
        return PosedGeoms(self.p0[index], self.p1[index], self.box_center[index],
                          self.box_rot[index])  # fmt: skip


class HandKinematics:
    """Forward kinematics of one ShadowHand over a batch: wrist pose + 22 joints -> body frames.

    ``forward`` returns body rotations [B, nb, 3, 3] and positions [B, nb, 3] in the frame the
    wrist pose is expressed in; body 0 is the palm (the wrist frame itself).
    """

    def __init__(self, side: str, dtype: torch.dtype = torch.float32) -> None:
        if side not in SIDES:
            raise ValueError(f"hand side must be one of {SIDES}, got {side!r}")
        m = hand_model(side)
        self.side = side
        self.dtype = dtype
        self.n_bodies = m.nbody - 1
        self.body_names = tuple(m.body(i + 1).name for i in range(self.n_bodies))
        self.joint_names = tuple(m.joint(j).name for j in range(m.njnt))
        self.n_joints = m.njnt
        t = functools.partial(torch.as_tensor, dtype=dtype)
        self.lower = t(m.jnt_range[:, 0].copy())
        self.upper = t(m.jnt_range[:, 1].copy())
        self.parent = [int(m.body_parentid[i + 1]) - 1 for i in range(self.n_bodies)]
        self.body_pos = t(m.body_pos[1:].copy())
        self.body_rot = quat_to_matrix(t(m.body_quat[1:].copy()))
        self.body_joint = [
            int(m.body_jntadr[i + 1]) if m.body_jntnum[i + 1] else -1 for i in range(self.n_bodies)
        ]
        for i, j in enumerate(self.body_joint):
            if m.body_jntnum[i + 1] > 1:
                raise NotImplementedError(f"body {self.body_names[i]} has several joints")
            if j >= 0 and m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise NotImplementedError("only hinge finger joints are supported")
        self.jnt_axis = t(m.jnt_axis.copy())
        self.jnt_pos = t(m.jnt_pos.copy())
        jointed = [i for i, j in enumerate(self.body_joint) if j >= 0]
        self._jointed = torch.as_tensor(jointed, dtype=torch.long)
        self._body_joint_idx = torch.as_tensor([self.body_joint[i] for i in jointed])
        self._joint_axis_of_body = self.jnt_axis[self._body_joint_idx]
        self._anchor_of_body = self.jnt_pos[self._body_joint_idx]
        if self.parent[0] != -1 or any(p < 0 for p in self.parent[1:]):
            raise NotImplementedError("the palm must be the single root body")
        depth = [0] * self.n_bodies
        for i in range(1, self.n_bodies):
            depth[i] = depth[self.parent[i]] + 1
        order = [0]  # bodies in output-slot order: level by level
        self._levels: list[tuple[torch.Tensor, torch.Tensor]] = []
        for level in range(1, max(depth) + 1):
            bodies = [i for i in range(self.n_bodies) if depth[i] == level]
            parent_slots = [order.index(self.parent[i]) for i in bodies]
            self._levels.append((torch.as_tensor(bodies), torch.as_tensor(parent_slots)))
            order += bodies
        self._slot_of_body = torch.as_tensor([order.index(i) for i in range(self.n_bodies)])

        g = _collision_geoms(m)
        self.cap_body = torch.as_tensor(g.cap_body, dtype=torch.long)
        self.cap_p0, self.cap_p1 = t(g.cap_p0), t(g.cap_p1)
        self.cap_radius = t(g.cap_radius)
        self.box_body = torch.as_tensor(g.box_body, dtype=torch.long)
        self.box_center, self.box_rot, self.box_half = (
            t(g.box_center), t(g.box_rot), t(g.box_half)
        )  # fmt: skip

        sets = _cached_right_sets()
        if side == "left":
            sets = {k: v.mirrored() for k, v in sets.items()}
        self.point_sets = sets
        self.contact_body = torch.as_tensor(sets["contacts"].body, dtype=torch.long)
        self.contact_local = t(sets["contacts"].local)
        self.contact_normal_local = t(sets["contacts"].normal)
        self.spen_body = torch.as_tensor(sets["spen"].body, dtype=torch.long)
        self.spen_local = t(sets["spen"].local)
        self.spen_radius = t(sets["spen"].radius)
        self.surface_body = torch.as_tensor(sets["surface"].body, dtype=torch.long)
        self.surface_local = t(sets["surface"].local)
        self.surface_normal_local = t(sets["surface"].normal)
        self.probe_body = torch.as_tensor(sets["probes"].body, dtype=torch.long)
        self.probe_local = t(sets["probes"].local)
        self.probe_radius = t(sets["probes"].radius)
        # Finger a body belongs to (its first two letters: ff/mf/rf/lf/th, or the palm), used
        # to skip keypoint pairs that are close by construction along one finger.
        group = [n[:2] if n != "palm" else "pa" for n in self.body_names]
        codes = {gname: i for i, gname in enumerate(sorted(set(group)))}
        self.body_group = torch.as_tensor([codes[gname] for gname in group])

    @property
    def n_contacts(self) -> int:
        return int(self.contact_body.shape[0])

    def forward(
        self, wrist_pos: torch.Tensor, wrist_rot: torch.Tensor, joints: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """wrist_pos [B,3], wrist_rot [B,3,3], joints [B,22] -> (rot [B,nb,3,3], pos [B,nb,3])."""
        if joints.shape[-1] != self.n_joints:
            raise ValueError(f"joints must have {self.n_joints} columns, got {joints.shape}")
        b = joints.shape[0]
        # Local transform of every body w.r.t. its parent: T(pos, rot) * [anchor-rotation(q)].
        r_local = self.body_rot.expand(b, -1, -1, -1)
        p_local = self.body_pos.expand(b, -1, -1)
        if self._jointed.numel():
            q = joints[:, self._body_joint_idx]  # [B, nj_bodies]
            rj = axis_angle_to_matrix(self._joint_axis_of_body.expand(b, -1, -1), q)
            shift = self._anchor_of_body - (rj @ self._anchor_of_body.unsqueeze(-1)).squeeze(-1)
            r_j = r_local[:, self._jointed]
            p_local = p_local.clone()
            p_local[:, self._jointed] = p_local[:, self._jointed] + (
                r_j @ shift.unsqueeze(-1)).squeeze(-1)  # fmt: skip
            r_local = r_local.clone()
            r_local[:, self._jointed] = r_j @ rj
        # Compose level by level (bodies at equal depth are independent): ~7 batched steps
        # instead of one per body.
        rots = [wrist_rot.unsqueeze(1) @ r_local[:, :1]]
        poss = [wrist_pos.unsqueeze(1) + (wrist_rot.unsqueeze(1) @ p_local[:, :1, :, None])[..., 0]]
        for bodies, parent_slots in self._levels:
            r_all, p_all = torch.cat(rots, dim=1), torch.cat(poss, dim=1)
            r_par, p_par = r_all[:, parent_slots], p_all[:, parent_slots]
            rots.append(r_par @ r_local[:, bodies])
            poss.append(p_par + (r_par @ p_local[:, bodies, :, None])[..., 0])
        r_out, p_out = torch.cat(rots, dim=1), torch.cat(poss, dim=1)
        return r_out[:, self._slot_of_body], p_out[:, self._slot_of_body]

    @staticmethod
    def transform(
        rot: torch.Tensor, pos: torch.Tensor, body: torch.Tensor, local: torch.Tensor
    ) -> torch.Tensor:
        """Attach body-frame points to posed bodies: -> [B, P, 3]."""
        return (rot[:, body] @ local.unsqueeze(-1)).squeeze(-1) + pos[:, body]

    @staticmethod
    def rotate(rot: torch.Tensor, body: torch.Tensor, local_dir: torch.Tensor) -> torch.Tensor:
        return (rot[:, body] @ local_dir.unsqueeze(-1)).squeeze(-1)

    def posed_geoms(self, rot: torch.Tensor, pos: torch.Tensor) -> PosedGeoms:
        """The collision geoms of hands posed as (rot [B,nb,3,3], pos [B,nb,3]), in world frame."""
        p0 = self.transform(rot, pos, self.cap_body, self.cap_p0)  # [B, C, 3]
        p1 = self.transform(rot, pos, self.cap_body, self.cap_p1)
        if self.box_body.numel():
            r_box = rot[:, self.box_body] @ self.box_rot  # [B, K, 3, 3]
            c_box = self.transform(rot, pos, self.box_body, self.box_center)  # [B, K, 3]
        else:
            r_box, c_box = rot.new_zeros(rot.shape[0], 0, 3, 3), pos.new_zeros(pos.shape[0], 0, 3)
        return PosedGeoms(p0, p1, c_box, r_box)

    def geom_distance(self, geoms: PosedGeoms, x: torch.Tensor) -> torch.Tensor:
        """Signed distance of points x [B, N, 3] to posed geoms (batch B each) -> [B, N]."""
        p0, p1 = geoms.p0, geoms.p1
        seg = p1 - p0
        rel = x.unsqueeze(2) - p0.unsqueeze(1)  # [B, N, C, 3]
        t = ((rel * seg.unsqueeze(1)).sum(-1) / (seg * seg).sum(-1).unsqueeze(1)).clamp(0, 1)
        closest = rel - t.unsqueeze(-1) * seg.unsqueeze(1)
        d_cap = (closest.square().sum(-1) + 1e-12).sqrt() - self.cap_radius  # [B, N, C]
        d = d_cap.min(dim=-1).values
        if self.box_body.numel():
            local = ((x.unsqueeze(2) - geoms.box_center.unsqueeze(1)).unsqueeze(-2)
                     @ geoms.box_rot.unsqueeze(1))  # fmt: skip
            q = local.squeeze(-2).abs() - self.box_half  # [B, N, K, 3]
            outside = (q.clamp(min=0).square().sum(-1) + 1e-12).sqrt()
            inside = q.max(dim=-1).values.clamp(max=0)
            d = torch.minimum(d, (outside + inside).min(dim=-1).values)
        return d

    def signed_distance(
        self, rot: torch.Tensor, pos: torch.Tensor, x: torch.Tensor
    ) -> torch.Tensor:
        """Signed distance of points x [B, N, 3] to the posed hand (union of collision geoms).

        Positive outside, negative inside; exact for capsules and boxes (min over geoms).
        Differentiable in x and in the body poses.
        """
        return self.geom_distance(self.posed_geoms(rot, pos), x)

    def bounding_sphere(self, geoms: PosedGeoms) -> tuple[torch.Tensor, torch.Tensor]:
        """A sphere (centre [B, 3], radius [B]) holding every posed geom: a capsule lies within
        its radius of the farther segment end from any centre (distance is convex along the
        segment), a box within its half-diagonal of its centre. So the signed distance of a
        point x is at least |x - centre| - radius (used to skip far points, exactly)."""
        centres = torch.cat([geoms.p0, geoms.p1, geoms.box_center], dim=1)  # [B, G, 3]
        reach = torch.cat([self.cap_radius, self.cap_radius, self.box_half.norm(dim=-1)])
        centre = centres.mean(1)
        radius = ((centres - centre.unsqueeze(1)).norm(dim=-1) + reach).max(dim=1).values
        return centre, radius


@functools.lru_cache(maxsize=4)
def hand_kinematics(side: str, dtype: torch.dtype = torch.float32) -> HandKinematics:
    """Cached :class:`HandKinematics` per side and dtype."""
    return HandKinematics(side, dtype)


class StackedHandsFK:
    """Forward kinematics of several hands with one body tree (the right and left ShadowHand)
    in one batched pass: the per-hand loop, the per-level concatenations and the index
    gathers of :meth:`HandKinematics.forward` cost more than its arithmetic at B = 256.

    Every body's frame relative to its parent, as a 4 x 4 homogeneous matrix, is affine in
    (sin q, 1 - cos q) of its hinge (Rodrigues: R(q) = I + sin q K + (1 - cos q) K^2 with K
    the axis' cross-product matrix, and the anchor shift a - R(q) a is linear in R(q)), so it
    is C0 + sin q C1 + (1 - cos q) C2 with constant C0, C1, C2 per hand and body. A body's
    world frame is its parent's times that matrix, one batched matmul per tree level.

    Frames come out in *slot order* (level by level; ``slot_of_body`` maps body -> slot) as
    [B, H, nb, 3, 4] = [rotation | position]; :meth:`HandKinematics.forward` of each hand is
    the reference computation (tested equal).
    """

    def __init__(self, hands: tuple[HandKinematics, ...]) -> None:
        first = hands[0]
        for hk in hands[1:]:
            if hk.parent != first.parent or hk.body_joint != first.body_joint:
                raise ValueError("stacked hands must share one body tree and joint layout")
        self.n_hands, self.n_bodies, self.n_joints = len(hands), first.n_bodies, first.n_joints
        self.dtype = first.dtype
        order = [0] + [int(b) for bodies, _ in first._levels for b in bodies.tolist()]
        self.slot_of_body = first._slot_of_body.clone()
        self.body_of_slot = torch.as_tensor(order)
        # Per level: (first slot, slot count, parent slots as a slice of the previous level
        # when they are contiguous there, else an index tensor).
        self._levels: list[tuple[int, int, slice | torch.Tensor]] = []
        start, prev_start = 1, 0
        for bodies, parent_slots in first._levels:
            n = len(bodies)
            rel = parent_slots - prev_start
            lo = int(rel.min())
            contiguous = (rel.min() >= 0 and torch.equal(rel, torch.arange(lo, lo + n))
                          and int(parent_slots.max()) < start)  # fmt: skip
            parents: slice | torch.Tensor = (slice(lo, lo + n) if contiguous
                                             else parent_slots.clone())  # fmt: skip
            self._levels.append((start, n, parents))
            prev_start, start = start, start + n
        joint = torch.as_tensor([first.body_joint[b] for b in order])
        self._has_joint = (joint >= 0).to(self.dtype)  # [nb] 0 for fixed bodies
        self._joint_of_slot = joint.clamp(min=0)
        c0, c1, c2 = [], [], []
        for hk in hands:
            rot = hk.body_rot.double()[self.body_of_slot]  # [nb, 3, 3]
            pos = hk.body_pos.double()[self.body_of_slot]
            axis = hk.jnt_axis.double()[self._joint_of_slot] * self._has_joint.double()[:, None]
            anchor = hk.jnt_pos.double()[self._joint_of_slot]
            k = torch.zeros(len(order), 3, 3, dtype=torch.float64)
            k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
            k = k - k.transpose(1, 2)
            k2 = k @ k
            m0 = torch.zeros(len(order), 4, 4, dtype=torch.float64)
            m0[:, :3, :3], m0[:, :3, 3], m0[:, 3, 3] = rot, pos, 1.0
            m1, m2 = torch.zeros_like(m0), torch.zeros_like(m0)
            # p_local(q) = pos + rot (a - R(q) a) = pos - sin q rot K a - (1-cos q) rot K^2 a
            m1[:, :3, :3], m1[:, :3, 3] = rot @ k, -(rot @ k @ anchor[..., None])[..., 0]
            m2[:, :3, :3], m2[:, :3, 3] = rot @ k2, -(rot @ k2 @ anchor[..., None])[..., 0]
            c0.append(m0), c1.append(m1), c2.append(m2)
        # float64 products above, one rounding to the working dtype here
        self._c0, self._c1, self._c2 = (torch.stack(c).to(self.dtype) for c in (c0, c1, c2))
        # A fixed root at the wrist frame (the ShadowHand palm): its frame is the wrist pose.
        self._root_is_wrist = bool(self._has_joint[0] == 0 and torch.equal(
            self._c0[:, 0], torch.eye(4, dtype=self.dtype).expand(self.n_hands, 4, 4)))

    def forward_slots(self, wrist_pos: torch.Tensor, wrist_rot: torch.Tensor,
                      joints: torch.Tensor) -> torch.Tensor:  # fmt: skip
        """wrist_pos [B, H, 3], wrist_rot [B, H, 3, 3], joints [B, H, nj] -> world frames
        [B, H, nb, 3, 4] in slot order."""
        if joints.shape[-1] != self.n_joints or joints.shape[1] != self.n_hands:
            raise ValueError(f"joints must be [B, {self.n_hands}, {self.n_joints}], "
                             f"got {tuple(joints.shape)}")  # fmt: skip
        q = joints[..., self._joint_of_slot]  # [B, H, nb]
        s = (torch.sin(q) * self._has_joint)[..., None, None]
        t = ((1 - torch.cos(q)) * self._has_joint)[..., None, None]
        local = self._c0 + s * self._c1 + t * self._c2  # [B, H, nb, 4, 4]
        # split, not slices: one backward concatenation instead of a zero-filled full-size
        # gradient per slice
        local_of_level = local.split([1] + [n for _, n, _ in self._levels], dim=2)
        wrist = torch.cat([wrist_rot, wrist_pos.unsqueeze(-1)], dim=-1)  # [B, H, 3, 4]
        root = wrist.unsqueeze(2)
        frames = [root if self._root_is_wrist else root @ local_of_level[0]]
        for (_, _, parents), level_local in zip(self._levels, local_of_level[1:], strict=True):
            parent = frames[-1][:, :, parents] if isinstance(parents, slice) else (
                torch.cat(frames, dim=2)[:, :, parents])  # fmt: skip
            frames.append(parent @ level_local)
        return torch.cat(frames, dim=2)

    def forward(self, wrist_pos: torch.Tensor, wrist_rot: torch.Tensor,
                joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """As :meth:`HandKinematics.forward` for all hands: (rot [B, H, nb, 3, 3], pos
        [B, H, nb, 3]) in body order."""
        frames = self.forward_slots(wrist_pos, wrist_rot, joints)[:, :, self.slot_of_body]
        return frames[..., :3], frames[..., 3]
