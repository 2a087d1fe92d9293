"""Blender properties, operators and panels; registered by ``densebody_addon.register``."""


def _modules():
    from . import (dataset_job, dataset_view, operators, panels, preferences, properties,
                   sequence)
    return [preferences, properties, operators, dataset_view, dataset_job, sequence, panels]


def register():
    for module in _modules():
        module.register()


def unregister():
    for module in reversed(_modules()):
        module.unregister()
