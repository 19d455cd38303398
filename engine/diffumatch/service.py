# SPDX-License-Identifier: GPL-3.0-or-later
"""The engine end of the Blender add-on protocol: ``python -m diffumatch.service JOB.json``.

The add-on exports both meshes to a private folder, writes a job file and starts this
module in the engine's own interpreter (torch need not live in Blender's Python). This
module reads the meshes, prepares the shapes, runs :func:`diffumatch.match`, computes the
requested outputs (transfers, ARAP) and writes a results ``.npz``. It knows nothing of
Blender; the exchange format is plain arrays.

Job file (JSON; paths relative to the job file's folder)::

    {"format": 1,
     "source": "source.npz", "target": "target.npz", "output": "result.npz",
     "mode": "fast",                      # a SERVICE_MODES key or any pipeline method name
     "seed": 0, "device": "cpu", "cache_dir": "",
     "iterations": 50,                    # full mode: zero-shot optimisation steps (optional)
     "align": "auto" | "refine" | "none", # rigid pre-alignment of the source (optional, default none;
                                          # pipeline.ALIGN_MODES)
     "align_full": "probes" | "fast" | "pooled",  # full mode with align "auto": trial runs of the
                                          # optimiser, the fast mode's alignment then one run, or both with
                                          # their rotations raced (optional, default fast;
                                          # pipeline.FULL_ALIGNMENTS)
     "mirror_check": true,                # replace a mirrored map (optional, default true)
     "prior": "people-animals",           # a shipped prior's name (optional, default
                                          # prior.weights.DEFAULT_PRIOR; SHIPPED_PRIORS)
     "zoomout_samples": 1500,             # ZoomOut's intermediate maps on this many target samples
                                          # (optional, default ZOOMOUT_SAMPLES; 0: exact)
     "transfer": {"uv": true, "color": "POINT" | "CORNER" | null, "vertex_groups": ["Arm", ...]},
     "arap": {"enabled": true, "iterations": 20}}

Mesh files (``.npz``, loaded without pickles), Blender's loop layout:
    verts (n, 3) float, world space; loop_start (p,), loop_total (p,) polygon corner ranges;
    corner_verts (L,) vertex of each corner; tris (t, 3) and tri_loops (t, 3): the mesh's own
    triangulation (vertex and corner indices); the source may carry uv (L, 2), color (n or L, 4)
    and vg_weights (n, g) (columns in the order of ``transfer.vertex_groups``).

Results file: p2p (n_T,) target vertex -> source vertex; uv (L_T, 2); color (n_T or L_T, 4);
vg_weights (n_T, g); arap_verts (n_T, 3) world space; method (str).

Stdout carries one JSON object per line: ``{"stage": str, "fraction": float}`` while it
runs, then ``{"stage": "done", "fraction": 1.0, "result": path, ...}``. On failure it prints
``{"error": message, "kind": kind}`` and exits with :data:`EXIT_CODES` [kind].
SIGTERM / SIGINT stop it promptly (exit code of ``cancelled``); it also stops when its
parent process goes away.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
import traceback

FORMAT = 1

EXIT_CODES = {"internal": 1, "bad_input": 2, "missing_dependency": 3, "cancelled": 4, "orphaned": 5}

#: Add-on mode -> candidate pipeline methods, first available wins. New pipelines plug
#: in by adding their name to pipeline.METHODS / MODE_ALIASES (then a mode of that name
#: works directly) or by listing it here. The add-on's Fast is the resolvent-mask
#: pipeline, which knows nothing of any shape class; its Learned Mask mode is the engine's
#: ``fast``, the mask distilled from the job's ``prior`` (default ``people-animals``: on all
#: pairs FAUST_r 2.32, SCAPE_a 6.15 and TOSCA_r 3.68 against 3.17, 8.06 and 4.75 for the
#: resolvent mask, sources pre-aligned; docs/BENCHMARKS.md, "Procedural quadrupeds").
SERVICE_MODES = {
    "fast": ("ini-zoomout-resolvent",),
    "learned": ("ini-zoomout-diffmask",),
    "full": ("full",),
}

REQUIRED_MODULES = ("numpy", "scipy", "torch", "robust_laplacian")


class ServiceError(Exception):
    """A failure with a message meant for the user; ``kind`` selects the exit code."""

    def __init__(self, message: str, kind: str = "internal"):
        super().__init__(message)
        self.kind = kind


class _Stop(BaseException):
    """Raised from the signal handler (a BaseException so generic handlers don't eat it)."""


# ------------------------------------------------------------------ messages


_out_lock = threading.Lock()


def emit(obj: dict) -> None:
    """Write one JSON line to stdout and flush (the add-on reads line by line)."""
    line = json.dumps(obj, allow_nan=False)
    with _out_lock:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


class Progress:
    """Maps stage-local fractions into one overall fraction and emits them."""

    def __init__(self):
        self.last = -1.0
        self.t0 = time.perf_counter()

    def __call__(self, stage: str, fraction: float, lo: float = 0.0, hi: float = 1.0) -> None:
        f = lo + (hi - lo) * min(max(float(fraction), 0.0), 1.0)
        f = max(f, self.last)  # never goes backwards
        self.last = f
        emit({"stage": stage, "fraction": round(f, 4)})


# ------------------------------------------------------------------ signals


_cancel = threading.Event()


def _on_signal(signum, frame):
    _cancel.set()
    raise _Stop(f"signal {signum}")


def _install_signal_handlers() -> None:
    for name in ("SIGTERM", "SIGINT", "SIGBREAK", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            try:
                signal.signal(sig, _on_signal)
            except (ValueError, OSError):  # not the main thread / not supported here
                pass


def _watch_parent(interval: float = 1.0) -> None:
    """Exit when the parent (Blender) disappears, so no orphan keeps computing."""
    parent = os.getppid()
    if parent <= 1:
        return

    def loop():
        while True:
            time.sleep(interval)
            if os.getppid() != parent:
                os._exit(EXIT_CODES["orphaned"])

    threading.Thread(target=loop, name="diffumatch-parent-watch", daemon=True).start()


# ------------------------------------------------------------------ inputs


def check_dependencies() -> None:
    import importlib

    missing = []
    for mod in REQUIRED_MODULES:
        try:
            importlib.import_module(mod)
        except Exception as exc:  # ImportError, or a broken binary wheel
            missing.append(f"{mod} ({exc.__class__.__name__}: {exc})")
    if missing:
        raise ServiceError(
            f"the engine Python ({sys.executable}) lacks: " + "; ".join(missing)
            + ". Install the engine's requirements into it, or use the add-on preferences' "
              "'Create Engine Environment'", "missing_dependency")


def load_job(path: str) -> dict:
    try:
        with open(path, "r", encoding="utf-8") as fh:
            job = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ServiceError(f"cannot read job file {path}: {exc}", "bad_input") from exc
    if job.get("format") != FORMAT:
        raise ServiceError(f"job format {job.get('format')!r} is not supported (this engine speaks {FORMAT}); "
                           "the add-on and its bundled engine are out of step", "bad_input")
    base = os.path.dirname(os.path.abspath(path))
    for key in ("source", "target", "output"):
        if not isinstance(job.get(key), str):
            raise ServiceError(f"job file lacks '{key}'", "bad_input")
        job[key] = os.path.join(base, job[key])
    job.setdefault("mode", "fast")
    job.setdefault("transfer", {})
    job.setdefault("arap", {})
    return job


def load_mesh_npz(path: str, label: str) -> dict:
    """The arrays of an exported mesh, checked for shape and finiteness."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as d:
            m = {k: d[k] for k in d.files}
    except Exception as exc:
        raise ServiceError(f"cannot read the {label} mesh {path}: {exc}", "bad_input") from exc
    for key in ("verts", "loop_start", "loop_total", "corner_verts"):
        if key not in m:
            raise ServiceError(f"the {label} mesh file lacks '{key}'", "bad_input")
    v = m["verts"]
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ServiceError(f"the {label} mesh has no vertices", "bad_input")
    if not np.isfinite(v).all():
        raise ServiceError(f"the {label} mesh has NaN or infinite coordinates", "bad_input")
    if m["loop_total"].size == 0:
        raise ServiceError(f"the {label} mesh has no faces", "bad_input")
    return m


def triangles(m: dict):
    """(t, 3) vertex triangles: the exporter's own triangulation, else a fan of each polygon."""
    import numpy as np

    from .mesh import triangulate

    if "tris" in m and m["tris"].size:
        return m["tris"].astype(np.int64)
    starts, totals, cv = m["loop_start"], m["loop_total"], m["corner_verts"].astype(np.int64)
    polys = [cv[s:s + n] for s, n in zip(starts.tolist(), totals.tolist())]
    return triangulate(polys)


def resolve_method(mode: str) -> str:
    """The pipeline method for an add-on mode (see :data:`SERVICE_MODES`)."""
    from .pipeline import METHODS, MODE_ALIASES

    available = set(METHODS) | set(MODE_ALIASES)
    for cand in SERVICE_MODES.get(mode, (mode,)):
        if cand in available:
            return cand
    raise ServiceError(f"mode '{mode}' is not available in this engine version "
                       f"(it offers: {', '.join(sorted(set(SERVICE_MODES) | available))})", "bad_input")


# ------------------------------------------------------------------ the job


# The add-on's meshes reach the engine as proxies of up to 10k vertices, where exact ZoomOut
# is the slowest stage: on 12.5k-vertex SCAPE_fullres pairs 1500 samples cut it to a sixth of
# its time at the same error (docs/BENCHMARKS.md, "Sampled ZoomOut at 12.5k vertices").
ZOOMOUT_SAMPLES = 1500

STAGE_NAMES = {"proxies": "Preparing shapes", "match": "Matching", "lift": "Refining the map",
               "descriptors": "Matching: descriptors", "zoomout": "Matching: ZoomOut"}


def run_job(job: dict, progress: Progress) -> dict:
    """Do the work; returns the summary that goes into the final JSON line."""
    import numpy as np

    from .mesh import MeshError
    from .outputs.proxy import DEFAULT_BUDGET, match_large
    from .pipeline import ALIGN_MODES, FULL_ALIGNMENTS, Cancelled, MatchSettings
    from .prior.weights import DEFAULT_PRIOR, SHIPPED_PRIORS
    from .spectral import atomic_save_npz

    method = resolve_method(str(job["mode"]))
    progress("Reading meshes", 0.0)
    src_m = load_mesh_npz(job["source"], "source")
    tgt_m = load_mesh_npz(job["target"], "target")
    settings = MatchSettings(seed=int(job.get("seed", 0)), device=str(job.get("device") or "cpu"))
    if job.get("iterations"):
        settings.zero_shot.iterations = int(job["iterations"])
    settings.align = str(job.get("align") or "none")
    settings.align_full = str(job.get("align_full") or settings.align_full)
    settings.mirror_check = bool(job.get("mirror_check", True))
    settings.zoomout_samples = int(job.get("zoomout_samples", ZOOMOUT_SAMPLES))
    settings.prior_path = str(job.get("prior") or DEFAULT_PRIOR)
    if settings.prior_path not in SHIPPED_PRIORS:
        raise ServiceError(f"prior must be one of {', '.join(SHIPPED_PRIORS)}, not '{settings.prior_path}'", "bad_input")
    if settings.zoomout_samples < 0:
        raise ServiceError("zoomout_samples must be 0 (exact) or a sample count", "bad_input")
    if settings.align not in ALIGN_MODES:
        raise ServiceError(f"align must be one of {', '.join(ALIGN_MODES)}, not '{settings.align}'", "bad_input")
    if settings.align_full not in FULL_ALIGNMENTS:
        raise ServiceError(f"align_full must be one of {', '.join(FULL_ALIGNMENTS)}, not '{settings.align_full}'",
                           "bad_input")

    def match_progress(stage, frac):
        if stage != "done":
            progress(STAGE_NAMES.get(stage, f"Matching: {stage}"), frac, 0.02, 0.85)

    try:
        lm = match_large(src_m["verts"], triangles(src_m), tgt_m["verts"], triangles(tgt_m), method,
                         budget=int(job.get("budget") or DEFAULT_BUDGET), settings=settings,
                         progress=match_progress, should_cancel=_cancel.is_set, cache_dir=job.get("cache_dir") or None)
    except Cancelled as exc:
        raise _Stop(str(exc)) from exc
    except MeshError as exc:  # name the mesh: both go through one call
        raise ServiceError(f"{_which_mesh(src_m, tgt_m)}{exc}", "bad_input") from exc
    except FileNotFoundError as exc:  # e.g. a mode's model weights are not installed
        raise ServiceError(f"mode '{job['mode']}' ({method}) cannot run: {exc}", "missing_dependency") from exc
    _check()
    results = {"p2p": lm.p2p.astype(np.int64), "method": np.array(lm.method)}
    results.update(compute_outputs(job, lm, src_m, tgt_m, progress))
    progress("Writing results", 0.99)
    atomic_save_npz(job["output"], **results)
    from .align import MIRROR_THRESHOLD, rotation_angle_deg

    corr = lm.proxy_corr
    return {"method": lm.method, "source_vertices": int(lm.source_mesh.n_verts),
            "target_vertices": int(lm.target_mesh.n_verts), "proxied": [bool(x) for x in lm.proxied],
            # what alignment and the mirror check did, for the user's report
            "rotation_deg": round(rotation_angle_deg(corr.rotation, np.eye(3)), 1),
            "orientation": round(float(corr.orientation), 3) if np.isfinite(corr.orientation) else None,
            "mirror_fixed": bool(corr.mirror_fixed),
            # a runner-up orientation raced the first and won (align.race_runners_up; full and fast modes),
            # and the kept map gave way to its turned partner (fast modes; align.turned_partner); with the
            # alignment on coarse copies (MatchSettings.align_proxy) its record says so
            "align_race_changed": bool(corr.align_proxy["race_changed"] if corr.align_proxy
                                       else corr.align_race_winner != 0 or corr.align_full_race_winner != 0),
            "align_turned": bool(corr.align_proxy["turned"] if corr.align_proxy
                                 else corr.align_turn.get("turned", False)),
            "mirrored": bool(np.isfinite(corr.orientation) and corr.orientation < MIRROR_THRESHOLD),
            "timings": {k: round(float(v), 3) for k, v in lm.timings.items()},
            "outputs": sorted(k for k in results if k != "method")}


def _which_mesh(src_m, tgt_m) -> str:
    from .mesh import MeshError, clean_mesh

    for label, m in (("source", src_m), ("target", tgt_m)):
        try:
            clean_mesh(m["verts"], triangles(m))
        except MeshError:
            return f"the {label} mesh: "
    return ""


def input_meshes(lm, src_m, tgt_m):
    """:class:`~diffumatch.outputs.transfer.InputMesh` of both sides, on the exported indexing.

    The engine matched the exporter's triangles (``tris``), so the source's corner data is
    read through a layout of those triangles (its loops: ``tri_loops``); the target keeps
    its real polygons, so per-corner results come back in its own loop order.
    """
    import numpy as np

    from .outputs.transfer import InputMesh

    if "tris" in src_m and src_m["tris"].size:
        t = src_m["tris"].shape[0]
        src_in = InputMesh.from_arrays(lm.source_mesh, src_m["verts"], loop_vert=src_m["tris"].reshape(-1),
                                       loop_start=np.arange(t) * 3, loop_total=np.full(t, 3))
        src_loops = src_m["tri_loops"].reshape(-1).astype(np.int64)
    else:
        src_in = InputMesh.from_arrays(lm.source_mesh, src_m["verts"], loop_vert=src_m["corner_verts"],
                                       loop_start=src_m["loop_start"], loop_total=src_m["loop_total"])
        src_loops = None
    tgt_in = InputMesh.from_arrays(lm.target_mesh, tgt_m["verts"], loop_vert=tgt_m["corner_verts"],
                                   loop_start=tgt_m["loop_start"], loop_total=tgt_m["loop_total"])
    return src_in, tgt_in, src_loops


def compute_outputs(job, lm, src_m, tgt_m, progress) -> dict:
    """Transfers and ARAP through :mod:`diffumatch.outputs`, as arrays on the exported meshes."""
    import numpy as np

    from .outputs import arap as o_arap
    from .outputs import transfer as o_tr

    transfer, arap = job["transfer"], job["arap"]
    if not (transfer.get("uv") or transfer.get("color") or transfer.get("vertex_groups") or arap.get("enabled")):
        return {}
    progress("Transferring", 0.0, 0.85, 0.9)
    src_in, tgt_in, src_loops = input_meshes(lm, src_m, tgt_m)

    def loop_values(arr):  # source per-loop values in the layout of src_in
        return arr if src_loops is None else arr[src_loops]

    def need(key, what):
        if key not in src_m:
            raise ServiceError(f"{what} transfer asked for, but the exported source has no '{key}'", "bad_input")
        return src_m[key]

    out = {}
    if transfer.get("uv"):
        uv = need("uv", "UV")
        out["uv"] = o_tr.transfer_uvs_input(lm.precise, src_in, tgt_in, loop_values(uv), seam_aware=True)
    if transfer.get("color"):
        col = need("color", "colour")
        if transfer["color"] == "CORNER":
            out["color"] = o_tr.transfer_corner_values_input(lm.precise, src_in, tgt_in, loop_values(col))
        else:
            out["color"] = o_tr.transfer_vertex_values_input(lm.precise, src_in, tgt_in, col)
    if transfer.get("vertex_groups"):
        out["vg_weights"] = o_tr.transfer_vertex_groups_input(lm.precise, src_in, tgt_in,
                                                              need("vg_weights", "vertex-group"))
    _check()
    if arap.get("enabled"):
        progress("Reconstructing (ARAP)", 0.0, 0.9, 0.99)
        guide = o_tr.transfer_vertex_values_input(lm.precise, src_in, tgt_in, src_m["verts"])
        out["arap_verts"] = o_arap.arap_reconstruct(tgt_m["verts"], triangles(tgt_m), guide,
                                                    iterations=int(arap.get("iterations", 20)))
    for k in ("uv", "color", "vg_weights"):
        if k in out:
            out[k] = np.asarray(out[k], dtype=np.float32)
    return out


def _check() -> None:
    if _cancel.is_set():
        raise _Stop("cancelled")


# ------------------------------------------------------------------ entry point


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    _install_signal_handlers()
    _watch_parent()
    if len(argv) != 1 or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else EXIT_CODES["bad_input"]
    progress = Progress()
    try:
        progress("Starting engine", 0.0)
        check_dependencies()
        job = load_job(argv[0])
        summary = run_job(job, progress)
        emit({"stage": "done", "fraction": 1.0, "result": job["output"], **summary,
              "seconds": round(time.perf_counter() - progress.t0, 3)})
        return 0
    except _Stop as exc:
        emit({"stage": "cancelled", "error": f"cancelled ({exc})", "kind": "cancelled"})
        return EXIT_CODES["cancelled"]
    except KeyboardInterrupt:
        emit({"stage": "cancelled", "error": "cancelled (interrupt)", "kind": "cancelled"})
        return EXIT_CODES["cancelled"]
    except ServiceError as exc:
        emit({"error": str(exc), "kind": exc.kind})
        return EXIT_CODES.get(exc.kind, 1)
    except Exception as exc:  # a bug or an unexpected failure: say what and where
        from .mesh import MeshError

        kind = "bad_input" if isinstance(exc, MeshError) else "internal"
        emit({"error": f"{exc.__class__.__name__}: {exc}", "kind": kind,
              "traceback": traceback.format_exc(limit=8)})
        return EXIT_CODES[kind]


if __name__ == "__main__":
    sys.exit(main())
