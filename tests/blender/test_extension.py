import glob
import os
import subprocess
import sys
import zipfile

import bpy

from .conftest import ROOT


def _ext_tool():
    found = glob.glob(os.path.join(bpy.utils.system_resource("SCRIPTS"), "addons_core",
                                   "bl_pkg", "cli", "blender_ext.py"))
    assert found, "Blender's extension tool ships with bpy"
    return found[0]


def test_manifest_validates_and_builds_a_clean_package(tmp_path):
    tool = _ext_tool()
    check = subprocess.run([sys.executable, tool, "validate", ROOT], capture_output=True,
                           text=True)
    assert check.returncode == 0, check.stdout + check.stderr
    build = subprocess.run([sys.executable, tool, "build", "--source-dir", ROOT,
                            "--output-dir", str(tmp_path)], capture_output=True, text=True)
    assert build.returncode == 0, build.stdout + build.stderr
    (package,) = tmp_path.glob("*.zip")
    names = zipfile.ZipFile(package).namelist()
    assert {"blender_manifest.toml", "__init__.py", "densebody_addon/core/lbs.py",
            "densebody_addon/blender/bake.py"} <= set(names)
    assert not [n for n in names if n.startswith(("tests/", "bench/", ".")) or
                n.endswith((".pkl", ".fbx", ".pyc"))]


def test_legacy_bl_info_and_registration_without_errors():
    import densebody_addon
    assert densebody_addon.bl_info["blender"] == (3, 4, 0)
    densebody_addon.register()
    densebody_addon.unregister()
