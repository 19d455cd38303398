"""Procedural four-legged animals: registered training shapes for the prior, made by our own code.

No licence-clean set of registered animal scans exists (the benchmark's cats and dogs are
evaluation shapes and never train the prior), and a prior that has seen only people loses
to the resolvent mask on them. So this module builds animals from a skeleton:

* a **body plan** (:class:`BodyPlan`): spine, neck, head, tail and four three-bone legs,
  with lengths and radii drawn from broad ranges (a dachshund to a horse-like build);
* a **surface**: the smooth union of the bones' tapered capsules as a signed-distance-like
  field, cut by :func:`marching_tetrahedra` and decimated to a few thousand vertices;
* **poses**: bounded random joint rotations, forward kinematics, and linear blend skinning
  with weights that fall off with the distance to each bone, so every posed shape keeps the
  rest mesh's connectivity (vertex i <-> vertex i, the ground truth of the maps).

Coordinates: x forward (towards the head), y up, z to the animal's left; units are body
lengths of about 1 (the maps do not depend on scale).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..mesh import decimate, euler_characteristic

# the six tetrahedra of a cube that all share its main diagonal (corner 0 to corner 6); with
# the same split in every cube, neighbouring cubes cut their shared face the same way
_CUBE_CORNERS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
_CUBE_TETS = np.array([[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]])


def marching_tetrahedra(values: np.ndarray, origin: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The zero level set of a sampled field as a triangle mesh, outward (towards positive values).

    Args:
        values: (nx, ny, nz) field on a regular grid, negative inside.
        origin: (3,) position of ``values[0, 0, 0]``; spacing: grid step.
    Returns:
        verts (n, 3), faces (m, 3) int64: one vertex per cut grid edge (shared by every
        triangle through it, so the surface is closed where the field is negative inside the
        grid), each triangle's normal pointing out of the negative region.
    """
    shape = np.array(values.shape)
    cells = np.stack(np.meshgrid(*[np.arange(s - 1) for s in shape], indexing="ij"), -1).reshape(-1, 3)
    corner_flat = np.ravel_multi_index(tuple((cells[:, None] + _CUBE_CORNERS[None]).transpose(2, 0, 1)), shape)
    flat = values.ravel()
    inside = flat[corner_flat] < 0  # (cells, 8)
    mixed = inside.any(1) & ~inside.all(1)  # only cells the surface passes through
    tets = corner_flat[mixed][:, _CUBE_TETS].reshape(-1, 4)  # (t, 4) grid point indices
    tin = flat[tets] < 0
    n_in = tin.sum(1)
    keep = (n_in > 0) & (n_in < 4)
    tets, tin, n_in = tets[keep], tin[keep], n_in[keep]

    tris = []  # each triangle as three (inside point, outside point) grid edges
    # one corner on its own side (1 or 3 inside): a triangle through its three edges
    for lone_inside in (True, False):
        sel = n_in == (1 if lone_inside else 3)
        t, s = tets[sel], tin[sel] if lone_inside else ~tin[sel]
        order = np.argsort(~s, axis=1, kind="stable")  # the lone corner first
        t = np.take_along_axis(t, order, 1)
        lone, rest = t[:, :1], t[:, 1:]
        pair = np.stack([np.repeat(lone, 3, 1), rest], -1) if lone_inside else np.stack([rest, np.repeat(lone, 3, 1)], -1)
        tris.append(pair)  # (t, 3, 2): (inside, outside) per edge
    # two inside, two outside: a quad through the four mixed edges, as two triangles
    sel = n_in == 2
    t = np.take_along_axis(tets[sel], np.argsort(~tin[sel], axis=1, kind="stable"), 1)  # inside first
    a, b, c, d = t.T  # a, b inside; c, d outside
    quad = np.stack([np.stack([a, c], -1), np.stack([a, d], -1), np.stack([b, d], -1), np.stack([b, c], -1)], 1)
    tris.append(quad[:, [0, 1, 2]])
    tris.append(quad[:, [0, 2, 3]])
    tri_edges = np.concatenate(tris)  # (m, 3, 2)

    key = tri_edges[..., 0].astype(np.int64) * flat.size + tri_edges[..., 1]
    uniq, inv = np.unique(key.ravel(), return_inverse=True)
    p_in, p_out = uniq // flat.size, uniq % flat.size
    f_in, f_out = flat[p_in], flat[p_out]
    w = f_in / (f_in - f_out)  # where the field crosses zero along the edge
    pos_in = origin + spacing * np.stack(np.unravel_index(p_in, shape), -1)
    pos_out = origin + spacing * np.stack(np.unravel_index(p_out, shape), -1)
    verts = pos_in + w[:, None] * (pos_out - pos_in)
    faces = inv.reshape(-1, 3).astype(np.int64)

    # orient each triangle outwards: along (outside - inside) of its edges
    outward = (pos_out - pos_in)[faces].sum(1)
    normal = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    flip = (normal * outward).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    return verts, faces


@dataclass
class Bone:
    """One bone of the skeleton: its parent's index (-1: root), rest head and tail (3,),
    radii at both ends, and its joint's rotation limit in degrees (about each axis)."""

    parent: int
    head: np.ndarray
    tail: np.ndarray
    r_head: float
    r_tail: float
    limit: tuple


#: ranges of the body plan's proportions, in body lengths (uniform draws)
BODY_RANGES = {
    "height": (0.45, 1.1),        # leg length over body length: a dachshund to a horse
    "girth": (0.10, 0.22),        # chest radius
    "waist": (0.65, 1.0),         # hip radius over chest radius
    "leg": (0.035, 0.08),         # upper leg radius
    "neck": (0.12, 0.45),         # neck length
    "neck_rise": (20.0, 65.0),    # neck angle above the horizontal, degrees
    "head": (0.16, 0.34),         # head length
    "head_radius": (0.06, 0.13),
    "tail": (0.15, 0.9),          # tail length
    "tail_radius": (0.015, 0.05),
    "ears": (0.0, 0.12),          # ear length (none below 0.03)
}


class BodyPlan:
    """A random four-legged animal: its bones in the rest pose (standing, facing +x).

    ``params``: the drawn proportions (:data:`BODY_RANGES`)."""

    def __init__(self, rng: np.random.Generator):
        p = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in BODY_RANGES.items()}
        self.params = p
        bones: list[Bone] = []

        def add(parent, head, tail, r0, r1, limit):
            bones.append(Bone(parent, np.asarray(head, float), np.asarray(tail, float), r0, r1, limit))
            return len(bones) - 1

        h = p["height"]
        chest, hip = p["girth"], p["girth"] * p["waist"]
        y0 = h + 0.3 * chest  # spine height
        # spine, hips to shoulders, in three bones
        xs = np.linspace(-0.5, 0.5, 4)
        spine = []
        parent = -1
        for i in range(3):
            r0 = hip + (chest - hip) * i / 3
            r1 = hip + (chest - hip) * (i + 1) / 3
            parent = add(parent, [xs[i], y0, 0], [xs[i + 1], y0, 0], r0, r1, (8, 12, 12))
            spine.append(parent)
        # neck and head
        rise = np.deg2rad(p["neck_rise"])
        neck_end = np.array([0.5 + p["neck"] * np.cos(rise), y0 + p["neck"] * np.sin(rise), 0])
        neck = add(spine[-1], [0.5, y0, 0], neck_end, 0.75 * chest, 0.9 * p["head_radius"], (25, 30, 25))
        head_end = neck_end + np.array([p["head"], -0.25 * p["head"], 0])
        head = add(neck, neck_end, head_end, p["head_radius"], 0.45 * p["head_radius"], (20, 30, 25))
        if p["ears"] > 0.03:
            for side in (1, -1):
                base = neck_end + np.array([0.15 * p["head"], 0.6 * p["head_radius"], side * 0.5 * p["head_radius"]])
                add(head, base, base + np.array([-0.2, 1.0, 0.25 * side]) * p["ears"],
                    0.35 * p["head_radius"], 0.1 * p["head_radius"], (15, 15, 15))
        # tail, three bones drooping backwards
        tip = np.array([-0.5, y0, 0])
        parent = spine[0]
        for i in range(3):
            nxt = tip + p["tail"] / 3 * np.array([-np.cos(0.35 * (i + 1)), -np.sin(0.35 * (i + 1)), 0])
            r0 = p["tail_radius"] * (1.0 - 0.25 * i)
            parent = add(parent, tip, nxt, r0, r0 * 0.75, (30, 35, 35))
            tip = nxt
        # legs: upper, lower, foot
        for x, sp, rad in ((0.42, spine[-1], chest), (-0.42, spine[0], hip)):
            for side in (1, -1):
                z = side * 0.6 * rad
                hip_pt = np.array([x, y0 - 0.3 * rad, z])
                knee = np.array([x + (0.04 if x < 0 else -0.03) * h, y0 - 0.3 * rad - 0.5 * h, z])
                ankle = np.array([x - (0.06 if x < 0 else 0.0) * h, 0.08 * h, z])
                toe = ankle + np.array([0.12 * h + 0.05, -0.08 * h + 0.02, 0])
                r = p["leg"]
                b1 = add(sp, hip_pt, knee, r, 0.7 * r, (10, 10, 30))
                b2 = add(b1, knee, ankle, 0.7 * r, 0.55 * r, (5, 5, 45))
                add(b2, ankle, toe, 0.6 * r, 0.5 * r, (5, 10, 30))
        self.bones = bones

    def capsule_distances(self, points: np.ndarray) -> np.ndarray:
        """(n, B) distance from each point (n, 3) to each bone's tapered capsule (negative
        inside): the surface's field and the skinning weights both come from it."""
        d = np.empty((len(points), len(self.bones)))
        for j, b in enumerate(self.bones):
            axis = b.tail - b.head
            t = np.clip((points - b.head) @ axis / max(float(axis @ axis), 1e-12), 0.0, 1.0)
            nearest = b.head + t[:, None] * axis
            d[:, j] = np.linalg.norm(points - nearest, axis=1) - (b.r_head + (b.r_tail - b.r_head) * t)
        return d

    def field(self, points: np.ndarray, blend: float = 0.025) -> np.ndarray:
        """(n,) smooth union of the capsules (soft minimum of their distances): negative inside."""
        d = self.capsule_distances(points)
        m = d.min(1)
        return m - blend * np.log(np.exp(-(d - m[:, None]) / blend).sum(1))

    def rest_mesh(self, spacing: float = 0.018, n_verts: int = 3000) -> tuple[np.ndarray, np.ndarray]:
        """The animal's surface in the rest pose: (verts (n, 3), faces (m, 3)), one component,
        decimated to about ``n_verts`` vertices."""
        from .data import largest_component

        ends = np.array([e for b in self.bones for e in (b.head, b.tail)])
        pad = max(max(b.r_head, b.r_tail) for b in self.bones) + 4 * spacing
        lo, hi = ends.min(0) - pad, ends.max(0) + pad
        axes = [np.arange(lo[i], hi[i] + spacing, spacing) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        values = self.field(grid.reshape(-1, 3)).reshape(grid.shape[:3])
        verts, faces = marching_tetrahedra(values, lo, spacing)
        verts, faces, _ = largest_component(verts, faces)
        verts, faces = decimate(verts, faces, n_verts)
        verts, faces, _ = largest_component(verts, faces)
        return verts, faces

    def skinning_weights(self, verts: np.ndarray, falloff: float = 0.03) -> np.ndarray:
        """(n, B) linear-blend-skinning weights: a soft minimum of the distance to each bone's
        capsule, so each vertex follows its nearest bones and joints bend smoothly."""
        d = self.capsule_distances(verts)
        w = np.exp(-(d - d.min(1, keepdims=True)) / falloff)
        return w / w.sum(1, keepdims=True)

    def random_pose(self, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
        """(B, 3, 3) joint rotations: about x, y, z by uniform angles within each bone's limits."""
        from scipy.spatial.transform import Rotation

        limits = np.array([b.limit for b in self.bones], float) * scale
        angles = rng.uniform(-1.0, 1.0, limits.shape) * limits
        return Rotation.from_euler("xyz", angles, degrees=True).as_matrix()

    def posed(self, verts: np.ndarray, weights: np.ndarray, joint_rotations: np.ndarray) -> np.ndarray:
        """(n, 3) the rest vertices moved by forward kinematics and linear blend skinning.

        Each bone turns about its head by its joint rotation, after its parent's motion."""
        B = len(self.bones)
        R, t = np.empty((B, 3, 3)), np.empty((B, 3))  # world motion of each bone: x -> R x + t
        for j, b in enumerate(self.bones):  # parents come before their children
            Rp, tp = (np.eye(3), np.zeros(3)) if b.parent < 0 else (R[b.parent], t[b.parent])
            R[j] = Rp @ joint_rotations[j]
            t[j] = Rp @ b.head + tp - R[j] @ b.head
        moved = np.einsum("bij,nj->nbi", R, verts) + t[None]  # (n, B, 3)
        return np.einsum("nb,nbi->ni", weights, moved)


class QuadrupedGenerator:
    """Registered families of animals: ``species`` random body plans, each meshed once and
    posed by :meth:`species`' draws (its members share the rest mesh's connectivity).

    ``n_verts``: vertices of each rest mesh after decimation; ``spacing``: the marching grid's
    step in body lengths (finer than the thinnest limb's radius, 0.035 at most); ``pose_scale``
    multiplies every joint's limits."""

    def __init__(self, seed: int = 0, n_verts: int = 3000, pose_scale: float = 1.0, spacing: float = 0.018):
        self.rng = np.random.default_rng(seed)
        self.n_verts = n_verts
        self.pose_scale = pose_scale
        self.spacing = spacing

    def species(self):
        """A new body plan: (rest verts (n, 3), faces (m, 3), a function drawing posed copies (n, 3))."""
        while True:  # a limb or ear touching the body closes a handle; real animals have none
            plan = BodyPlan(self.rng)
            verts, faces = plan.rest_mesh(self.spacing, self.n_verts)
            if euler_characteristic(faces) == 2:
                break
        weights = plan.skinning_weights(verts)

        def draw():
            stretch = np.diag(self.rng.uniform(0.9, 1.1, 3))  # mild overall proportions per individual
            return plan.posed(verts, weights, plan.random_pose(self.rng, self.pose_scale)) @ stretch

        return verts, faces, draw
