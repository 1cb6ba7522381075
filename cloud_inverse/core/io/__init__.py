"""Volumes in and out: OpenVDB files (``vdb``) and the seeded procedural cumulus (``procedural``)."""
