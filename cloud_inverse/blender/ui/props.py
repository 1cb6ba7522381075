"""Scene properties of the add-on (``scene.cloud_inverse``): inputs, settings, candidates.

These are saved with the .blend. What lasts only for this Blender session (the photo
analysis, the precomputed terms, candidate images, the running job and its progress)
lives in :mod:`.session`; the precompute is also cached on disk. The candidate list here
holds what the panel shows and Apply needs: rank, O and the parameters.

Labels are the words an artist reads; each tooltip starts with the paper's symbol.
"""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty,
                       FloatVectorProperty, IntProperty, PointerProperty, StringProperty)

from ...core import limits
from ...core.errors import CloudInverseError
from ...core.params import Params
from .prefs import backend_items

#: tooltips of the parameters (the candidates' values and the search ranges alike)
TIPS = {
    "L_in": "L_in: the sun's strength (Sun light Strength)",
    "g": "g: forward scattering of the cloud's phase function, −1..1 (Principled Volume Anisotropy)",
    "sigma_t": "σ_t: extinction per BU at grid density 1 (Principled Volume Density)",
    "beta": "β: share of the light a droplet scatters rather than absorbs (Principled Volume Color, grey)",
    "L_amb": "L_amb: ambient sky light the cloud glows with, per unit density (Emission Strength)",
    "kappa_a": "κ_a: atmospheric extinction between the camera and the cloud, per BU (R, G, B)",
    "c_in": "c_in: colour of the sunlight and the ambient light",
}
LABELS = {"L_in": "Sun Strength", "g": "Anisotropy", "sigma_t": "Density", "beta": "Albedo",
          "L_amb": "Ambient", "kappa_a": "Haze", "c_in": "Light Color"}


def _poll_volume(self, ob):
    return ob.type == "VOLUME"


def _poll_sun(self, ob):
    return ob.type == "LIGHT" and ob.data.type == "SUN"


def _value(k, **kw):
    return FloatProperty(name=LABELS[k], description=TIPS[k], precision=4, **kw)


def _range(k, **kw):
    return FloatVectorProperty(name=LABELS[k], size=2, description="Search range of " + TIPS[k], **kw)


class CLOUDINVERSE_PG_candidate(bpy.types.PropertyGroup):
    rank: IntProperty(name="Rank", default=0)
    O: FloatProperty(name="Difference", precision=4,
                     description="O: how far the candidate's image is from the photograph (histogram "
                                 "distance, paper eq. 2); lower is better")
    L_in: _value("L_in")
    g: _value("g")
    sigma_t: _value("sigma_t")
    beta: _value("beta")
    L_amb: _value("L_amb")
    kappa_a: FloatVectorProperty(name=LABELS["kappa_a"], size=3, precision=4, description=TIPS["kappa_a"])
    c_in: FloatVectorProperty(name=LABELS["c_in"], size=3, subtype="COLOR", min=0.0, precision=4,
                              description=TIPS["c_in"])
    k_max: IntProperty(name="Scattering Orders", default=1,
                       description="k_max: scattering orders the model included (Cycles volume bounces + 1)")
    prior: FloatProperty(name="Unlike a Cloud", precision=2, min=0.0, max=1.0,
                         description="P: how far Albedo and Anisotropy are from a real water cloud's (0: albedo "
                                     "≥ 0.97, anisotropy 0.6–0.9; towards 1: absorbing or isotropic). With Plausible "
                                     "Clouds the list is ranked by Difference + 0.02 × this")
    structure: FloatProperty(name="Structure Difference", precision=3, default=-1.0, min=-1.0,
                             description="D: how far the candidate's structure is from the photograph's cloud "
                                         "(local contrast, edge-to-interior brightness, lit against shadowed "
                                         "parts; core/model/structure.py), which the histogram Difference "
                                         "ignores; lower is better; −1: not measured")
    refined: BoolProperty(name="Refined", default=False,
                          description="Refine Best made this candidate's preview and Difference from its own "
                                      "quieter precompute: what Cycles renders, a Difference not comparable "
                                      "to the other candidates' (theirs are from the grainier full one)")

    def params(self) -> Params:
        return Params(L_in=self.L_in, g=self.g, sigma_t=self.sigma_t, beta=self.beta, L_amb=self.L_amb,
                      kappa_a=tuple(self.kappa_a), c_in=tuple(self.c_in))

    def set_params(self, p: Params) -> None:
        self.L_in, self.g, self.sigma_t, self.beta, self.L_amb = (float(x) for x in p.vector())
        self.kappa_a = [float(x) for x in p.kappa_a]
        self.c_in = [float(x) for x in p.c_in]


class CLOUDINVERSE_PG_key(bpy.types.PropertyGroup):
    """A key of a sunset sequence (issue 14): a frame and its photograph; after Estimate
    Sequence, the set chosen for it (ui/sequence_ops.py)."""
    frame: IntProperty(name="Frame", description="The scene frame of this key (the sun as animated there)")
    photo: PointerProperty(name="Photo", type=bpy.types.Image, description="The photograph of this key")
    use_sun: BoolProperty(name="Given Sun", default=False,
                          description="Give this key's sun direction: Estimate Sequence keys the sun lamp's "
                                      "rotation to it at the key's frame (off: the lamp as animated)")
    sun_azimuth: FloatProperty(name="Azimuth", default=180.0, min=-360.0, max=360.0, precision=1,
                               description="Where the light comes from: degrees clockwise from +Y towards +X")
    sun_elevation: FloatProperty(name="Elevation", default=30.0, min=-90.0, max=90.0, precision=1,
                                 description="Where the light comes from: degrees above the XY plane")
    status: StringProperty(name="Status", description="'' (not estimated), 'ok' or 'failed'")
    reason: StringProperty(name="Reason", description="Why this set was chosen, or why the key failed")
    best_O: FloatProperty(name="Own Best", precision=4, description="O of this key's own best candidate")
    chosen: PointerProperty(type=CLOUDINVERSE_PG_candidate)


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
    mask_method: EnumProperty(
        name="Cloud Mask", default="sky_model",
        items=(("sky_model", "Sky Model", "Cloud where the photo departs from a smooth model of the clear sky: "
                "finds dark shadowed cloud, leaves pale towers and snow out, recognises overcast and clear skies"),
               ("chroma", "Chroma (paper)", "The paper's classifier: sky is saturated blue, cloud is low-chroma")),
        description="How the photograph's cloud pixels are found (a painted Sky Mask, crop and horizon still "
                    "bound the sky)")
    # -- search settings
    auto_ranges: BoolProperty(name="Automatic Ranges", default=True,
                              description="Derive the Density (σ_t) and Haze (κ_a) ranges from the volume and camera")
    range_L_in: _range("L_in", default=(0.0, 10.0), min=0.0)
    range_g: _range("g", default=(0.0, 0.9), min=-0.99, max=0.99)
    range_sigma_t: _range("sigma_t", default=(0.0, 1.0), min=0.0)
    range_beta: _range("beta", default=(0.0, 1.0), min=0.0, max=1.0)
    range_L_amb: _range("L_amb", default=(0.0, 1.0), min=0.0)
    range_kappa_a: _range("kappa_a", default=(0.0, 1.0), min=0.0)
    ga_size: IntProperty(name="Population", default=20, min=limits.POPULATION[0], max=limits.POPULATION[1],
                         description="Parameter sets the genetic search keeps per generation")
    ga_iterations: IntProperty(name="Generations", default=100, min=limits.GENERATIONS[0],
                               max=limits.GENERATIONS[1],
                               description="Most generations the genetic search runs")
    seed: IntProperty(name="Seed", default=0, min=limits.SEED[0], max=limits.SEED[1],
                      description="Random seed of the search and the precompute")
    top_k: IntProperty(name="Candidates", default=5, min=limits.TOP_K[0], max=limits.TOP_K[1], soft_max=20,
                       description="How many distinct parameter sets to keep")
    plausible: BoolProperty(
        name="Plausible Clouds", default=True,
        description="Between candidates the photo's histogram can hardly tell apart, prefer cloud-like ones: "
                    "albedo near 1 and forward scattering (Anisotropy 0.6–0.9), as real water clouds have, "
                    "so the cloud still looks right when the sun or camera moves; keeps the sun's colour no "
                    "bluer than white (a thin cloud's brightest pixels are partly blue sky); also spreads the "
                    "candidates over distinct looks. Gives up at most 0.02 of the Difference. Off: the histogram alone")
    light: EnumProperty(
        name="Light Colour",
        items=[("best", "Best of Two", "Each candidate gets its own light colour, the better fit of two: the "
                "photo's brightest cloud pixels less the sky that candidate shows through them, or the colour "
                "that gives the candidate the photo's mean cloud colour in each channel. Thin, backlit and "
                "sunset clouds are not lit by the colour of the sky behind them"),
               ("sky_corrected", "Brightest Pixels", "Each candidate's own colour from the photo's brightest "
                "cloud pixels less the sky it shows through them: half the search time of Best of Two, "
                "worse on thin sunset clouds"),
               ("histogram", "Histogram Means", "Each candidate's own colour that gives it the photo's mean "
                "cloud colour in each channel"),
               ("photo", "Photo's Colour", "The photo's brightest cloud colour, as it is, for every candidate "
                "(the paper's rule)")],
        default="best",
        description="How the sun's colour is found for each candidate")
    starts: IntProperty(name="Search Starts", default=2, min=limits.STARTS[0], max=limits.STARTS[1],
                        description="Independent runs of the search, each with the whole budget, into one list "
                                    "of candidates: more find the best match more reliably, each costs "
                                    "another search")
    first_look: BoolProperty(
        name="Quick First Candidates", default=True,
        description="When the scene's precompute is not cached yet, show first candidates from a quick, "
                    "coarser precompute within seconds; they are replaced when the full one is done. "
                    "Cancel then leaves the scene as it was")
    refine: BoolProperty(
        name="Refine Best", default=True,
        description="After the search, precompute the best candidate's own few density and anisotropy "
                    "values again with all the paths, and polish it there: its preview is what Cycles "
                    "renders, without the grain of the full precompute (dense clouds most). About one more "
                    "precompute's time when not cached; the other candidates are shown as found")
    backend: EnumProperty(name="Backend", items=backend_items,
                          description="Where the precompute runs (Auto: as the add-on preferences say)")
    resolution_percent: IntProperty(name="Resolution %", default=100, min=limits.RESOLUTION_PERCENT[0],
                                    max=limits.RESOLUTION_PERCENT[1], subtype="PERCENTAGE",
                                    description="Precompute at this share of the render resolution")
    samples: IntProperty(name="Samples", default=0, min=0, max=limits.SPP[1],
                         description="Multiple-scattering paths per pixel (0: the backend's automatic count)")
    path_factor: IntProperty(name="Path Factor", default=1, min=limits.PATH_FACTOR[0], max=limits.PATH_FACTOR[1],
                             description="Walk this many times the precompute's paths: less Monte Carlo "
                                         "noise in the model, at that many times the precompute's time")
    n_m: IntProperty(name="Stored Orders", default=4, min=1, max=16,
                     description="n_m: scattering orders the precompute stores one by one (the rest as one tail)")
    k_max: IntProperty(name="Scattering Orders", default=32, min=limits.K_MAX[0], max=limits.K_MAX[1],
                       description="k_max: highest scattering order (Cycles volume bounces = k_max − 1)")
    # -- Apply
    composite: BoolProperty(
        name="Composite into Photo", default=False,
        description="Apply also sets up the compositor so that renders (F12, any resolution) show the photograph "
                    "with its own clouds removed and this cloud in front of its sky, behind its ground "
                    "(Film > Transparent is turned on); unchecked, the next Apply takes the setup out again")
    # -- a keyed sequence (ui/sequence_ops.py)
    keys: CollectionProperty(type=CLOUDINVERSE_PG_key)
    active_key: IntProperty(name="Key", default=0, min=0)
    margin: FloatProperty(name="O Margin", default=0.02, min=0.0, max=2.0, precision=3,
                          description="The Difference each key may give up against its own best so that the "
                                      "sequence's Density, Albedo and Anisotropy vary least from key to key")
    interpolation: EnumProperty(name="Interpolation", default="bezier",
                                items=(("bezier", "Bézier", "Blender's default: eases in and out of each key"),
                                       ("linear", "Linear", "Straight lines between the keys")),
                                description="How Apply Sequence's keyframes interpolate")
    # -- results
    candidates: CollectionProperty(type=CLOUDINVERSE_PG_candidate)
    active_candidate: IntProperty(name="Candidate", default=0, min=0)
    c_in: FloatVectorProperty(name="Light Color", size=3, subtype="COLOR", default=(1.0, 1.0, 1.0), min=0.0,
                              description="c_in: colour of the light, measured in the photograph")
    cloud_fraction: FloatProperty(name="Cloud Fraction", default=0.0,
                                  description="Share of the photograph the clouds cover")

    def ranges(self, volume=None, camera=None):
        """core.params.Ranges from the settings (σ_t, κ_a automatic when asked)."""
        from ...core.params import KAPPA_STEPS, Ranges, default_ranges
        r = Ranges(L_in=tuple(self.range_L_in), g=tuple(self.range_g), sigma_t=tuple(self.range_sigma_t),
                   beta=tuple(self.range_beta), L_amb=tuple(self.range_L_amb),
                   kappa_a=tuple(self.range_kappa_a), kappa_step=max(self.range_kappa_a[1], 1e-9) / KAPPA_STEPS)
        if self.auto_ranges and volume is not None:
            d = default_ranges(volume, camera)
            r.sigma_t, r.kappa_a, r.kappa_step = d.sigma_t, d.kappa_a, d.kappa_step
        for k in ("L_in", "g", "sigma_t", "beta", "L_amb", "kappa_a"):
            lo, hi = getattr(r, k)
            if not hi > lo:
                raise CloudInverseError(f"range of {LABELS[k]} ({k}) is empty ({lo} .. {hi}): make the maximum larger")
        return r

    def active(self):
        """The candidate selected in the list, or None."""
        i = self.active_candidate
        return self.candidates[i] if 0 <= i < len(self.candidates) else None


classes = (CLOUDINVERSE_PG_candidate, CLOUDINVERSE_PG_key, CLOUDINVERSE_PG_settings)

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()
    bpy.types.Scene.cloud_inverse = PointerProperty(type=CLOUDINVERSE_PG_settings)


def unregister():
    if hasattr(bpy.types.Scene, "cloud_inverse"):
        del bpy.types.Scene.cloud_inverse
    _unregister_classes()
