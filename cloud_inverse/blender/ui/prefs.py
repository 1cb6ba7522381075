"""Add-on preferences: compute backend and OpenCL device list, cache folder, GA defaults.

``bl_idname`` must be the add-on's module name, which differs by install: the package
root when installed as a legacy add-on, ``bl_ext.user_default.cloud_inverse`` (the
extension's top module) inside Blender's extension system. It is derived from
``__package__`` (…/cloud_inverse/blender → the top-level add-on module).
"""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty


def addon_module() -> str:
    """Name of the module Blender registered as the add-on (the extension's top)."""
    pkg = __package__ or "cloud_inverse.blender"
    parts = pkg.split(".")
    # …<top>.cloud_inverse.blender: the add-on is <top> (extension root __init__.py);
    # run from the repository (bpy module, tests), the top is 'cloud_inverse'.
    if len(parts) >= 3 and parts[-1] == "blender" and parts[-2] == "cloud_inverse":
        return ".".join(parts[:-2])
    return parts[0]


def _backend_items(self, context):
    items = [("auto", "Auto", "Best available (OpenCL when a device works, else NumPy)"),
             ("numpy", "NumPy", "Pure NumPy on the CPU: always works")]
    try:
        from ...core.precompute import backends
        if "opencl" in backends.available():
            items.append(("opencl", "OpenCL", "OpenCL device (see the list below)"))
    except Exception:
        pass
    return items


def opencl_devices() -> list[str]:
    try:
        from ...core.precompute.backends import opencl_backend
        return [str(d) for d in opencl_backend.devices()]
    except Exception as e:  # no pyopencl / no platform
        return [f"none ({type(e).__name__})"]


class CLOUDINVERSE_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = addon_module()

    backend: EnumProperty(name="Compute Backend", items=_backend_items)
    cache_dir: StringProperty(name="Cache Folder", subtype="DIR_PATH", default="",
                              description="Where precomputed terms are kept (empty: ~/.cache/cloud_inverse)")
    ga_size: IntProperty(name="GA Individuals", default=20, min=4)
    ga_iterations: IntProperty(name="GA Max Iterations", default=100, min=1)

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "backend")
        box = col.box()
        box.label(text="OpenCL devices:")
        for d in opencl_devices():
            box.label(text=d, icon="MEMORY")
        col.prop(self, "cache_dir")
        col.prop(self, "ga_size")
        col.prop(self, "ga_iterations")


def get(context=None):
    """The preferences, or None when the add-on is not registered as such (bpy tests)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(addon_module())
    return None if addon is None else addon.preferences


classes = (CLOUDINVERSE_AP_preferences,)


register, unregister = bpy.utils.register_classes_factory(classes)
