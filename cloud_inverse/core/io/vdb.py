"""OpenVDB files ⇄ core :class:`Volume`, without bpy.

OpenVDB's Python module ships with Blender: inside full Blender it imports as
``openvdb`` (``pyopenvdb`` before Blender 4.4); from the bpy wheel it lives in
``<site-packages>/bpy/<X.Y>/python/lib/python3.N/site-packages``, which
:func:`import_openvdb` finds WITHOUT importing bpy and adds to ``sys.path``.
(The bpy 4.2 wheel ships no OpenVDB module at all: there reading .vdb files from
Python is impossible and callers get a clear CloudInverseError.)

Index convention: a grid's active voxels span the index box [bmin, bmax]
(inclusive, often not starting at 0).  The returned density array holds that box,
``density[i, j, k]`` = voxel ``bmin + (i, j, k)``, so ``index_to_world`` is
``object_matrix @ grid_transform @ translate(bmin)``.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from ..errors import CloudInverseError
from ..scene import Volume

_FLOAT_GRIDS = ("FloatGrid", "DoubleGrid")
_openvdb = None


class VdbWarning(UserWarning):
    """Something the user should know about a VDB file (e.g. which grid was used)."""


def _bpy_openvdb_dirs() -> list[Path]:
    """Candidate folders holding openvdb*.so inside an installed bpy wheel."""
    pyver = f"python{sys.version_info[0]}.{sys.version_info[1]}"
    roots: list[Path] = []
    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    if spec is not None:
        for loc in [spec.origin, *(spec.submodule_search_locations or [])]:
            if loc:
                # After `import bpy` the spec may point at bpy/<X.Y>/scripts/modules/bpy:
                # walk up until a folder named bpy that holds <X.Y>/python.
                for parent in Path(loc).resolve().parents:
                    if parent.name == "bpy":
                        roots.append(parent)
    for entry in sys.path:
        if entry and (Path(entry) / "bpy").is_dir():
            roots.append(Path(entry) / "bpy")
    dirs: list[Path] = []
    for root in dict.fromkeys(roots):
        dirs.extend(sorted(root.glob(f"*/python/lib/{pyver}/site-packages")))
    return [d for d in dirs if any(d.glob("openvdb*")) or any(d.glob("pyopenvdb*"))]


def _import_first():
    """The first of ``openvdb`` (Blender ≥ 4.4) and ``pyopenvdb`` (older) that imports
    from sys.path as it stands, or None."""
    for name in ("openvdb", "pyopenvdb"):
        try:
            return importlib.import_module(name)
        except ImportError:
            pass
    return None


def import_openvdb():
    """The openvdb module (Blender's), or CloudInverseError when none is available."""
    global _openvdb
    if _openvdb is not None:
        return _openvdb
    _openvdb = _import_first()
    if _openvdb is None:
        for d in _bpy_openvdb_dirs():
            if str(d) not in sys.path:
                sys.path.append(str(d))  # appended: never shadow the venv's own packages
            _openvdb = _import_first()
            if _openvdb is not None:
                break
    if _openvdb is None:
        raise CloudInverseError(
            "OpenVDB's Python module is not available (it ships with Blender >= 4.4 and the "
            "bpy >= 4.4 wheel; the bpy 4.2 wheel has none), so .vdb files cannot be read here")
    return _openvdb


def have_openvdb() -> bool:
    try:
        import_openvdb()
        return True
    except CloudInverseError:
        return False


def _transform_matrix(transform) -> np.ndarray:
    """4×4 index→world matrix (column-vector convention) of a linear VDB transform."""
    # Properties in openvdb (nanobind); kept callable-safe for the older pyopenvdb.
    linear, kind = transform.isLinear, transform.typeName
    linear, kind = (linear() if callable(linear) else linear), (kind() if callable(kind) else kind)
    if not linear:
        raise CloudInverseError(f"VDB grid has a non-linear ({kind}) transform; "
                                "only linear (affine) transforms are supported")
    o = np.array(transform.indexToWorld((0.0, 0.0, 0.0)), dtype=np.float64)
    m = np.eye(4)
    for a in range(3):
        e = [0.0, 0.0, 0.0]
        e[a] = 1.0
        m[:3, a] = np.array(transform.indexToWorld(tuple(e)), dtype=np.float64) - o
    m[:3, 3] = o
    return m


def translation(offset) -> np.ndarray:
    """4×4 translation matrix by offset (3,)."""
    t = np.eye(4)
    t[:3, 3] = np.asarray(offset, dtype=np.float64)
    return t


def list_grids(path: str | os.PathLike) -> list[tuple[str, str]]:
    """(name, grid type name e.g. 'FloatGrid') of each grid in the file, file order."""
    vdb = import_openvdb()
    path = _check_path(path)
    try:
        metas = vdb.readAllGridMetadata(str(path))
    except Exception as e:  # OSError, RuntimeError, ... from the C++ side
        raise CloudInverseError(f"cannot read VDB file {path}: {e}") from None
    return [(g.name, type(g).__name__) for g in metas]


def _check_path(path) -> Path:
    p = Path(os.fspath(path))
    if not p.is_file():
        raise CloudInverseError(f"VDB file not found: {p}")
    return p


def choose_grid(grids: list[tuple[str, str]], path, wanted: str | None = None) -> str:
    """Name of the grid to read: ``wanted``, else 'density', else the first float grid
    (with a VdbWarning naming it)."""
    floats = [n for n, t in grids if t in _FLOAT_GRIDS]
    if wanted is not None:
        types = dict(grids)
        if wanted not in types:
            raise CloudInverseError(f"VDB file {path} has no grid named '{wanted}' "
                                    f"(grids: {', '.join(n for n, _ in grids) or 'none'})")
        if types[wanted] not in _FLOAT_GRIDS:
            raise CloudInverseError(f"grid '{wanted}' in {path} is a {types[wanted]}, not a float grid")
        return wanted
    if not floats:
        desc = ", ".join(f"{n} ({t})" for n, t in grids) or "no grids"
        raise CloudInverseError(f"VDB file {path} has no float density grid ({desc})")
    if "density" in floats:
        return "density"
    warnings.warn(f"VDB file {Path(path).name} has no 'density' grid; using float grid "
                  f"'{floats[0]}'", VdbWarning, stacklevel=3)
    return floats[0]


def read_vdb(path: str | os.PathLike, grid: str | None = None,
             object_matrix: np.ndarray | None = None, name: str | None = None) -> Volume:
    """Read one float grid of a .vdb file into a :class:`Volume`.

    path: the .vdb file (half-float and Blosc/zip-compressed files are fine).
    grid: grid name; default 'density', else the first float grid (VdbWarning says which).
    object_matrix: (4, 4) object→world matrix (Blender ``matrix_world``) applied after
    the grid's own transform; identity when None.
    Returns density (nx, ny, nz) float32 over the active-voxel bounding box and the
    matching index→world matrix. Negative values are read as 0 (VdbWarning), as Cycles
    renders them; a level set (signed distance) is refused.
    """
    vdb = import_openvdb()
    p = _check_path(path)
    gname = choose_grid(list_grids(p), p, grid)
    try:
        g = vdb.read(str(p), gname)
    except Exception as e:
        raise CloudInverseError(f"cannot read grid '{gname}' of VDB file {p}: {e}") from None
    if str(getattr(g, "gridClass", "")).lower().replace("_", " ") == "level set":
        raise CloudInverseError(f"grid '{gname}' in VDB file {p} is a level set (signed distance to a surface), "
                                "not a density: convert it to a fog volume first (Blender: Mesh to Volume; "
                                "Houdini: VDB Convert to Fog)")
    if g.activeVoxelCount() == 0:
        raise CloudInverseError(f"grid '{gname}' in VDB file {p} is empty (no active voxels)")
    bmin, bmax = (np.array(c, dtype=np.int64) for c in g.evalActiveVoxelBoundingBox())
    shape = tuple(int(n) for n in bmax - bmin + 1)
    dtype = np.float64 if type(g).__name__ == "DoubleGrid" else np.float32
    try:
        dense = np.zeros(shape, dtype=dtype)
    except MemoryError:
        raise CloudInverseError(f"grid '{gname}' in {p} is too large to load densely: {shape}") from None
    g.copyToArray(dense, ijk=tuple(int(v) for v in bmin))
    m = _transform_matrix(g.transform) @ translation(bmin)
    if object_matrix is not None:
        m = np.asarray(object_matrix, dtype=np.float64).reshape(4, 4) @ m
    density = dense.astype(np.float32, copy=False)
    if not np.all(np.isfinite(density)):
        raise CloudInverseError(f"grid '{gname}' in {p} holds NaN or infinite values")
    neg = density < 0
    if neg.any():
        # simulation caches often carry small negatives; Cycles clamps σ·density at 0
        warnings.warn(f"grid '{gname}' in {p.name} holds {int(neg.sum())} negative values (min "
                      f"{float(density.min()):.3g}): read as 0, as Cycles renders them", VdbWarning, stacklevel=2)
        density = np.maximum(density, 0.0)
    return Volume(density=density, index_to_world=m, name=name or p.stem, grid_name=gname)


def write_vdb(volume: Volume, path: str | os.PathLike, grid_name: str = "density",
              half_float: bool = False, tolerance: float = 0.0) -> Path:
    """Write a Volume as a single fog-volume float grid that Blender loads.

    Voxel (i, j, k) of ``volume.density`` is written at index (i, j, k) with
    ``volume.index_to_world`` as the grid transform (so load the file with an
    identity object matrix to get the same world placement).  Values within
    ``tolerance`` of 0 are left inactive (sparse file).  Returns the path.
    """
    vdb = import_openvdb()
    m = np.asarray(volume.index_to_world, dtype=np.float64)
    if not np.allclose(m[3], [0, 0, 0, 1]) or abs(np.linalg.det(m[:3, :3])) < 1e-30:
        raise CloudInverseError("volume transform must be an invertible affine matrix to write a VDB")
    p = Path(os.fspath(path))
    p.parent.mkdir(parents=True, exist_ok=True)
    g = vdb.FloatGrid()
    g.copyFromArray(np.ascontiguousarray(volume.density, dtype=np.float32), tolerance=float(tolerance))
    g.transform = vdb.createLinearTransform(m.T.tolist())  # OpenVDB: row vectors, translation last row
    g.name = grid_name
    grid_class = getattr(vdb, "GridClass", None)
    g.gridClass = getattr(grid_class, "FOG_VOLUME", "fog volume")
    g.saveFloatAsHalf = bool(half_float)
    try:
        vdb.write(str(p), [g])
    except Exception as e:
        raise CloudInverseError(f"cannot write VDB file {p}: {e}") from None
    return p
