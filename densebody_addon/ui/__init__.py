"""Blender properties, operators and panels; registered by ``densebody_addon.register``."""

_modules = []


def register():
    for module in _modules:
        module.register()


def unregister():
    for module in reversed(_modules):
        module.unregister()
