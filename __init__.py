"""Blender extension entry point (the extension's root is this folder; see blender_manifest.toml).

The add-on itself is the ``densebody_addon`` package; legacy installs (Blender < 4.2) install
that package folder directly and use its ``bl_info``.
"""
from .densebody_addon import register, unregister  # noqa: F401
