#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Build the installable Blender extension zip and validate it.

Layout of the zip (what Blender's extension installer expects, manifest at the root):
    blender_manifest.toml, __init__.py, <add-on modules>, engine/diffumatch/... (bundled engine)

Usage: python build.py [--out dist/] [--no-blender]
Validation: Blender's ``--command extension validate`` when a ``blender`` binary is
found (or $BLENDER), otherwise the same manifest checks done here.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import zipfile

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib  # type: ignore

ROOT = os.path.dirname(os.path.abspath(__file__))
REQUIRED = ("schema_version", "id", "version", "name", "tagline", "maintainer", "type",
            "blender_version_min", "license")
SKIP_DIRS = {"__pycache__", ".pytest_cache"}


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
        if not reason or reason.endswith("."):
            errors.append(f"permission '{key}' needs a reason without a trailing period")
    return errors


def _add_tree(zf: zipfile.ZipFile, src: str, arc_prefix: str) -> None:
    for dirpath, dirnames, filenames in os.walk(src):
        dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.endswith(".egg-info"))
        for f in sorted(filenames):
            if f.endswith((".pyc", ".pyo")):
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


def validate_zip(path: str, use_blender: bool = True) -> None:
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        for needed in ("blender_manifest.toml", "__init__.py", "engine/diffumatch/__init__.py"):
            if needed not in names:
                raise SystemExit(f"{path}: missing {needed}")
        problems = validate_manifest(tomllib.loads(zf.read("blender_manifest.toml").decode()))
        if problems:
            raise SystemExit(f"{path}: " + "; ".join(problems))
    blender = os.environ.get("BLENDER") or shutil.which("blender")
    if use_blender and blender:
        r = subprocess.run([blender, "--background", "--factory-startup", "--command", "extension", "validate", path],
                           capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise SystemExit(f"Blender rejected {path}:\n{r.stdout}\n{r.stderr}")
        print(f"validated with {blender}")
    else:
        print("validated with build.py's manifest checks (no Blender binary found)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "dist"))
    ap.add_argument("--no-blender", action="store_true", help="skip Blender's own validator")
    args = ap.parse_args(argv)
    path = build(args.out)
    validate_zip(path, use_blender=not args.no_blender)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
