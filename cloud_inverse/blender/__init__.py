"""Blender-facing side: scene reading, Apply, jobs, operators, panel, preferences.

Everything that imports bpy lives here; cloud_inverse.core never does. Each module in
``_modules`` has a ``classes`` tuple and register()/unregister(); they register in
order and unregister in reverse.
"""
from .ui import props, prefs, previews, operators, panel  # noqa: E402

_modules = [props, prefs, previews, operators, panel]


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
