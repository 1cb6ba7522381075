"""Pure NumPy / OpenCV / pyopencl core: importable and testable without Blender."""
