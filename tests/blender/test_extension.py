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
    try:
        assert hasattr(bpy.ops.densebody, "show_position_map")
        assert "VIEW3D_PT_densebody_map" in dir(bpy.types)
    finally:
        densebody_addon.unregister()


INSTALL = """
import glob, sys, bpy
(package,) = glob.glob(sys.argv[1] + "/*.zip")
assert bpy.ops.extensions.package_install_files(
    filepath=package, repo="user_default", enable_on_install=True) == {"FINISHED"}
assert hasattr(bpy.types.Object, "densebody") and hasattr(bpy.ops.densebody, "add_body")
import addon_utils
print("ENABLED", [m.__name__ for m in addon_utils.modules() if "densebody" in m.__name__])
"""


def test_built_extension_installs_and_registers(tmp_path):
    """The zip that `blender_ext.py build` makes, installed the 4.2+ way into a throw-away user
    folder, registers the add-on's operators and settings."""
    build = subprocess.run([sys.executable, _ext_tool(), "build", "--source-dir", ROOT,
                            "--output-dir", str(tmp_path)], capture_output=True, text=True)
    assert build.returncode == 0, build.stdout + build.stderr
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    proc = subprocess.run([sys.executable, "-c", INSTALL, str(tmp_path)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "bl_ext.user_default.densebody_addon" in proc.stdout
