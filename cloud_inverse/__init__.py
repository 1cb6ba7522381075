"""Cloud Inverse: estimate cloud rendering parameters from a photograph (Dobashi et al. 2012).

``core`` holds the numerics (no bpy); ``blender`` the Blender-facing code.
"""
__version__ = "0.1.0"
