"""Blender extension entry point (thin): the add-on itself is cloud_inverse/blender."""


def register():
    from .cloud_inverse.blender import register as _register
    _register()


def unregister():
    from .cloud_inverse.blender import unregister as _unregister
    _unregister()
