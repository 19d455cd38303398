"""Timing profile: shape preparation (cold / cached), ZoomOut 30->150, a whole match, peak memory."""
from __future__ import annotations

import dataclasses
import os
import statistics
import tempfile
import time


from .. import fmaps
from ..mesh import load_mesh
from ..pipeline import MatchSettings, match
from ..spectral import prepare_shape
from .datasets import Dataset, make_pairs
from .report import append_row, command_line, git_revision, machine_description, peak_rss_mb, today, write_json

TIMING_TABLE = ("timings", "Timings per shape / pair",
                ["dataset", "what", "median s", "max s", "n", "peak RSS MB", "date", "git", "machine", "command"])
SAMPLED_ZOOMOUT = 1500  # target samples of the profiled sampled-ZoomOut variant (FAUST_r all pairs: 2.37 vs 2.35 exact)


def _fast_mode_timings(names, meshes, shapes, settings) -> dict:
    """Distillation and fast-mode timings (needs the prior's weights; empty dict without them)."""
    import torch

    from ..distill import distill_mask
    from ..prior.weights import load_prior

    try:
        prior = load_prior(settings.prior_path)
    except FileNotFoundError:
        return {}
    C = torch.rand(settings.k_init, settings.k_init, generator=torch.Generator().manual_seed(0))
    distill_mask(prior, C)  # warm-up
    dist = []
    for _ in range(20):
        t0 = time.perf_counter()
        distill_mask(prior, C, settings.mask_sigma, settings.mask_samples)
        dist.append(time.perf_counter() - t0)
    rows = {f"mask distillation (N={settings.mask_samples}, one 30x30 map)": dist}
    variants = {"": settings}
    if settings.zoomout_samples == 0:  # also time the sampled ZoomOut (fmaps.zoomout, samples=...)
        variants[f", ZoomOut on {SAMPLED_ZOOMOUT} target samples"] = dataclasses.replace(
            settings, zoomout_samples=SAMPLED_ZOOMOUT)
    for label, s in variants.items():
        cached_t, scratch_t = [], []
        for a, b in zip(names[:-1], names[1:]):
            t0 = time.perf_counter()
            match(shapes[a], shapes[b], "ini-zoomout-diffmask", s, prior=prior)
            cached_t.append(time.perf_counter() - t0)
            with tempfile.TemporaryDirectory() as cache:
                t0 = time.perf_counter()
                S = prepare_shape(*meshes[a], cache_dir=cache)
                T = prepare_shape(*meshes[b], cache_dir=cache)
                match(S, T, "ini-zoomout-diffmask", s, prior=prior)
                scratch_t.append(time.perf_counter() - t0)
        rows[f"fast mode match{label} (bases cached)"] = cached_t
        rows[f"fast mode match{label} (bases from scratch)"] = scratch_t
    return rows


def _full_mode_timings(names, shapes, settings, prior, n_pairs: int) -> dict:
    """Full-mode match time per pair and its per-step stage breakdown (seconds per step)."""
    totals, per_step = [], {}
    for a, b in list(zip(names[:-1], names[1:]))[:n_pairs]:
        t0 = time.perf_counter()
        corr = match(shapes[a], shapes[b], "diffumatch", settings, prior=prior)
        totals.append(time.perf_counter() - t0)
        n = corr.timings["optimise_steps"]
        for k, v in corr.timings.items():
            if k.startswith("optimise_") and k != "optimise_steps":
                per_step.setdefault(f"full mode, per step: {k[len('optimise_'):]}", []).append(v / n)
        per_step.setdefault("full mode: final ZoomOut + point map", []).append(corr.timings["zoomout"])
    it = settings.zero_shot.iterations
    return {f"full mode match, {it} steps (bases cached)": totals, **per_step}


def _alignment_timings(names, meshes, shapes, settings) -> dict:
    """The fast modes (resolvent and, with the prior's weights, the learned mask) on a randomly
    rotated target, with and without ``--align auto``.

    The ratio of the two is the cost of alignment (issue 7 asks for at most 2x).
    """
    from dataclasses import replace

    from ..prior.weights import load_prior
    from .run import random_rotation

    try:
        prior = load_prior(settings.prior_path)
        methods = ("ini-zoomout-resolvent", "ini-zoomout-diffmask")
    except FileNotFoundError:
        prior, methods = None, ("ini-zoomout-resolvent",)
    plain_settings, aligned = replace(settings, align="none"), replace(settings, align="auto")
    rows = {}
    for i, (a, b) in enumerate(zip(names[:-1], names[1:])):
        v, f = meshes[b]
        with tempfile.TemporaryDirectory() as cache:  # prepared before the clock starts
            T = prepare_shape(v @ random_rotation(0, i).T, f, cache_dir=cache)
        for method in methods:
            t0 = time.perf_counter()
            match(shapes[a], T, method, plain_settings, prior=prior)
            rows.setdefault(f"{method} match, rotated target, --align none", []).append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            corr = match(shapes[a], T, method, aligned, prior=prior)
            rows.setdefault(f"{method} match, rotated target, --align auto", []).append(time.perf_counter() - t0)
            if method == methods[0]:
                rows.setdefault("alignment alone (estimate_rotation), rotated target", []).append(
                    corr.timings["align"])
    return rows


def profile_timings(data_dir: str, n_shapes: int = 5, docs: str | None = "docs",
                    settings: MatchSettings | None = None, full_pairs: int = 0) -> dict:
    """Time the stages on the first ``n_shapes`` shapes of the dataset's protocol and record them.

    ``full_pairs`` > 0 also times the full mode (zero-shot optimisation) on that many pairs.
    """
    settings = settings or MatchSettings()
    git_rev = git_revision(os.path.dirname(os.path.abspath(__file__)))  # the code that runs
    ds = Dataset.from_folder(data_dir)
    _, pairs = make_pairs(ds)
    names = []
    for a, b in pairs:
        for n in (a, b):
            if n not in names:
                names.append(n)
    names = names[:max(n_shapes, 2)]
    meshes = {n: load_mesh(ds.shapes[n]) for n in names}
    cold, cached, shapes = [], [], {}
    with tempfile.TemporaryDirectory() as cache:
        for n in names:
            t0 = time.perf_counter()
            prepare_shape(*meshes[n], cache_dir=cache)  # cold: empty cache, computes and writes
            cold.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            shapes[n] = prepare_shape(*meshes[n], cache_dir=cache)
            cached.append(time.perf_counter() - t0)
    zo, total = [], []
    for a, b in zip(names[:-1], names[1:]):
        S, T = shapes[a], shapes[b]
        ops_s, ops_t = S.torch_ops(), T.torch_ops()
        C0 = match(S, T, "ini-zoomout-resolvent", settings).fmap_init
        import torch

        t0 = time.perf_counter()
        fmaps.zoomout(torch.as_tensor(C0), ops_s["evecs"], ops_t["evecs"], ops_t["mass"], settings.k_final,
                      settings.zoomout_step)
        zo.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        match(S, T, "ini-zoomout-resolvent", settings)
        total.append(time.perf_counter() - t0)
    rows = {
        f"prepare shape k=200, cold (n~{shapes[names[0]].n_verts})": cold,
        "prepare shape k=200, from cache": cached,
        f"ZoomOut {settings.k_init}->{settings.k_final} step {settings.zoomout_step}": zo,
        "ini-zoomout-resolvent match (bases cached)": total,
    }
    rows.update(_alignment_timings(names, meshes, shapes, settings))
    rows.update(_fast_mode_timings(names, meshes, shapes, settings))
    if full_pairs > 0:
        from ..prior.weights import load_prior

        rows.update(_full_mode_timings(names, shapes, settings, load_prior(settings.prior_path), full_pairs))
    result = {"dataset": ds.name, "machine": machine_description(), "date": today(),
              "git_rev": git_rev, "peak_rss_mb": peak_rss_mb(),
              "timings": {k: {"median": statistics.median(v), "max": max(v), "n": len(v)} for k, v in rows.items()}}
    command = command_line()
    for k, v in result["timings"].items():
        print(f"{k}: median {v['median']:.3f} s, max {v['max']:.3f} s (n={v['n']})")
    print(f"peak RSS {result['peak_rss_mb']:.0f} MB")
    if docs:
        md = os.path.join(docs, "BENCHMARKS.md")
        for k, v in result["timings"].items():
            append_row(md, TIMING_TABLE, [ds.name, k, f"{v['median']:.3f}", f"{v['max']:.3f}", v["n"],
                                          f"{result['peak_rss_mb']:.0f}", result["date"], result["git_rev"],
                                          result["machine"], f"`{command}`"])
        write_json(os.path.join(docs, "bench", f"{ds.name}__timings.json"), result | {"command": command})
    return result
