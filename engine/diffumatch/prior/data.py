"""Training maps for the prior: |C| between registered shapes (same connectivity).

For registered shapes S, T (vertex i <-> vertex i) the ground-truth functional map
is ``C_{S->T} = Phi_T^T M_T Phi_S`` (k x k, default k = 30); the prior learns |C|.

Sources:

* ``anny`` (default, licence-clean): the `anny` body model (Apache-2.0 code, CC0
  MakeHuman assets) with random phenotypes and random bounded joint rotations;
  only the body component is kept (eyes and teeth are separate components).
* ``faust-registrations``: ``FAUST_registrations/shapes/tr_reg_*.ply`` (research-only
  data: for comparison, never for shipped weights).
* ``quadrupeds`` (licence-clean, our own code): procedural four-legged animals
  (:mod:`.quadrupeds`), each random species meshed once and posed several times.

Each shape contributes template->shape and shape->template maps, and random
shape<->shape pairs within a family of registered shapes fill the set up to the
requested count.
"""
from __future__ import annotations

import json
import os
import re
import time

import numpy as np

from ..mesh import clean_mesh, load_mesh
from ..spectral import atomic_save_npz, eigenbasis, laplacian_and_mass

# maximum rotation (degrees) per bone-name pattern; unmatched bones stay at rest
ANNY_JOINT_LIMITS = [
    (r"^upperleg01\.", 45), (r"^lowerleg01\.", 55), (r"^foot\.", 20), (r"^toe", 8),
    (r"^upperarm01\.", 60), (r"^lowerarm01\.", 55), (r"^wrist\.", 25), (r"^finger|^metacarpal", 12),
    (r"^clavicle\.", 8), (r"^shoulder01\.", 12), (r"^spine0[1-5]$", 10), (r"^neck0[1-3]$", 10), (r"^head$", 20),
]


# phenotype parameters are sampled uniformly in these ranges ([0, 1] when absent): adults
# (MakeHuman age 0.5 is 25 years) of moderate build, both genders. The full ranges (children,
# extreme weights and proportions) put the maps' statistics far from real scans': a per-entry
# Gaussian fitted to them gives 4.42 on the FAUST dev pairs in fast mode, these ranges with
# poses at 1.5x the joint limits 2.15 (docs/BENCHMARKS.md, "The learned prior").
ANNY_PHENOTYPE_RANGES: dict = {"age": (0.45, 0.95), "muscle": (0.3, 0.7), "weight": (0.3, 0.7),
                               "height": (0.3, 0.7), "proportions": (0.3, 0.7)}
ANNY_POSE_SCALE = 1.5  # multiplies ANNY_JOINT_LIMITS


def largest_component(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the connected component with most vertices: (verts, faces, kept original indices)."""
    import scipy.sparse as sp
    import scipy.sparse.csgraph as csgraph

    n = len(verts)
    adj = sp.coo_matrix((np.ones(faces.size), (faces.ravel(), np.roll(faces, 1, axis=1).ravel())), shape=(n, n))
    _, label = csgraph.connected_components(adj, directed=False)
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    counts = np.bincount(label[used], minlength=label.max() + 1)
    keep = np.flatnonzero(label == np.argmax(counts))
    new = np.full(n, -1, np.int64)
    new[keep] = np.arange(len(keep))
    f = new[faces]
    f = f[(f >= 0).all(1)]
    return verts[keep], f, keep


def random_rotations(n: int, max_deg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(n, J, 3, 3) rotations about uniform random axes by angles ~ U(0, max_deg[j])."""
    J = len(max_deg)
    axis = rng.standard_normal((n, J, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    ang = np.deg2rad(rng.uniform(0, 1, (n, J)) * max_deg[None])
    K = np.zeros((n, J, 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    s, c = np.sin(ang)[..., None, None], np.cos(ang)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)  # Rodrigues


class AnnyGenerator:
    """Random people from the `anny` model (needs ``pip install anny``).

    ``phenotype_ranges`` (name -> (lo, hi)) is merged into :data:`ANNY_PHENOTYPE_RANGES`
    (a parameter in neither is drawn from [0, 1]); ``pose_scale`` replaces :data:`ANNY_POSE_SCALE`.
    """

    def __init__(self, seed: int = 0, phenotype_ranges: dict | None = None, pose_scale: float | None = None):
        try:
            import anny
            import torch
        except ImportError as exc:
            raise RuntimeError("the anny source needs the 'anny' package: pip install anny") from exc
        self.torch = torch
        self.model = anny.Anny().to(dtype=torch.float32)
        self.rng = np.random.default_rng(seed)
        self.phenotype_ranges = {**ANNY_PHENOTYPE_RANGES, **(phenotype_ranges or {})}
        labels = list(self.model.bone_labels)
        self.pose_scale = ANNY_POSE_SCALE if pose_scale is None else pose_scale
        self.max_deg = np.zeros(len(labels))
        for j, name in enumerate(labels):
            for pat, deg in ANNY_JOINT_LIMITS:
                if re.search(pat, name):
                    self.max_deg[j] = deg * self.pose_scale
                    break
        faces = self.model.faces.cpu().numpy().astype(np.int64)
        rest = self._run(np.eye(4)[None].repeat(len(labels), 0)[None], {k: 0.5 for k in self.model.phenotype_labels})
        _, self.faces, self.keep = largest_component(rest[0], faces)

    def _run(self, pose: np.ndarray, phenotype: dict) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            out = self.model(pose_parameters=torch.as_tensor(pose, dtype=torch.float32),
                             phenotype_kwargs={k: torch.as_tensor(v, dtype=torch.float32) for k, v in phenotype.items()})
        return out["vertices"].double().numpy()

    def template(self) -> np.ndarray:
        """(n, 3) body vertices of the neutral person in the rest pose."""
        pose = np.eye(4)[None].repeat(len(self.max_deg), 0)[None]
        return self._run(pose, {k: 0.5 for k in self.model.phenotype_labels})[0][self.keep]

    def sample(self, batch: int) -> np.ndarray:
        """(batch, n, 3) random people (phenotypes uniform in their ranges) in random bounded poses."""
        rot = random_rotations(batch, self.max_deg, self.rng)
        pose = np.tile(np.eye(4), (batch, len(self.max_deg), 1, 1))
        pose[..., :3, :3] = rot
        phen = {k: self.rng.uniform(*self.phenotype_ranges.get(k, (0.0, 1.0)), batch)
                for k in self.model.phenotype_labels}
        return self._run(pose, phen)[:, self.keep]


def shape_basis(verts: np.ndarray, faces: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, k) eigenvectors and (n,) mass of a registered shape (unit area; no vertex merging)."""
    m = clean_mesh(verts, faces)
    if m.n_verts != len(verts):
        raise ValueError("registered shape lost vertices in cleaning; correspondence would break")
    W, mass = laplacian_and_mass(m.verts, m.faces)
    _, evecs = eigenbasis(W, mass, k)
    return evecs, mass


def gt_abs_fmap(evecs_src, evecs_tgt, mass_tgt) -> np.ndarray:
    """|C_{S->T}| = |Phi_T^T M_T Phi_S| for identity correspondence: (k, k) float32."""
    return np.abs(evecs_tgt.T @ (mass_tgt[:, None] * evecs_src)).astype(np.float32)


def build_dataset(source: str, out_path: str, n_shapes: int = 400, n_maps: int = 40000, k: int = 30,
                  seed: int = 0, data_root: str | None = None, progress: bool = True,
                  phenotype_ranges: dict | None = None, pose_scale: float | None = None,
                  per_species: int = 10, quadruped_options: dict | None = None) -> dict:
    """Generate shapes, their bases and |C| maps; save ``maps`` (N, k, k) float32 to ``out_path``.

    Shapes come in families that share one connectivity (vertex i <-> vertex i): anny's
    people and the FAUST registrations are one family, each procedural animal species
    (``quadrupeds``, :mod:`.quadrupeds`) is its own, of ``per_species`` posed shapes. Each
    shape gives its family template -> shape and shape -> template maps; random shape <-> shape
    pairs within a family fill the set up to ``n_maps``.

    ``phenotype_ranges`` / ``pose_scale`` (anny only): override :data:`ANNY_PHENOTYPE_RANGES`
    (merged into it, name -> (lo, hi)) and :data:`ANNY_POSE_SCALE`; ``pose_scale`` also
    scales the quadrupeds' joint limits. ``quadruped_options``: further keywords of
    :class:`~.quadrupeds.QuadrupedGenerator` (``n_verts``, ``spacing``).

    Returns a dict of statistics (counts, seconds) also stored in the file.
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    families = []  # (template verts, faces, iterator of the family's shapes' verts, count)
    if source == "anny":
        gen = AnnyGenerator(seed, phenotype_ranges, pose_scale)

        def people():
            left = n_shapes
            while left > 0:
                b = min(16, left)
                yield from gen.sample(b)
                left -= b
        families.append((gen.template(), gen.faces, people(), n_shapes))
    elif source == "faust-registrations":
        root = os.path.join(data_root or "", "FAUST_registrations", "shapes")
        files = sorted(f for f in os.listdir(root) if re.fullmatch(r"tr_reg_0[0-7]\d\.ply", f))
        loaded = [load_mesh(os.path.join(root, f)) for f in files]
        families.append((loaded[0][0], np.asarray(loaded[0][1]), (v for v, _ in loaded[1:]), len(loaded) - 1))
    elif source == "quadrupeds":
        from .quadrupeds import QuadrupedGenerator

        gen = QuadrupedGenerator(seed, pose_scale=1.0 if pose_scale is None else pose_scale,
                                 **(quadruped_options or {}))
        def posed(draw, count):
            for _ in range(count):
                yield draw()

        n_species = max(1, -(-n_shapes // per_species))
        for i in tqdm(range(n_species), desc="quadruped species", disable=not progress):
            verts, faces, draw = gen.species()
            count = min(per_species, n_shapes - i * per_species)  # the last species may have fewer
            families.append((verts, faces, posed(draw, count), count))
    else:
        raise ValueError(f"unknown prior data source '{source}' (anny, faust-registrations, quadrupeds)")

    t_basis = time.perf_counter()
    bases, family_of, maps = [], [], []
    with tqdm(total=sum(f[3] for f in families), desc=f"{source} shapes", disable=not progress) as bar:
        for fam, (template, faces, shapes, _) in enumerate(families):
            tmpl_evecs, tmpl_mass = shape_basis(template, faces, k)
            for v in shapes:
                ev, m = shape_basis(v, faces, k)
                bases.append((ev, m))
                family_of.append(fam)
                maps.append(gt_abs_fmap(tmpl_evecs, ev, m))  # template <-> shape, both directions
                maps.append(gt_abs_fmap(ev, tmpl_evecs, tmpl_mass))
                bar.update()
    t_basis = time.perf_counter() - t_basis
    family_of = np.asarray(family_of)
    members = [np.flatnonzero(family_of == fam) for fam in range(len(families))]
    n_possible = sum(len(m) * (len(m) - 1) for m in members)
    n_pair = min(max(n_maps - len(maps), 0), n_possible)
    pairs: dict = {}  # ordered (x, y) within a family, in draw order
    while len(pairs) < n_pair:
        for x in rng.integers(0, len(bases), size=4 * (n_pair - len(pairs)) + 16):
            mates = members[family_of[x]]
            y = int(mates[rng.integers(0, len(mates))])
            if y != x:
                pairs.setdefault((int(x), y), None)
    for x, y in tqdm(list(pairs)[:n_pair], desc="shape<->shape maps", disable=not progress):
        maps.append(gt_abs_fmap(bases[x][0], bases[y][0], bases[y][1]))
    maps = np.stack(maps)
    stats = {"source": source, "n_shapes": len(bases), "n_maps": int(len(maps)), "k": k, "seed": seed,
             "phenotype_ranges": json.dumps(gen.phenotype_ranges) if source == "anny" else "",
             "pose_scale": gen.pose_scale if source in ("anny", "quadrupeds") else 0.0,
             "n_families": len(families),
             "n_vertices": int(np.mean([len(f[0]) for f in families])), "seconds": time.perf_counter() - t0,
             "seconds_bases": t_basis}
    atomic_save_npz(out_path, maps=maps, **{f"stat_{key}": np.asarray(v) for key, v in stats.items()})
    return stats


def dataset_stats(path: str) -> dict:
    """The statistics :func:`build_dataset` stored beside the maps (source, counts, seconds...)."""
    with np.load(path, allow_pickle=False) as d:
        return {key[5:]: d[key].item() for key in d.files if key.startswith("stat_")}


def combined_stats(paths: list[str]) -> dict:
    """The statistics of several data sets trained on together: sources joined by '+',
    counts and seconds summed (the first set's other fields)."""
    parts = [dataset_stats(p) for p in paths]
    out = dict(parts[0])
    if len(parts) > 1:
        out["source"] = "+".join(dict.fromkeys(str(p.get("source", "?")) for p in parts))
        for key in ("n_maps", "n_shapes", "seconds"):
            if all(key in p for p in parts):
                out[key] = sum(p[key] for p in parts)
        out["n_vertices"] = "/".join(str(p.get("n_vertices", "?")) for p in parts)
    return out


def load_dataset(path: str) -> np.ndarray:
    """(N, k, k) float32 |C| maps from :func:`build_dataset`."""
    with np.load(path, allow_pickle=False) as d:
        return d["maps"]
