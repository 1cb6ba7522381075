"""What the add-on keeps for this Blender session only, per scene: the heavy results
(photo analysis, precomputed terms, the sky for the render, candidate images) and the
background job with its progress and last message.

None of it is saved in the .blend (the saved inputs, settings and candidates are
:mod:`.props`), so a file saved while a job ran opens with no job and no stale progress.
It is kept by scene name until the add-on is disabled: a file opened later in the same
Blender session whose scene has that name finds it (Apply then still has the sky).
One job runs at a time, across all scenes (the worker threads share the CPU cores).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import bpy

from ...core.job import Job


@dataclass
class SceneSession:
    """One scene's working data of this session."""
    analysis: Any = None          # core photo analysis of the scene's photograph
    pre: Any = None               # the precomputed terms
    sky: Any = None               # the sky behind the clouds at the model's size
    images: dict = field(default_factory=dict)   # candidate rank → model image
    sequence: dict = field(default_factory=dict)  # key frame → {"sky", "pre"} of Estimate Sequence
    job: Job | None = None        # the last job started from this scene
    message: str = ""             # how the last job ended
    partial_note: str = ""        # the candidates shown are a running job's partial result: what
                                  # the panel says over them (its quick pass, or before Refine Best)

    @property
    def running(self) -> bool:
        # poll() (main thread, never blocks): a job whose operator ended without polling
        # it to the end (a file load cancels a modal operator) still comes to an end
        return self.job is not None and not self.job.poll()

    @property
    def progress(self) -> float:
        return self.job.fraction if self.job is not None else 0.0

    @property
    def stage(self) -> str:
        return self.job.stage if self.job is not None else ""


_SESSIONS: dict[str, SceneSession] = {}


def for_scene(scene) -> SceneSession:
    return _SESSIONS.setdefault(scene.name_full, SceneSession())


def running_job() -> Job | None:
    """The job running now (from any scene), or None."""
    return next((s.job for s in _SESSIONS.values() if s.running), None)


def clear() -> None:
    """Cancel a running job and forget every scene's data (add-on disabled)."""
    job = running_job()
    if job is not None:
        job.cancel()
    _SESSIONS.clear()


classes = ()

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()


def unregister():
    clear()
    _unregister_classes()
