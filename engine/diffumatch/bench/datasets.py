"""Datasets in the ``<SET>/shapes/*.off|*.ply`` + ``<SET>/correspondences/<name>.vts`` layout, and pair protocols."""
from __future__ import annotations

import itertools
import os
import re
from dataclasses import dataclass, field

import numpy as np

SHAPE_EXTS = (".off", ".ply", ".obj")
REGISTERED_LANDMARKS = 1000  # landmarks of a registered set (same connectivity, no .vts files)

# data README: FAUST test = 080-099; TOSCA = ordered pairs within cat and dog
DEFAULT_PROTOCOLS = {
    "FAUST_r": ("unordered", lambda n: re.fullmatch(r"0[89]\d", n) is not None),
    "SCAPE_a": ("unordered", None),
    "TOSCA_r": ("within-class", lambda n: _class_of(n) in ("cat", "dog")),
}


def _class_of(name: str) -> str:
    """The letters before the digits: 'cat10' -> 'cat'."""
    m = re.match(r"^(.*?)(\d+)$", name)
    return m.group(1) if m else name


@dataclass(frozen=True)
class Dataset:
    """A folder of shapes with optional ground truth.

    Attributes:
        root: the data folder; name: its base name (e.g. 'FAUST_r').
        shapes: shape name -> mesh file path (sorted by name).
        registered_landmarks: for a set without ``correspondences/`` whose shapes all have
            the same vertex count (the data README's SCAPE_fullres and FAUST_registrations:
            vertex i <-> vertex i), (L,) the landmark vertices every shape shares:
            ``REGISTERED_LANDMARKS`` farthest-point samples of the first shape; else None.
    """

    root: str
    name: str
    shapes: dict
    registered_landmarks: np.ndarray | None = field(default=None, compare=False)

    @classmethod
    def from_folder(cls, root: str) -> "Dataset":
        root = os.path.abspath(root)
        folder = os.path.join(root, "shapes")
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"{root} has no shapes/ folder (expected <SET>/shapes/*.off|*.ply)")
        shapes = {}
        for f in sorted(os.listdir(folder)):
            stem, ext = os.path.splitext(f)
            if ext.lower() in SHAPE_EXTS:
                shapes[stem] = os.path.join(folder, f)
        if not shapes:
            raise FileNotFoundError(f"no .off/.ply/.obj files in {folder}")
        landmarks = None
        if not os.path.isdir(os.path.join(root, "correspondences")):
            from ..mesh import farthest_point_samples, load_mesh

            verts = [load_mesh(p)[0] for p in shapes.values()]
            if len({len(v) for v in verts}) == 1:
                landmarks = np.sort(farthest_point_samples(verts[0], min(REGISTERED_LANDMARKS, len(verts[0]))))
        return cls(root, os.path.basename(root.rstrip("/")), shapes, landmarks)

    def vts(self, name: str) -> np.ndarray:
        """(L,) 0-based landmark vertex indices of shape ``name``."""
        if self.registered_landmarks is not None:
            return self.registered_landmarks
        path = os.path.join(self.root, "correspondences", name + ".vts")
        if not os.path.exists(path):
            raise FileNotFoundError(f"no ground truth for {name}: {path}")
        return np.loadtxt(path, dtype=np.int64).reshape(-1) - 1

    def has_ground_truth(self, name: str) -> bool:
        if self.registered_landmarks is not None:
            return True
        return os.path.exists(os.path.join(self.root, "correspondences", name + ".vts"))


def make_pairs(ds: Dataset, protocol: str | None = None) -> tuple[str, list[tuple[str, str]]]:
    """Pairs (source, target) for a protocol.

    Args:
        protocol: 'unordered' (all i<j), 'within-class' (ordered pairs of the same class,
            i != j), a path to a text file of 'source target' lines, or None for the
            dataset's default (data README: FAUST 080-099 unordered, SCAPE unordered,
            TOSCA cat+dog within-class; others unordered).
    Returns:
        (protocol name, pairs).
    """
    names = list(ds.shapes)
    if protocol is None:
        protocol, keep = DEFAULT_PROTOCOLS.get(ds.name, ("unordered", None))
        if keep is not None:
            names = [n for n in names if keep(n)]
    if protocol == "unordered":
        pairs = list(itertools.combinations(names, 2))
    elif protocol == "within-class":
        pairs = [(a, b) for a, b in itertools.permutations(names, 2) if _class_of(a) == _class_of(b)]
    elif os.path.isfile(protocol):
        pairs = []
        with open(protocol) as fh:
            for ln in fh:
                parts = ln.split()
                if len(parts) >= 2 and not ln.lstrip().startswith("#"):
                    for p in parts[:2]:
                        if p not in ds.shapes:
                            raise KeyError(f"pair file names unknown shape '{p}'")
                    pairs.append((parts[0], parts[1]))
        protocol = os.path.basename(protocol)
    else:
        raise ValueError(f"unknown protocol '{protocol}': use unordered, within-class or a pair file")
    return protocol, pairs
