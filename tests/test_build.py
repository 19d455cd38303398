import os
import subprocess
import sys
import zipfile

ROOT = os.path.join(os.path.dirname(__file__), "..")


def test_build_zip(tmp_path):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "build.py"), "--out", str(tmp_path), "--no-blender"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    zips = list(tmp_path.glob("*.zip"))
    assert len(zips) == 1
    names = zipfile.ZipFile(zips[0]).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "engine/diffumatch/fmaps.py" in names
    assert not any("__pycache__" in n for n in names)


def test_manifest_checks():
    sys.path.insert(0, ROOT)
    import build

    good = {"schema_version": "1.0.0", "id": "diffumatch", "version": "0.1.0", "name": "x", "tagline": "y",
            "maintainer": "z", "type": "add-on", "blender_version_min": "4.2.0", "license": ["SPDX:GPL-3.0-or-later"]}
    assert build.validate_manifest(good) == []
    assert build.validate_manifest({**good, "license": "GPL"})
    assert build.validate_manifest({**good, "tagline": "ends with a dot."})
    assert "missing field 'id'" in build.validate_manifest({k: v for k, v in good.items() if k != "id"})
