import os

import numpy as np
import pytest

DATA = os.environ.get("DIFFUMATCH_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    """Every test writes its caches to a fresh folder, never to ~/.cache."""
    monkeypatch.setenv("DIFFUMATCH_CACHE", str(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="session")
def creature():
    """(verts, faces) of the generated asymmetric demo creature (2562 vertices)."""
    from diffumatch.demo import creature_radius, icosphere

    d, f = icosphere(4)
    return d * creature_radius(d)[:, None], f


@pytest.fixture(scope="session")
def small_creature():
    """(verts, faces) of a coarser creature (642 vertices) for quick tests."""
    from diffumatch.demo import creature_radius, icosphere

    d, f = icosphere(3)
    return d * creature_radius(d)[:, None], f


def data_dir(name):
    path = os.path.join(DATA, name)
    if not os.path.isdir(path):
        pytest.skip(f"benchmark data {name} not found at {path} (set DIFFUMATCH_DATA)")
    return path


def permuted(verts, faces, seed=0):
    """A vertex-permuted copy: returns (verts_p, faces_p, perm) with verts_p[i] = verts[perm[i]]."""
    perm = np.random.default_rng(seed).permutation(len(verts))
    inv = np.argsort(perm)
    return verts[perm], inv[faces], perm
