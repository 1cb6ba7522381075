"""The render-back experiment's cases: hidden parameters drawn in Blender's own units.

A case is a cloud (a shared VDB or a procedural cumulus), a view and a sun direction,
and the values an artist would set: the Principled Volume's Density (σ_t, per density
unit per BU), Color (β, grey) and Anisotropy (g), the ambient emission (L_amb), the
sun's Strength (L_in) and Color (c_in), a haze (κ_a, per BU) and a sky. The photograph
is then made as a camera would: a Cycles render, 8-bit sRGB, sometimes JPEG.

Every draw comes from ``np.random.default_rng([seed, index])``: case i of a seed is
the same whatever the number of cases asked for.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ...core.params import Params

WDAS = "vdb:volumes/wdas_cloud_sixteenth.vdb"

#: the clouds the cases cycle through: the shared Disney cloud and procedural cumuli
#: of three grid sizes (their own seed per case)
VOLUMES = ("procedural:96x61x96", WDAS, "procedural:128x80x128", "procedural:64x40x64")

#: daylight skies: the project's gradient and the clear sky of three shared photographs
#: (crops of their upper sky, filled where clouds were; see core/photo/benchmark)
DAY_SKIES = ("synthetic", "malpensa", "maskonaive", "ryfjallet")

DAY_SUN = (1.0, 0.97, 0.92)
SUNSET_SUN = (1.0, 0.55, 0.28)


@dataclass(frozen=True)
class PhotoCase:
    """One hidden-parameter photograph.

    volume         "vdb:<path under the shared data>" or "procedural:<nx>x<ny>x<nz>:<seed>"
    sun_azimuth    degrees from the camera side (0 behind the camera, 180 behind the cloud)
    sun_elevation, view_elevation  degrees
    L_in, c_in     sun Strength (W/m²) and Color (linear, max 1)
    g, beta        Anisotropy, albedo (Principled Volume Color, grey)
    sigma_frac     Density as a fraction of the top of the search's σ_t range (the value
                   that takes the densest straight path through the grid to optical depth 40)
    ambient        ambient radiance of an optically thick cloud as a fraction of L_in/π
                   (0: none); L_amb = ambient·L_in·σ_t/π
    haze           transmittance of the haze between camera and cloud centre (1: none);
                   κ_a = −ln(haze)/distance × HAZE_TINT
    sky            "synthetic", a DAY_SKIES photo name, or "sunset"
    jpeg           JPEG quality of the photograph (0: PNG)
    """
    name: str
    volume: str
    sun_azimuth: float
    sun_elevation: float
    view_elevation: float
    L_in: float
    c_in: tuple
    g: float
    beta: float
    sigma_frac: float
    ambient: float
    haze: float
    sky: str
    jpeg: int
    width: int = 320
    height: int = 240

    def to_dict(self) -> dict:
        return asdict(self)

    def params(self, sigma_hi: float, distance: float) -> Params:
        """The case's hidden Params: σ_t from ``sigma_hi`` (the σ_t range's top, per
        density unit per BU), κ_a from ``distance`` (BU, camera to the cloud centre)."""
        sigma_t = self.sigma_frac * sigma_hi
        L_amb = self.ambient * self.L_in * sigma_t / np.pi
        k = -np.log(self.haze) / max(distance, 1e-6)
        return Params(L_in=self.L_in, g=self.g, sigma_t=sigma_t, beta=self.beta, L_amb=L_amb,
                      kappa_a=tuple(float(k * t) for t in HAZE_TINT), c_in=tuple(self.c_in))


#: haze extinction per channel relative to its mean: blue light scatters out more
HAZE_TINT = (0.75, 0.95, 1.3)


def draw_case(seed: int, index: int, width: int = 320, height: int = 240) -> PhotoCase:
    """Case ``index`` of ``seed``: every fifth a sunset (low orange sun, sunset sky),
    every seventh hazy, half of them with ambient, half JPEG; clouds of albedo 0.96–0.999
    (1 − 10^U(−3, −1.4)) and anisotropy 0.5–0.9, as water clouds are."""
    rng = np.random.default_rng([int(seed), int(index)])
    sunset = index % 5 == 4
    vol = VOLUMES[index % len(VOLUMES)]
    if vol.startswith("procedural"):
        vol = f"{vol}:{100 + index}"
    if sunset:
        c_in = (1.0, float(rng.uniform(0.45, 0.75)), float(rng.uniform(0.2, 0.5)))
        elev = float(rng.uniform(4.0, 12.0))
    else:
        t = float(rng.uniform(0.0, 1.0))
        c_in = tuple(float(1.0 - t * (1.0 - c)) for c in DAY_SUN)
        elev = float(rng.uniform(15.0, 50.0))
    return PhotoCase(
        name=f"case{index:02d}",
        volume=vol,
        sun_azimuth=float(rng.uniform(0.0, 160.0)),
        sun_elevation=elev,
        view_elevation=float(rng.uniform(3.0, 12.0)),
        L_in=float(rng.uniform(2.5, 8.0)),
        c_in=c_in,
        g=float(rng.uniform(0.5, 0.9)),
        beta=float(1.0 - 10.0 ** rng.uniform(-3.0, -1.4)),
        sigma_frac=float(np.exp(rng.uniform(np.log(0.05), np.log(0.5)))),
        ambient=float(rng.uniform(0.1, 0.35)) if rng.uniform() < 0.5 else 0.0,
        haze=float(rng.uniform(0.75, 0.9)) if index % 7 == 3 else 1.0,
        sky="sunset" if sunset else DAY_SKIES[int(rng.integers(len(DAY_SKIES)))],
        jpeg=int(rng.integers(85, 96)) if rng.uniform() < 0.5 else 0,
        width=width, height=height)


def draw_cases(n: int, seed: int = 0, width: int = 320, height: int = 240) -> list[PhotoCase]:
    return [draw_case(seed, i, width, height) for i in range(n)]


def case_sky(case: PhotoCase, data_dir) -> np.ndarray:
    """The case's sky (height, width, 3) float32 linear: the project's gradient, a sunset
    gradient, or a shared photograph's clear upper sky (its clouds filled by the Laplace
    fill of its clear-sky pixels, as the mask benchmark's sky-only backgrounds), smoothed."""
    import cv2
    from ...core.io.procedural import synthetic_sky
    from ...core.photo.benchmark import backgrounds
    from ...core.photo.benchmark.specs import BackgroundSpec
    h, w = case.height, case.width
    if case.sky == "synthetic":
        return synthetic_sky(h, w)
    if case.sky == "sunset":
        return backgrounds.sunset_sky(h, w)
    spec = SKY_PHOTOS[case.sky]
    bg = backgrounds.build_background(BackgroundSpec(case.sky, spec[0], spec[1], kind="sky_only"), data_dir)
    sky = cv2.resize(bg.rgb, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    # the fill keeps the faint marks of the photo's clouds: a quadratic in log radiance
    # keeps the sky's colours and gradient without them (a cloud left in the sky would
    # be a second cloud the truth does not hold)
    A = backgrounds.poly_basis(h, w, 2)
    coef, *_ = np.linalg.lstsq(A, np.log(np.maximum(sky.reshape(-1, 3), 1e-4)), rcond=None)
    return np.exp(A @ coef).reshape(h, w, 3).astype(np.float32)


#: the photographs whose upper sky the day cases use: (file under photos/, crop x0 y0 x1 y1)
SKY_PHOTOS = {
    "malpensa": ("commons_cumulonimbus_malpensa_ximonic.jpg", (0, 0, 800, 600)),
    "maskonaive": ("humus_maskonaive_negx_cumulus.jpg", (0, 0, 1600, 1200)),
    "ryfjallet": ("humus_ryfjallet_posx_cumulus.jpg", (400, 0, 2000, 1200)),
}
