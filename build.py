#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Build the installable Blender extension zip and validate it.

Layout of the zip (what Blender's extension installer expects, manifest at the root):
    blender_manifest.toml, __init__.py, <add-on modules>, engine/diffumatch/... (bundled engine)

Usage: python build.py [--out dist/] [--no-blender] [--blender-python PY]
Validation: the manifest checks done here, then Blender's own validator wherever one
is found: ``blender --command extension validate`` for a ``blender`` binary ($BLENDER or
on PATH), and ``bl_pkg/cli/blender_ext.py validate`` (plain Python, with the valid tags of
that Blender) from the PyPI ``bpy`` module of ``--blender-python`` / $DIFFUMATCH_BLENDER_PYTHON
or the project's ``.venv-blender``.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import runpy
import shutil
import subprocess
import sys
import tempfile
import zipfile

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib  # type: ignore

ROOT = os.path.dirname(os.path.abspath(__file__))
REQUIRED = ("schema_version", "id", "version", "name", "tagline", "maintainer", "type",
            "blender_version_min", "license")
SKIP_DIRS = {"__pycache__", ".pytest_cache"}
# what the zip carries: sources, metadata and model weights (safetensors: no pickles)
KEEP_SUFFIXES = (".py", ".toml", ".json", ".md", ".txt", ".safetensors")


def validate_manifest(manifest: dict) -> list[str]:
    """Problems with the manifest (empty list when valid), mirroring Blender's checks."""
    errors = [f"missing field '{k}'" for k in REQUIRED if k not in manifest]
    if errors:
        return errors
    if manifest["schema_version"] != "1.0.0":
        errors.append("schema_version must be 1.0.0")
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", manifest["id"]):
        errors.append("id must be an identifier")
    if not re.fullmatch(r"\d+\.\d+\.\d+", manifest["version"]):
        errors.append("version must be semantic (X.Y.Z)")
    if manifest["type"] not in ("add-on", "theme"):
        errors.append("type must be add-on or theme")
    if len(manifest["tagline"]) > 64 or manifest["tagline"].endswith((".", "!", "?")):
        errors.append("tagline must be <= 64 characters without trailing punctuation")
    if not re.fullmatch(r"\d+\.\d+\.\d+", manifest["blender_version_min"]):
        errors.append("blender_version_min must be X.Y.Z")
    lic = manifest["license"]
    if not isinstance(lic, list) or not all(isinstance(x, str) and x.startswith("SPDX:") for x in lic):
        errors.append("license must be a list of 'SPDX:...' strings")
    for key, reason in manifest.get("permissions", {}).items():
        if key not in ("files", "network", "clipboard", "camera", "microphone"):
            errors.append(f"unknown permission '{key}'")
        if not reason or reason.endswith(".") or len(reason) > 64:
            errors.append(f"permission '{key}' needs a reason of at most 64 characters without a trailing period")
    tags = manifest.get("tags", [])
    if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
        errors.append("tags must be a list of strings")
    return errors


def _add_tree(zf: zipfile.ZipFile, src: str, arc_prefix: str) -> None:
    for dirpath, dirnames, filenames in os.walk(src):
        dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.endswith(".egg-info"))
        for f in sorted(filenames):
            if not f.endswith(KEEP_SUFFIXES):
                continue
            full = os.path.join(dirpath, f)
            rel = os.path.relpath(full, src)
            zf.write(full, os.path.join(arc_prefix, rel) if arc_prefix else rel)


def build(out_dir: str) -> str:
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        manifest = tomllib.load(fh)
    problems = validate_manifest(manifest)
    if problems:
        raise SystemExit("blender_manifest.toml: " + "; ".join(problems))
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"{manifest['id']}-{manifest['version']}.zip")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.write(os.path.join(ROOT, "blender_manifest.toml"), "blender_manifest.toml")
        _add_tree(zf, os.path.join(ROOT, "diffumatch_addon"), "")
        _add_tree(zf, os.path.join(ROOT, "engine", "diffumatch"), "engine/diffumatch")
        zf.write(os.path.join(ROOT, "engine", "pyproject.toml"), "engine/pyproject.toml")
    return path


def validate_zip(path: str, use_blender: bool = True, blender_python: str | None = None) -> None:
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        for needed in ("blender_manifest.toml", "__init__.py", "engine/diffumatch/__init__.py"):
            if needed not in names:
                raise SystemExit(f"{path}: missing {needed}")
        problems = validate_manifest(tomllib.loads(zf.read("blender_manifest.toml").decode()))
        if problems:
            raise SystemExit(f"{path}: " + "; ".join(problems))
    checked = ["build.py's manifest checks"]
    if use_blender:
        blender = os.environ.get("BLENDER") or shutil.which("blender")
        if blender:
            r = subprocess.run([blender, "--background", "--factory-startup", "--command", "extension", "validate",
                                path], capture_output=True, text=True, timeout=300)
            if r.returncode != 0:
                raise SystemExit(f"Blender rejected {path}:\n{r.stdout}\n{r.stderr}")
            checked.append(blender)
        ext = find_blender_ext(blender_python)
        if ext:
            cli, tags = ext
            with tempfile.TemporaryDirectory() as tmp:
                tags_json = os.path.join(tmp, "tags.json")
                if tags:
                    ns = runpy.run_path(tags)
                    with open(tags_json, "w") as fh:
                        json.dump({"add-on": sorted(ns["addons"]), "theme": sorted(ns["themes"])}, fh)
                r = subprocess.run([sys.executable, cli, "validate", "--valid-tags", tags_json if tags else "", path],
                                   capture_output=True, text=True, timeout=120)
            if r.returncode != 0:
                raise SystemExit(f"Blender's extension validator ({cli}) rejected {path}:\n{r.stdout}\n{r.stderr}")
            checked.append(cli)
    print("validated with " + " and ".join(checked))


def find_blender_ext(blender_python: str | None = None):
    """(blender_ext.py, tags.py or None) of a PyPI ``bpy`` install, or None."""
    candidates = [blender_python, os.environ.get("DIFFUMATCH_BLENDER_PYTHON"),
                  os.path.join(ROOT, ".venv-blender", "bin", "python")]
    for py in candidates:
        if not py or not os.path.isfile(py):
            continue
        try:
            r = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired):
            continue
        site = r.stdout.strip()
        clis = sorted(glob.glob(os.path.join(site, "bpy", "*", "scripts", "addons_core", "bl_pkg", "cli",
                                             "blender_ext.py")))
        if clis:
            tags = glob.glob(os.path.join(site, "bpy", "*", "scripts", "modules", "_bpy_internal", "extensions",
                                          "tags.py"))
            return clis[-1], (tags[0] if tags else None)
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "dist"))
    ap.add_argument("--no-blender", action="store_true", help="skip Blender's own validator")
    ap.add_argument("--blender-python", default=None, help="a Python with the PyPI bpy module (for its validator)")
    args = ap.parse_args(argv)
    path = build(args.out)
    validate_zip(path, use_blender=not args.no_blender, blender_python=args.blender_python)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
