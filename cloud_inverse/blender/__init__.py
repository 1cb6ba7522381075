"""Blender-facing side: scene reading, Apply, jobs, operators, panel, preferences.

Everything that imports bpy lives here; cloud_inverse.core never does.
"""

_modules = []


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
