"""Scene properties of the add-on (``scene.cloud_inverse``): inputs, settings, state.

Heavy data (the photo analysis, the precomputed terms, candidate images) does not live
in properties: it is kept in :data:`SESSION` (per scene name, this Blender session)
and, for the precompute, in the on-disk cache. The candidate list here holds what the
panel shows and Apply needs: rank, O and the parameters.
"""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty,
                       FloatVectorProperty, IntProperty, PointerProperty, StringProperty)

from ...core.params import Params

#: per-scene working data of this session: {"analysis", "pre", "sky", "images", "job"}
SESSION: dict = {}


def session(scene) -> dict:
    return SESSION.setdefault(scene.name_full if hasattr(scene, "name_full") else scene.name, {})


def _poll_volume(self, ob):
    return ob.type == "VOLUME"


def _poll_sun(self, ob):
    return ob.type == "LIGHT" and ob.data.type == "SUN"


def _backend_items(self, context):
    try:
        from ...core.precompute import backends
        names = backends.available()
    except Exception:  # never break the UI over a driver problem
        names = ["numpy"]
    items = [("auto", "Auto", "Best available backend")]
    for n in names:
        items.append((n, {"opencl": "OpenCL", "numpy": "NumPy"}.get(n, n), f"{n} backend"))
    return items


class CLOUDINVERSE_PG_candidate(bpy.types.PropertyGroup):
    rank: IntProperty(name="Rank", default=0)
    O: FloatProperty(name="O", description="Histogram distance to the photograph (eq. 2)", precision=4)
    L_in: FloatProperty(name="L_in", precision=4)
    g: FloatProperty(name="g", precision=4)
    sigma_t: FloatProperty(name="σ_t", precision=4)
    beta: FloatProperty(name="β", precision=4)
    L_amb: FloatProperty(name="L_amb", precision=4)
    kappa_a: FloatVectorProperty(name="κ_a", size=3, precision=4)
    c_in: FloatVectorProperty(name="c_in", size=3, subtype="COLOR", min=0.0, precision=4)
    k_max: IntProperty(name="k_max", default=1, description="Scattering orders the model included")

    def params(self) -> Params:
        return Params(L_in=self.L_in, g=self.g, sigma_t=self.sigma_t, beta=self.beta, L_amb=self.L_amb,
                      kappa_a=tuple(self.kappa_a), c_in=tuple(self.c_in))

    def set_params(self, p: Params) -> None:
        self.L_in, self.g, self.sigma_t, self.beta, self.L_amb = (float(x) for x in p.vector())
        self.kappa_a = [float(x) for x in p.kappa_a]
        self.c_in = [float(x) for x in p.c_in]


class CLOUDINVERSE_PG_settings(bpy.types.PropertyGroup):
    # -- inputs
    volume_object: PointerProperty(name="Volume", type=bpy.types.Object, poll=_poll_volume,
                                   description="The cloud's Volume object (empty: the scene's only one)")
    sun_object: PointerProperty(name="Sun", type=bpy.types.Object, poll=_poll_sun,
                                description="The sun lamp (empty: the scene's only Sun light)")
    photo: PointerProperty(name="Photo", type=bpy.types.Image, description="Photograph of real clouds")
    mask: PointerProperty(name="Sky Mask", type=bpy.types.Image,
                          description="Optional painted mask: white = sky region")
    use_crop: BoolProperty(name="Crop", default=False, description="Use only a rectangle of the photo")
    crop: FloatVectorProperty(name="Crop", size=4, default=(0.0, 0.0, 1.0, 1.0), min=0.0, max=1.0,
                              description="x0, y0, x1, y1 as fractions of the photo (y from the top)")
    horizon: FloatProperty(name="Horizon", default=-1.0, min=-1.0, max=1.0,
                           description="Horizon row as a fraction from the top (negative: automatic)")
    # -- settings
    auto_ranges: BoolProperty(name="Automatic Ranges", default=True,
                              description="Derive σ_t and κ_a ranges from the volume and camera")
    range_L_in: FloatVectorProperty(name="L_in", size=2, default=(0.0, 10.0), min=0.0)
    range_g: FloatVectorProperty(name="g", size=2, default=(0.0, 0.9), min=-0.99, max=0.99)
    range_sigma_t: FloatVectorProperty(name="σ_t", size=2, default=(0.0, 1.0), min=0.0)
    range_beta: FloatVectorProperty(name="β", size=2, default=(0.0, 1.0), min=0.0, max=1.0)
    range_L_amb: FloatVectorProperty(name="L_amb", size=2, default=(0.0, 1.0), min=0.0)
    range_kappa_a: FloatVectorProperty(name="κ_a", size=2, default=(0.0, 1.0), min=0.0)
    ga_size: IntProperty(name="Individuals", default=20, min=4, max=1000)
    ga_iterations: IntProperty(name="Max Iterations", default=100, min=1, max=100000)
    seed: IntProperty(name="Seed", default=0, min=0)
    top_k: IntProperty(name="Candidates", default=5, min=1, max=20)
    backend: EnumProperty(name="Backend", items=_backend_items)
    resolution_percent: IntProperty(name="Resolution %", default=100, min=1, max=100, subtype="PERCENTAGE",
                                    description="Precompute at this share of the render resolution")
    samples: IntProperty(name="Samples", default=0, min=0,
                         description="Multiple-scattering paths per pixel (0: the backend's automatic count)")
    n_m: IntProperty(name="Orders n_m", default=4, min=1, max=16, description="Orders stored one by one")
    k_max: IntProperty(name="Orders k_max", default=32, min=1, max=256,
                       description="Highest scattering order (Cycles volume bounces = k_max − 1)")
    # -- state
    running: BoolProperty(name="Running", default=False)
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    stage: StringProperty(name="Stage", default="")
    message: StringProperty(name="Message", default="")
    candidates: CollectionProperty(type=CLOUDINVERSE_PG_candidate)
    active_candidate: IntProperty(name="Candidate", default=0, min=0)
    c_in: FloatVectorProperty(name="c_in", size=3, subtype="COLOR", default=(1.0, 1.0, 1.0), min=0.0)
    cloud_fraction: FloatProperty(name="Cloud Fraction", default=0.0)

    def ranges(self, volume=None, camera=None):
        """core.params.Ranges from the settings (σ_t, κ_a automatic when asked)."""
        from ...core.params import Ranges, default_ranges
        r = Ranges(L_in=tuple(self.range_L_in), g=tuple(self.range_g), sigma_t=tuple(self.range_sigma_t),
                   beta=tuple(self.range_beta), L_amb=tuple(self.range_L_amb),
                   kappa_a=tuple(self.range_kappa_a), kappa_step=max(self.range_kappa_a[1], 1e-9) / 10)
        if self.auto_ranges and volume is not None:
            d = default_ranges(volume, camera)
            r.sigma_t, r.kappa_a, r.kappa_step = d.sigma_t, d.kappa_a, d.kappa_step
        for k in ("L_in", "g", "sigma_t", "beta", "L_amb", "kappa_a"):
            lo, hi = getattr(r, k)
            if not hi > lo:
                from ...core.errors import CloudInverseError
                raise CloudInverseError(f"range of {k} is empty ({lo} .. {hi}): make the maximum larger")
        return r


classes = (CLOUDINVERSE_PG_candidate, CLOUDINVERSE_PG_settings)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    bpy.types.Scene.cloud_inverse = PointerProperty(type=CLOUDINVERSE_PG_settings)


def unregister():
    if hasattr(bpy.types.Scene, "cloud_inverse"):
        del bpy.types.Scene.cloud_inverse
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
    SESSION.clear()
