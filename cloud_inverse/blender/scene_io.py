"""Blender scene ⇄ plain core types (Volume, Camera, Sun, Scene).

Reading never changes the scene (it only asks Blender to load a volume's grids,
a runtime cache); every failure is a one-line CloudInverseError naming the object
and what to do.  The reverse helpers (``add_*``, ``build_scene``) put core types
into a scene: the tests, the demo and the bench build their scenes with them.
"""
from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import bpy
import numpy as np

from ..core.errors import CloudInverseError
from ..core.scene import Camera, Scene, Sun, Volume
from ..core.io import vdb as core_vdb
from .nodes import TAG, ensure_node_tree, find_output


def _m(matrix) -> np.ndarray:
    """mathutils.Matrix → (4, 4) float64 array."""
    return np.array([list(row) for row in matrix], dtype=np.float64)


def _scene(scene):
    return scene if scene is not None else bpy.context.scene


# -- volume ------------------------------------------------------------------------------

def find_volume_object(scene=None, name: str | None = None):
    """The scene's Volume object: the one named ``name``, or the only one (the only one
    that renders, when others are disabled in renders or in excluded collections)."""
    scene = _scene(scene)
    vols = [ob for ob in scene.objects if ob.type == "VOLUME"]
    shown = _rendered_objects(scene)
    if any(ob.name in shown for ob in vols):   # one that renders is the cloud; others are off
        vols = [ob for ob in vols if ob.name in shown]
    if name is not None:
        ob = scene.objects.get(name)
        if ob is None:
            raise CloudInverseError(f"no object named '{name}' in scene '{scene.name}'")
        if ob.type != "VOLUME":
            raise CloudInverseError(f"object '{name}' is a {ob.type.lower()}, not a Volume object")
        return ob
    if not vols:
        inst = sorted(ob.name for ob in scene.objects if ob.instance_type == "COLLECTION" and ob.instance_collection
                      and any(o.type == "VOLUME" for o in ob.instance_collection.all_objects))
        if inst:
            raise CloudInverseError(f"the cloud in scene '{scene.name}' is a collection instance ({', '.join(inst)}): "
                                    "make it real first (Object > Apply > Make Instances Real), or link the Volume "
                                    "object itself")
        raise CloudInverseError(f"scene '{scene.name}' has no Volume object: add one with a .vdb file "
                                "(Add > Volume > Import OpenVDB)")
    if len(vols) > 1:
        raise CloudInverseError(f"scene '{scene.name}' has {len(vols)} Volume objects "
                                f"({', '.join(sorted(o.name for o in vols))}); choose one by name")
    return vols[0]


def volume_filepath(ob, scene=None) -> Path:
    """Absolute path of the .vdb file Blender reads for ``ob`` at the current frame.

    Frame sequences resolve to the current frame's file (Blender's own
    ``grids.frame_filepath``); a packed volume is unpacked to a temporary file, which the
    caller removes (``volume_from_object`` does).
    """
    vol = ob.data
    if getattr(vol, "packed_file", None) is not None:
        # a fresh name per read: two estimates of one packed volume never share a file
        fd, tmp = tempfile.mkstemp(prefix="cloud_inverse_packed_", suffix=".vdb")
        with os.fdopen(fd, "wb") as f:
            f.write(bytes(vol.packed_file.data))
        return Path(tmp)
    if not vol.filepath:
        raise CloudInverseError(f"Volume object '{ob.name}' has no .vdb file set")
    path = bpy.path.abspath(vol.filepath, library=vol.library)
    if getattr(vol, "is_sequence", False):
        vol.grids.load()
        frame_path = getattr(vol.grids, "frame_filepath", "")
        if not frame_path:
            raise CloudInverseError(f"Volume object '{ob.name}' is a frame sequence and Blender resolved "
                                    f"no file for frame {_scene(scene).frame_current}")
        path = bpy.path.abspath(frame_path, library=vol.library)
    return Path(os.path.normpath(path))


def volume_from_object(ob, scene=None, grid: str | None = None) -> Volume:
    """Core Volume of a Blender Volume object: its .vdb's float grid ('density', else
    the first float grid, with a warning) times the density factor Cycles renders it
    with (``cycles_density_scale``), and index→world = matrix_world @ grid
    transform @ offset of the active box (see core/io/vdb.py)."""
    if ob.type != "VOLUME":
        raise CloudInverseError(f"object '{ob.name}' is not a Volume object")
    path = volume_filepath(ob, scene)
    try:
        return _read_volume(ob, path, grid)
    finally:
        if getattr(ob.data, "packed_file", None) is not None:
            path.unlink(missing_ok=True)   # the unpacked copy: read, no longer needed


def _read_volume(ob, path: Path, grid: str | None) -> Volume:
    if not path.is_file():
        raise CloudInverseError(f"Volume object '{ob.name}': .vdb file not found: {path}")
    vol = ob.data
    if not vol.grids.load() or not vol.grids.is_loaded:
        msg = getattr(vol.grids, "error_message", "") or "unreadable file"
        raise CloudInverseError(f"Volume object '{ob.name}' is not loaded ({msg}): {path}")
    names = [(g.name, g.data_type) for g in vol.grids]
    if names and not any(t in ("FLOAT", "DOUBLE") for _, t in names) and grid is None:
        raise CloudInverseError(f"Volume object '{ob.name}' has no float density grid "
                                f"(grids: {', '.join(f'{n} ({t.lower()})' for n, t in names)})")
    mods = [m.name for m in getattr(ob, "modifiers", ()) if getattr(m, "show_render", True)]
    if mods:
        warnings.warn(f"Volume object '{ob.name}' has modifiers that Cycles renders and the model does "
                      f"not see ({', '.join(mods)}): the estimate reads the .vdb file as saved; apply "
                      "them into a .vdb, or disable them for rendering", core_vdb.VdbWarning, stacklevel=3)
    v = core_vdb.read_vdb(path, grid=grid, object_matrix=_m(ob.matrix_world), name=ob.name)
    scale = cycles_density_scale(ob)
    if scale != 1.0:
        v.density *= np.float32(scale)
    return v


def density_grid_name(ob) -> str:
    """The grid of a Volume object the estimate reads (core ``vdb.choose_grid``'s rule
    over Blender's own grid list: 'density', else the first float grid), which Apply's
    material must name for Cycles to render that grid. 'density' when none is loaded."""
    vol = ob.data
    vol.grids.load()
    types = {"FLOAT": "FloatGrid", "DOUBLE": "DoubleGrid"}
    grids = [(g.name, types.get(g.data_type, g.data_type)) for g in vol.grids]
    if not any(t in types.values() for _, t in grids):
        return "density"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", core_vdb.VdbWarning)   # read_scene said it already
        return core_vdb.choose_grid(grids, vol.filepath)


def cycles_density_scale(ob) -> float:
    """The factor Cycles multiplies a Volume object's density by (extinction,
    scattering and emission alike).

    With the volume's render space 'OBJECT' (Blender's default, Volume Properties ›
    Render › Space) density is per object-space unit, so that the cloud's opacity does
    not change with the object's scale: Cycles scales it by 1 / |M u|, M the 3×3 of
    ``matrix_world`` and u = (1, 1, 1)/√3 (Cycles' ``object_volume_density``). 'WORLD'
    space: 1. The core's Volume holds density per world unit (BU), so a scaled object
    read without this was up to 1/scale times too thin for the model.
    """
    if getattr(getattr(ob.data, "render", None), "space", "OBJECT") != "OBJECT":
        return 1.0
    m = _m(ob.matrix_world)[:3, :3]
    n = float(np.linalg.norm(m @ np.full(3, 1.0 / np.sqrt(3.0))))
    if not np.isfinite(n) or n <= 0.0:
        raise CloudInverseError(f"Volume object '{ob.name}' has a degenerate (zero) scale")
    return 1.0 / n


# -- camera ------------------------------------------------------------------------------

def render_size(scene=None) -> tuple[int, int]:
    """(width, height) in pixels of the final render (resolution × percentage, as Blender
    rounds it)."""
    r = _scene(scene).render
    return (int(r.resolution_x * r.resolution_percentage / 100),
            int(r.resolution_y * r.resolution_percentage / 100))


def camera_from_object(cam_ob, scene=None) -> Camera:
    scene = _scene(scene)
    if cam_ob is None or cam_ob.type != "CAMERA":
        raise CloudInverseError(f"object '{getattr(cam_ob, 'name', None)}' is not a camera")
    cd = cam_ob.data
    if cd.type != "PERSP":
        kind = {"ORTHO": "orthographic", "PANO": "panoramic"}.get(cd.type, cd.type.lower())
        raise CloudInverseError(f"camera '{cam_ob.name}' is {kind}; only perspective cameras are "
                                "supported (set Camera > Lens > Type to Perspective)")
    w, h = render_size(scene)
    r = scene.render
    if w < 1 or h < 1:
        raise CloudInverseError(f"scene '{scene.name}' renders {r.resolution_x}×{r.resolution_y} px at "
                                f"{r.resolution_percentage} %, which rounds to {w}×{h} px: raise Output > "
                                "Format > Resolution or its %")
    return Camera(camera_to_world=_m(cam_ob.matrix_world), width=w, height=h,
                  lens_mm=float(cd.lens), sensor_width_mm=float(cd.sensor_width),
                  sensor_height_mm=float(cd.sensor_height), sensor_fit=str(cd.sensor_fit),
                  shift_x=float(cd.shift_x), shift_y=float(cd.shift_y),
                  clip_start=float(cd.clip_start), clip_end=float(cd.clip_end),
                  pixel_aspect_x=float(r.pixel_aspect_x), pixel_aspect_y=float(r.pixel_aspect_y))


def camera_from_scene(scene=None) -> Camera:
    """Core Camera of the scene's active camera (perspective only)."""
    scene = _scene(scene)
    if scene.camera is None:
        raise CloudInverseError(f"scene '{scene.name}' has no active camera (set Scene > Camera)")
    return camera_from_object(scene.camera, scene)


# -- sun ---------------------------------------------------------------------------------

def find_sun_object(scene=None, name: str | None = None):
    """The sun lamp: the one named ``name``, or the only Sun light that renders (not
    disabled in renders, not in an excluded collection)."""
    scene = _scene(scene)
    if name is not None:
        ob = scene.objects.get(name)
        if ob is None:
            raise CloudInverseError(f"no object named '{name}' in scene '{scene.name}'")
        if ob.type != "LIGHT" or ob.data.type != "SUN":
            raise CloudInverseError(f"object '{name}' is not a Sun light")
        return ob
    shown = _rendered_objects(scene)
    suns = [ob for ob in scene.objects if ob.type == "LIGHT" and ob.data.type == "SUN" and ob.name in shown]
    if not suns:
        raise CloudInverseError(f"scene '{scene.name}' has no Sun light (Add > Light > Sun)")
    if len(suns) > 1:
        raise CloudInverseError(f"scene '{scene.name}' has {len(suns)} Sun lights "
                                f"({', '.join(sorted(o.name for o in suns))}); choose one by name")
    return suns[0]


def sun_from_object(ob) -> Sun:
    """Core Sun: direction = the lamp's -Z axis in world space (where the light goes)."""
    m = _m(ob.matrix_world)[:3, :3]
    return Sun(direction=-m[:, 2], name=ob.name, angle_rad=float(getattr(ob.data, "angle", 0.0)))


# -- the whole scene ---------------------------------------------------------------------

def _rendered_objects(scene) -> set[str]:
    """Names of the objects a render shows: in a collection of a rendered view layer that
    is neither excluded nor disabled in renders, and not disabled in renders themselves."""
    names: set[str] = set()
    for vl in scene.view_layers:
        if not vl.use:
            continue
        stack = [vl.layer_collection]
        while stack:
            lc = stack.pop()
            if lc.exclude or lc.collection.hide_render:
                continue
            names.update(o.name for o in lc.collection.objects if not o.hide_render)
            stack.extend(lc.children)
    return names


def render_notes(scene, vol_ob, sun_ob) -> list[str]:
    """What in the scene makes Cycles render the cloud otherwise than the model will:
    the Volume object off in renders or to camera rays, other volumes (objects, the
    World's fog), the camera's depth of field, a render region, and lamps besides the
    sun (the model is lit by the sun and the sky only). One line each; nothing changes."""
    notes = []
    if vol_ob.hide_render or not getattr(vol_ob, "visible_camera", True):
        notes.append(f"Volume object '{vol_ob.name}' is disabled in renders (Object Properties > Visibility): "
                     "Cycles will not show the cloud after Apply")
    cam = scene.camera
    if cam is not None and getattr(getattr(cam.data, "dof", None), "use_dof", False):
        notes.append(f"camera '{cam.name}' has depth of field on: Cycles blurs the cloud out of focus, "
                     "the model renders it sharp")
    rendered = _rendered_objects(scene)
    others = sorted(ob.name for ob in scene.objects if ob.type == "VOLUME" and ob is not vol_ob and ob.name in rendered)
    if others:
        notes.append(f"other Volume objects render in Cycles too and the model does not see them "
                     f"({', '.join(others)}): disable them in renders")
    w = scene.world
    # 5.x always uses a World's nodes (use_nodes is deprecated there); 4.2 may not
    uses = w is not None and (bpy.app.version >= (5, 0, 0) or w.use_nodes)
    nt = w.node_tree if uses else None
    out = None if nt is None else find_output(nt, "ShaderNodeOutputWorld")
    if out is not None and any(ln.from_node.get(TAG) is None for ln in out.inputs["Volume"].links):
        notes.append(f"the World '{scene.world.name}' has a volume (fog) that Cycles renders and the model does "
                     "not see, unless the candidate has haze (κ_a > 0), which takes its place")
    if scene.render.use_border:
        notes.append("the render region (Output > Format > Render Region) is on: Cycles renders part of the frame")
    lamps = sorted(ob.name for ob in scene.objects if ob.type == "LIGHT" and ob is not sun_ob and ob.name in rendered)
    if lamps:
        notes.append(f"lights besides the sun also light the cloud in Cycles, and the model does not see them "
                     f"({', '.join(lamps)}): disable them in renders for the candidates to be what Cycles gives")
    return notes


def read_scene(scene=None, volume_name: str | None = None, sun_name: str | None = None) -> Scene:
    """Volume object, active camera and sun lamp of ``scene`` as a core Scene."""
    scene = _scene(scene)
    # Cheap checks first so a bad camera or sun is reported before a big VDB is read.
    cam = camera_from_scene(scene)
    sun_ob = find_sun_object(scene, sun_name)
    vol_ob = find_volume_object(scene, volume_name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", core_vdb.VdbWarning)
        vol = volume_from_object(vol_ob, scene)
    notes = [str(w.message) for w in caught if issubclass(w.category, core_vdb.VdbWarning)]
    notes += render_notes(scene, vol_ob, sun_ob)
    for n in notes:
        warnings.warn(n, core_vdb.VdbWarning, stacklevel=2)
    check_clip_range(cam, vol, scene.camera.name)
    return Scene(volume=vol, camera=cam, sun=sun_from_object(sun_ob),
                 meta={"volume_object": vol_ob.name, "sun_object": sun_ob.name,
                       "camera_object": scene.camera.name, "frame": scene.frame_current,
                       "density_scale": cycles_density_scale(vol_ob), "warnings": notes})


def cloud_depth_range(camera: Camera, volume: Volume) -> tuple[float, float] | None:
    """(nearest, farthest) depth in BU along the camera's view axis of the box of the
    volume's non-zero voxels (Blender clips by that depth, not by distance); None for
    an empty volume."""
    nz = np.nonzero(volume.density > 0)
    if not nz[0].size:
        return None
    lo = np.array([a.min() for a in nz], dtype=np.float64) - 0.5
    hi = np.array([a.max() for a in nz], dtype=np.float64) + 0.5
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    m = volume.index_to_world
    world = corners @ m[:3, :3].T + m[:3, 3]
    c2w = camera.camera_to_world
    depth = -((world - c2w[:3, 3]) @ c2w[:3, 2])  # the camera looks down its -Z axis
    return float(depth.min()), float(depth.max())


def check_clip_range(camera: Camera, volume: Volume, camera_name: str = "Camera") -> None:
    """CloudInverseError when the camera's clip range [clip_start, clip_end] (BU) cuts
    the cloud: Cycles would not render what lies outside it, while the model would."""
    d = cloud_depth_range(camera, volume)
    if d is None or d[1] <= 0:
        return  # no cloud, or all of it behind the camera: reported where the pixels are counted
    near, far = max(d[0], 0.0), d[1]
    cs, ce = camera.clip_start, camera.clip_end
    if far > ce or (d[0] > 0 and near < cs):
        raise CloudInverseError(
            f"camera '{camera_name}' clips {cs:g}…{ce:g} BU but the cloud lies {near:.4g}…{far:.4g} BU "
            f"away (depth along the view): set Camera > Clip Start below {near:.4g} and Clip End above {far:.4g}")


# -- core types into a scene (tests, demo, bench) -----------------------------------------

def simple_volume_material(ob, density: float = 1.0, name: str = "Cloud"):
    """Give a Volume object a Principled Volume material (Density = ``density`` × the
    grid the estimate reads)."""
    mat = bpy.data.materials.new(name)
    nt = ensure_node_tree(mat)
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    pv = nt.nodes.new("ShaderNodeVolumePrincipled")
    pv.inputs["Density"].default_value = float(density)
    pv.inputs["Density Attribute"].default_value = density_grid_name(ob)
    nt.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    ob.data.materials.clear()
    ob.data.materials.append(mat)
    return mat


def add_volume_object(volume: Volume, folder: str | os.PathLike, scene=None, name: str | None = None,
                      density: float | None = 1.0, half_float: bool = False):
    """Write ``volume`` to ``folder/<name>.vdb`` and link a Volume object loading it.

    The object's matrix_world is identity (the VDB transform carries index→world), so
    reading it back gives the same mapping.  ``density`` (not None) adds a Principled
    Volume material with that Density.  Returns the object.
    """
    scene = _scene(scene)
    name = name or volume.name
    path = core_vdb.write_vdb(volume, Path(folder) / f"{bpy.path.clean_name(name)}.vdb",
                              grid_name=volume.grid_name or "density", half_float=half_float)
    return add_volume_from_file(path, scene, name=name, density=density)


def add_volume_from_file(path: str | os.PathLike, scene=None, name: str | None = None,
                         density: float | None = 1.0, matrix_world=None):
    """Link a Volume object reading ``path`` (grids loaded); optional material and matrix."""
    scene = _scene(scene)
    path = Path(path)
    if not path.is_file():
        raise CloudInverseError(f".vdb file not found: {path}")
    name = name or path.stem
    vol = bpy.data.volumes.new(name)
    vol.filepath = str(path)
    if not vol.grids.load():
        msg = getattr(vol.grids, "error_message", "")
        bpy.data.volumes.remove(vol)
        raise CloudInverseError(f"Blender could not load {path}: {msg}")
    ob = bpy.data.objects.new(name, vol)
    if matrix_world is not None:
        from mathutils import Matrix
        ob.matrix_world = Matrix(np.asarray(matrix_world, dtype=np.float64).tolist())
    scene.collection.objects.link(ob)
    if density is not None:
        simple_volume_material(ob, density=density)
    return ob


def add_camera(camera: Camera, scene=None, name: str = "Camera", make_active: bool = True):
    """A camera object matching ``camera`` (also sets the render size and pixel aspect)."""
    from mathutils import Matrix
    scene = _scene(scene)
    cd = bpy.data.cameras.new(name)
    cd.type = "PERSP"
    cd.lens = camera.lens_mm
    cd.sensor_width = camera.sensor_width_mm
    cd.sensor_height = camera.sensor_height_mm
    cd.sensor_fit = camera.sensor_fit
    cd.shift_x, cd.shift_y = camera.shift_x, camera.shift_y
    cd.clip_start, cd.clip_end = camera.clip_start, camera.clip_end
    ob = bpy.data.objects.new(name, cd)
    ob.matrix_world = Matrix(camera.camera_to_world.tolist())
    scene.collection.objects.link(ob)
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = int(camera.width), int(camera.height), 100
    r.pixel_aspect_x, r.pixel_aspect_y = camera.pixel_aspect_x, camera.pixel_aspect_y
    if make_active:
        scene.camera = ob
    return ob


def add_sun(sun: Sun, scene=None, name: str | None = None, strength: float = 1.0):
    """A Sun light whose -Z axis points along ``sun.direction``."""
    from mathutils import Vector
    scene = _scene(scene)
    name = name or sun.name
    ld = bpy.data.lights.new(name, "SUN")
    ld.energy = float(strength)
    ld.angle = float(sun.angle_rad)
    ob = bpy.data.objects.new(name, ld)
    ob.rotation_mode = "QUATERNION"
    ob.rotation_quaternion = Vector(sun.to_sun.tolist()).to_track_quat("Z", "Y")
    scene.collection.objects.link(ob)
    return ob


def build_scene(core_scene: Scene, folder: str | os.PathLike, scene=None, density: float | None = 1.0,
                sun_strength: float = 1.0) -> dict:
    """Put a whole core Scene into ``scene``: {'volume', 'camera', 'sun'} objects."""
    scene = _scene(scene)
    ob_v = add_volume_object(core_scene.volume, folder, scene, density=density)
    ob_c = add_camera(core_scene.camera, scene)
    ob_s = add_sun(core_scene.sun, scene, strength=sun_strength)
    bpy.context.view_layer.update()
    return {"volume": ob_v, "camera": ob_c, "sun": ob_s}
