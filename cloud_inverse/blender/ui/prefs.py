"""Add-on preferences: the compute backend (with the OpenCL devices found) and the cache
folder.

``bl_idname`` must be the add-on's module name, which differs by install: the package
root when installed as a legacy add-on, ``bl_ext.user_default.cloud_inverse`` (the
extension's top module) inside Blender's extension system. It is derived from
``__package__`` (…/cloud_inverse/blender/ui → the top-level add-on module).
"""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty

#: the items :func:`backend_items` last returned: Blender keeps no reference to the strings
#: of a dynamic enum, so Python must (or the menu shows garbage)
_BACKEND_ITEMS: list = []

#: this package inside the add-on
_HERE = ("cloud_inverse", "blender", "ui")


def addon_module() -> str:
    """Name of the module Blender registered as the add-on (the extension's top)."""
    parts = (__package__ or ".".join(_HERE)).split(".")
    # <top>.cloud_inverse.blender.ui: the add-on is <top> (the extension's root
    # __init__.py); run from the repository (bpy module, tests), it is 'cloud_inverse'.
    if len(parts) > len(_HERE) and tuple(parts[-len(_HERE):]) == _HERE:
        return ".".join(parts[:-len(_HERE)])
    return parts[0]


def backend_items(self, context):
    """The compute backends usable here, for the preferences' and the scene's Backend."""
    names = ["numpy"]
    try:
        from ...core.precompute import backends
        names = backends.available()
    except Exception:  # never break the UI over a driver problem
        pass
    label = {"opencl": ("OpenCL", "An OpenCL device (the preferences list them)"),
             "numpy": ("NumPy", "Pure NumPy on the CPU: always works")}
    items = [("auto", "Auto", "The best available: OpenCL when a device works, else NumPy "
                              "(in a scene: as the add-on preferences say)")]
    items += [(n, *label.get(n, (n, f"{n} backend"))) for n in names]
    _BACKEND_ITEMS[:] = items
    return _BACKEND_ITEMS


def opencl_devices() -> list[str]:
    try:
        from ...core.precompute.backends import opencl_backend
        return [str(d) for d in opencl_backend.devices()]
    except Exception as e:  # no pyopencl / no platform
        return [f"none ({type(e).__name__})"]


class CLOUDINVERSE_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = addon_module()

    backend: EnumProperty(name="Compute Backend", items=backend_items,
                          description="Where the precompute runs, for scenes whose Backend is Auto")
    cache_dir: StringProperty(name="Cache Folder", subtype="DIR_PATH", default="",
                              description="Where precomputed terms are kept (empty: ~/.cache/cloud_inverse)")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "backend")
        box = col.box()
        box.label(text="OpenCL devices:")
        for d in opencl_devices():
            box.label(text=d, icon="MEMORY")
        col.prop(self, "cache_dir")


def get(context=None):
    """The preferences, or None when the add-on is not registered as such (bpy tests)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(addon_module())
    return None if addon is None else addon.preferences


classes = (CLOUDINVERSE_AP_preferences,)

register, unregister = bpy.utils.register_classes_factory(classes)
