"""The Blender side: everything that imports bpy lives here (cloud_inverse.core never does).

* ``scene_io``: a Blender scene ⇄ the core's Volume, Camera, Sun (and the builders the
  tests, demo and bench use); ``images``: bpy Images ⇄ arrays; ``render``: a headless
  Cycles render into an array.
* ``apply``: write a candidate into the scene, through ``material`` (the Principled
  Volume), ``sun`` (the lamp and the drivers of the emission colour) and ``world`` (sky
  and κ_a), on the node helpers of ``nodes``; ``keyframes``: key applied candidates;
  ``sequence``: a keyed sunset sequence applied (keys at every key, skies blended).
* ``ui``: what the artist sees: saved properties (``props``), preferences, this session's
  data and job (``session``), the background jobs (``jobs``), operators, the panel and
  thumbnails (``previews``).

Each module in ``_modules`` has a ``classes`` tuple registered by its register() /
unregister() (``bpy.utils.register_classes_factory``, plus what the module adds: the
scene's property group, preview collections, the session's data). They register in this
order (property groups before what reads them, the panel last) and unregister in reverse.
"""
from .ui import operators, panel, prefs, previews, props, sequence_ops, session

_modules = (props, prefs, session, previews, operators, sequence_ops, panel)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
