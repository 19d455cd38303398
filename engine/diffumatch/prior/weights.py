"""Saving and loading denoiser weights as safetensors (no pickled code is ever executed)."""
from __future__ import annotations

import hashlib
import json
import os


from .denoiser import DiTConfig
from .precond import build_model

WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")
#: the shipped priors by name (each file has a model card beside it): ``people-animals`` (the
#: default) from anny's people and a quarter as many maps of procedural four-legged animals
#: (prior/quadrupeds.py); ``people`` from the same people alone. On all pairs of FAUST_r, SCAPE_a
#: and TOSCA_r the first is the better of the two (docs/BENCHMARKS.md, "Procedural quadrupeds").
SHIPPED_PRIORS = {"people-animals": os.path.join(WEIGHTS_DIR, "prior_anny_quadrupeds.safetensors"),
                  "people": os.path.join(WEIGHTS_DIR, "prior_anny.safetensors")}
DEFAULT_PRIOR = "people-animals"
DEFAULT_WEIGHTS = SHIPPED_PRIORS[DEFAULT_PRIOR]


def prior_file(name_or_path: str | None) -> str:
    """The weights file of a shipped prior's name (:data:`SHIPPED_PRIORS`), or the path itself
    (None: the default)."""
    if not name_or_path:
        return DEFAULT_WEIGHTS
    return SHIPPED_PRIORS.get(name_or_path, name_or_path)


def save_weights(model, path: str, precond: str, extra: dict | None = None) -> str:
    """Write the denoiser's state dict + config as metadata; returns the file's SHA-256."""
    from safetensors.torch import save_file

    meta = {"config": json.dumps(model.net.config.to_dict()), "precond": precond}
    for k, v in (extra or {}).items():
        meta[k] = v if isinstance(v, str) else json.dumps(v)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    save_file(state, tmp, metadata=meta)
    os.replace(tmp, path)
    return sha256_of(path)


def sha256_of(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_prior(path: str | None = None, device: str = "cpu"):
    """The preconditioned denoiser ``D(x, sigma)`` from a safetensors file or a shipped prior's
    name (:func:`prior_file`; default: :data:`DEFAULT_PRIOR`).

    A ``.npz`` of training maps (from ``prior-data``) gives the diagnostic
    :class:`~diffumatch.prior.gaussian.GaussianMapPrior` fitted to them instead.
    Raises FileNotFoundError with a clear message when the file is missing.
    """
    from safetensors import safe_open

    path = prior_file(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"prior weights not found: {path} (train them with 'diffumatch train-prior')")
    if path.endswith(".npz"):
        from .data import load_dataset
        from .gaussian import GaussianMapPrior

        return GaussianMapPrior.from_maps(load_dataset(path)).to(device)
    with safe_open(path, framework="pt", device="cpu") as fh:
        meta = fh.metadata() or {}
        state = {k: fh.get_tensor(k) for k in fh.keys()}
    cfg = DiTConfig(**json.loads(meta["config"]))
    model = build_model(cfg, meta.get("precond", "edm"))
    model.load_state_dict(state)
    model.eval().requires_grad_(False)
    return model.to(device)
