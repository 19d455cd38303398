"""The engine end of the add-on protocol (diffumatch.service) and the add-on's runner, without Blender."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
ENGINE = os.path.join(ROOT, "engine")
sys.path.insert(0, os.path.join(ROOT, "diffumatch_addon"))
import runner  # noqa: E402  (the add-on's bpy-free module)


def loop_arrays(verts, faces, quads=False):
    """Blender-style arrays of a triangle mesh; quads=True merges triangle pairs into quads."""
    faces = np.asarray(faces)
    if quads:  # pair triangles 2k, 2k+1 when they share an edge: (a b c) + (a c d) -> (a b c d)
        polys = []
        i = 0
        while i < len(faces):
            f = faces[i]
            if i + 1 < len(faces) and f[0] == faces[i + 1][0] and f[2] == faces[i + 1][1]:
                polys.append([f[0], f[1], f[2], faces[i + 1][2]])
                i += 2
            else:
                polys.append(list(f))
                i += 1
    else:
        polys = [list(f) for f in faces]
    total = np.array([len(p) for p in polys], np.int32)
    start = np.r_[0, np.cumsum(total)[:-1]].astype(np.int32)
    corner = np.concatenate(polys).astype(np.int32)
    tri_loops = []
    for s, n in zip(start, total):  # fan triangles of each polygon, as Blender's loop_triangles would be
        for k in range(1, n - 1):
            tri_loops.append([s, s + k, s + k + 1])
    tri_loops = np.array(tri_loops, np.int32)
    return dict(verts=np.asarray(verts, np.float64), loop_start=start, loop_total=total, corner_verts=corner,
                tris=corner[tri_loops], tri_loops=tri_loops)


def write_job(tmp, mode="spatial-nearest", **over):
    from diffumatch.demo import bend, creature_radius, icosphere, uv_sphere

    d, f = icosphere(2)
    vs = d * creature_radius(d)[:, None]
    dt, ft = uv_sphere(14, 24)
    vt = bend(dt * creature_radius(dt)[:, None]) + [3.0, 0.0, 0.0]
    src = loop_arrays(vs, f)
    src["uv"] = (vs[src["corner_verts"]][:, :2]).astype(np.float32)
    src["color"] = np.c_[vs, np.ones(len(vs))].astype(np.float32)
    src["vg_weights"] = (vs[:, :1] > 0).astype(np.float32)
    tgt = loop_arrays(vt, ft, quads=True)
    np.savez(os.path.join(tmp, "source.npz"), **src)
    np.savez(os.path.join(tmp, "target.npz"), **tgt)
    job = {"format": 1, "source": "source.npz", "target": "target.npz", "output": "result.npz", "mode": mode,
           "cache_dir": os.path.join(tmp, "cache"),
           "transfer": {"uv": True, "color": "POINT", "vertex_groups": ["X"]}, "arap": {"enabled": True,
                                                                                      "iterations": 3}}
    job.update(over)
    path = os.path.join(tmp, "job.json")
    with open(path, "w") as fh:
        json.dump(job, fh)
    return path, src, tgt


def run_service(job_path, timeout=120):
    env = runner.engine_env(ENGINE, {"OMP_NUM_THREADS": "1"})
    r = subprocess.run([sys.executable, "-u", "-m", "diffumatch.service", job_path], capture_output=True, text=True,
                       timeout=timeout, env=env)
    lines = [json.loads(ln) for ln in r.stdout.splitlines() if ln.strip()]
    return r, lines


def test_service_writes_results_and_progress(tmp_path):
    job, src, tgt = write_job(str(tmp_path))
    r, lines = run_service(job)
    assert r.returncode == 0, r.stdout + r.stderr
    fractions = [ln["fraction"] for ln in lines if "fraction" in ln]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert lines[-1]["stage"] == "done" and lines[-1]["method"] == "spatial-nearest"
    assert lines[-1]["rotation_deg"] == 0.0 and lines[-1]["mirror_fixed"] is False and "mirrored" in lines[-1]
    assert lines[-1]["align_turned"] is False  # no alignment, no turn check
    res = np.load(tmp_path / "result.npz", allow_pickle=False)
    n_t, n_l = len(tgt["verts"]), len(tgt["corner_verts"])
    assert res["p2p"].shape == (n_t,) and res["p2p"].max() < len(src["verts"])
    assert res["uv"].shape == (n_l, 2) and res["color"].shape == (n_t, 4)
    assert res["vg_weights"].shape == (n_t, 1) and res["arap_verts"].shape == (n_t, 3)
    assert np.isfinite(res["arap_verts"]).all()
    # the transferred colour is the source position (rgb = xyz): it must land near the pulled-back points
    assert np.abs(res["color"][:, :3] - src["verts"][res["p2p"]]).max() < 0.5


def test_service_reports_bad_input_and_unknown_mode(tmp_path):
    job, src, _ = write_job(str(tmp_path), mode="no-such-mode")
    r, lines = run_service(job)
    assert r.returncode == 2 and "not available" in lines[-1]["error"]
    src["verts"][0] = np.nan
    np.savez(tmp_path / "source.npz", **src)
    job, _, _ = write_job(str(tmp_path))
    np.savez(tmp_path / "source.npz", **src)
    r, lines = run_service(job)
    assert r.returncode == 2 and "NaN" in lines[-1]["error"] and lines[-1]["kind"] == "bad_input"
    assert not (tmp_path / "result.npz").exists()


def test_addon_modes_resolve_to_pipeline_methods():
    from diffumatch.service import resolve_method

    # Fast is the resolvent pipeline (no shape class assumed), Learned Mask the engine's fast
    # mode (the mask from the prior of people), Full is DiffuMatch
    assert resolve_method("fast") == "ini-zoomout-resolvent"
    assert resolve_method("learned") == "ini-zoomout-diffmask"
    assert resolve_method("full") == "full"
    assert resolve_method("ini-zoomout-diffmask") == "ini-zoomout-diffmask"


def test_service_rejects_a_negative_zoomout_sample_count(tmp_path):
    job, _, _ = write_job(str(tmp_path), zoomout_samples=-5)
    r, lines = run_service(job)
    assert r.returncode == 2 and "zoomout_samples" in lines[-1]["error"] and lines[-1]["kind"] == "bad_input"


def test_service_rejects_other_job_formats(tmp_path):
    job, _, _ = write_job(str(tmp_path), format=99)
    r, lines = run_service(job)
    assert r.returncode == 2 and "format" in lines[-1]["error"]


def test_runner_cancel_stops_engine_promptly(tmp_path):
    job, _, _ = write_job(str(tmp_path), mode="ini-zoomout-resolvent")
    eng = runner.EngineProcess(sys.executable, job, ENGINE, env={"OMP_NUM_THREADS": "1"}).start()
    deadline = time.time() + 60
    while eng.fraction <= 0 and time.time() < deadline:  # wait until it works on the job
        eng.poll()
        time.sleep(0.02)
    assert eng.fraction > 0, eng.stderr_tail
    t0 = time.perf_counter()
    eng.cancel()
    assert time.perf_counter() - t0 < 3.0
    assert eng.returncode is not None and not eng.running
    assert eng.error_message().startswith("cancelled")
    assert not (tmp_path / "result.npz").exists()


def test_sigterm_exit_code(tmp_path):
    job, _, _ = write_job(str(tmp_path), mode="ini-zoomout-resolvent")
    env = runner.engine_env(ENGINE, {"OMP_NUM_THREADS": "1"})
    p = subprocess.Popen([sys.executable, "-u", "-m", "diffumatch.service", job], stdout=subprocess.PIPE, text=True,
                         env=env)
    first = json.loads(p.stdout.readline())  # the engine is up
    assert first["stage"]
    p.send_signal(signal.SIGTERM)
    out = p.communicate(timeout=10)[0]
    assert p.returncode == 4, out
    assert json.loads(out.strip().splitlines()[-1])["kind"] == "cancelled"


def test_runner_reports_missing_interpreter_and_finds_candidates(tmp_path):
    with pytest.raises(runner.EngineError, match="does not exist"):
        runner.find_engine_python(str(tmp_path / "nope"))
    with pytest.raises(runner.EngineError, match="cannot start"):
        runner.EngineProcess(str(tmp_path), str(tmp_path / "job.json"), ENGINE).start()  # a folder: not runnable
    script = tmp_path / "diffumatch"
    script.write_text(f"#!{sys.executable}\nprint()\n")
    assert runner._script_interpreter(str(script)) == sys.executable
    assert runner.venv_python(str(tmp_path)).startswith(str(tmp_path))


def test_probe_and_requirements():
    ok, report = runner.probe(sys.executable, ENGINE)
    assert ok, report
    assert "torch" in report
    reqs = runner.pip_requirements(ENGINE)
    assert any(r.startswith("torch") for r in reqs) and not any(r.startswith("matplotlib") for r in reqs)


def test_service_full_mode_takes_the_job_iterations(tmp_path):
    pytest.importorskip("safetensors")
    job, src, tgt = write_job(str(tmp_path), mode="full", iterations=2, arap={"enabled": False})
    r, lines = run_service(job, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    stages = [ln["stage"] for ln in lines if "stage" in ln]
    assert "Matching: optimising, step 2/2" in stages and not any("step 3/" in s for s in stages)
    assert lines[-1]["method"] == "diffumatch"
    assert np.load(tmp_path / "result.npz", allow_pickle=False)["p2p"].shape == (len(tgt["verts"]),)


def _aligned_full_mode_stages(tmp_path, align_full: str) -> list:
    """A two-step full-mode job with ``align`` "auto" and ``align_full``: its progress stages,
    after checking that it succeeded and wrote one source vertex per target vertex."""
    pytest.importorskip("safetensors")
    job, _, tgt = write_job(str(tmp_path), mode="full", iterations=2, align="auto", align_full=align_full,
                            arap={"enabled": False})
    r, lines = run_service(job, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert np.load(tmp_path / "result.npz", allow_pickle=False)["p2p"].shape == (len(tgt["verts"]),)
    return [ln["stage"] for ln in lines if "stage" in ln]


def test_service_full_mode_aligns_by_probe_runs_when_asked(tmp_path):
    stages = _aligned_full_mode_stages(tmp_path, "probes")
    assert any(s.startswith("Matching: aligning, candidate") for s in stages)
    assert not any(s.startswith("Matching: aligning by the fast mode") for s in stages)
    job, _, _ = write_job(str(tmp_path), mode="full", align="sideways")
    r, lines = run_service(job)
    assert r.returncode == 2 and "align" in lines[-1]["error"] and lines[-1]["kind"] == "bad_input"


def test_service_full_mode_aligns_by_the_fast_mode_by_default(tmp_path):
    stages = _aligned_full_mode_stages(tmp_path, "")  # "": the job leaves it to the engine's default
    assert any(s.startswith("Matching: aligning by the fast mode") for s in stages)
    assert not any(s.startswith("Matching: aligning, candidate") for s in stages)  # no trial runs
    job, _, _ = write_job(str(tmp_path), mode="full", align="auto", align_full="quick")
    r, lines = run_service(job)
    assert r.returncode == 2 and "align_full" in lines[-1]["error"] and lines[-1]["kind"] == "bad_input"


def test_service_full_mode_pools_both_alignments_when_asked(tmp_path):
    stages = _aligned_full_mode_stages(tmp_path, "pooled")
    trials = [k for k, s in enumerate(stages) if s.startswith("Matching: aligning, candidate")]
    by_fast = [k for k, s in enumerate(stages) if s.startswith("Matching: aligning by the fast mode")]
    assert trials and by_fast and max(trials) < min(by_fast)  # the trial runs, then the fast mode's alignment


def test_service_runs_a_named_prior_and_refuses_an_unknown_one(tmp_path):
    pytest.importorskip("safetensors")
    job, _, tgt = write_job(str(tmp_path), mode="learned", prior="people", arap={"enabled": False})
    r, lines = run_service(job, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert np.load(tmp_path / "result.npz", allow_pickle=False)["p2p"].shape == (len(tgt["verts"]),)
    job, _, _ = write_job(str(tmp_path), mode="learned", prior="horses")
    r, lines = run_service(job)
    assert r.returncode == 2 and "prior" in lines[-1]["error"] and lines[-1]["kind"] == "bad_input"
