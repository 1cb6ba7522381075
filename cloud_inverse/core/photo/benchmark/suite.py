"""The benchmark's 39 images: the backgrounds (crops of the shared photographs), the
image definitions (22 cloud composites, 7 with ground objects, 6 overcast, 4 clear),
and building them."""
from __future__ import annotations

from .backgrounds import build_background
from .composite import make_image
from .specs import BackgroundSpec, BenchImage, ImageSpec, ObjectSpec, Placement

P = Placement
O = ObjectSpec

#: backgrounds: crops (4:3) of the shared photographs
BACKGROUNDS: tuple[BackgroundSpec, ...] = (
    BackgroundSpec("malpensa", "commons_cumulonimbus_malpensa_ximonic.jpg", (66, 0, 1133, 800)),
    BackgroundSpec("malpensa_sky", "commons_cumulonimbus_malpensa_ximonic.jpg", (0, 0, 800, 600), kind="sky_only"),
    BackgroundSpec("nissi_x", "humus_nissibeach2_negx_cumulus.jpg", (0, 300, 2048, 1836)),
    BackgroundSpec("nissi_z", "humus_nissibeach2_negz_cumulus.jpg", (0, 300, 2048, 1836)),
    BackgroundSpec("ryfjallet", "humus_ryfjallet_posx_cumulus.jpg", (0, 160, 2048, 1696)),
    BackgroundSpec("rhodes", "polyhaven_rhodes_memorial_negz_cumulus.png", (0, 0, 512, 384)),
    BackgroundSpec("maskonaive", "humus_maskonaive_negx_cumulus.jpg", (0, 200, 2048, 1736)),
    BackgroundSpec("nissi_x_grey", "humus_nissibeach2_negx_cumulus.jpg", (0, 300, 2048, 1836),
                   kind="overcast_grey", seed=1),
    BackgroundSpec("malpensa_grey", "commons_cumulonimbus_malpensa_ximonic.jpg", (66, 0, 1133, 800),
                   kind="overcast_grey", seed=2),
    BackgroundSpec("maskonaive_grey", "humus_maskonaive_negx_cumulus.jpg", (0, 200, 2048, 1736),
                   kind="overcast_grey", seed=3),
    BackgroundSpec("nissi_z_sunset", "humus_nissibeach2_negz_cumulus.jpg", (0, 300, 2048, 1836), kind="sunset"),
    BackgroundSpec("heroes_a", "humus_heroessquare_posx_overcast.jpg", (0, 300, 2048, 1836), kind="overcast_photo"),
    BackgroundSpec("heroes_b", "humus_heroessquare_posx_overcast.jpg", (300, 500, 1500, 1400),
                   kind="overcast_photo"),
)


def default_suite() -> tuple[ImageSpec, ...]:
    """The benchmark: 22 cloud composites, 7 with ground objects, 6 overcast, 4 clear."""
    return (
        # the side-lit Disney cloud on a plain blue sky (64 spp, and denoised)
        ImageSpec("side_lit_plain", "cloud", "malpensa_sky", (P("wdas_side_day", 0.7, 0.5, 0.85, 0.9),), seed=1),
        ImageSpec("side_lit_plain_dn", "cloud", "malpensa_sky", (P("wdas_side_day_dn", 0.7, 0.5, 0.85, 0.9),),
                  seed=2),
        ImageSpec("side_lit_malpensa", "cloud", "malpensa", (P("wdas_side_day", 0.55, 0.4, 0.7, 0.85),), seed=3),
        ImageSpec("front_amb_nissi", "cloud", "nissi_x", (P("wdas_front_day_amb", 0.6, 0.55, 0.45, 0.9),), seed=4),
        ImageSpec("back_nissi_z", "cloud", "nissi_z", (P("wdas_back_day", 0.55, 0.45, 0.42, 0.95),), seed=5),
        ImageSpec("side_sunset_sky", "cloud", "nissi_z_sunset", (P("wdas_side_sunset_amb", 0.6, 0.5, 0.4, 0.9),),
                  seed=6),
        ImageSpec("thin_ryfjallet", "cloud", "ryfjallet", (P("wdas_front_thin", 0.6, 0.6, 0.45, 0.8),), seed=7),
        ImageSpec("cu48_thin_rhodes", "cloud", "rhodes", (P("cu48_front_thin", 0.45, 0.65, 0.5, 0.85),), seed=8),
        ImageSpec("cu96_side_maskonaive", "cloud", "maskonaive", (P("cu96_side_dense", 0.5, 0.5, 0.5, 0.9),),
                  seed=9),
        ImageSpec("cu96_back_sunset", "cloud", "nissi_z_sunset", (P("cu96_back_sunset", 0.55, 0.45, 0.42, 0.9),),
                  seed=10),
        ImageSpec("cu128_front_malpensa", "cloud", "malpensa", (P("cu128_front_day", 0.5, 0.6, 0.65, 0.95),),
                  seed=11),
        ImageSpec("cu64_side_amb_nissi", "cloud", "nissi_x", (P("cu64_side_amb", 0.45, 0.4, 0.45, 0.85),),
                  seed=12),
        ImageSpec("cu64_sunset_nissi_z", "cloud", "nissi_z", (P("cu64_front_sunset", 0.5, 0.5, 0.45, 0.85),),
                  seed=13),
        ImageSpec("two_layers_malpensa", "cloud", "malpensa",
                  (P("cu64_side_amb", 0.35, 0.25, 0.45, 0.8), P("wdas_front_day_amb", 0.45, 0.7, 0.72, 0.9)),
                  seed=14),
        ImageSpec("two_layers_ryfjallet", "cloud", "ryfjallet",
                  (P("cu96_side_dense", 0.4, 0.3, 0.4, 0.9, flip=True), P("wdas_back_day", 0.45, 0.72, 0.48, 0.85)),
                  seed=15),
        ImageSpec("occluded_nissi_x", "cloud", "nissi_x", (P("wdas_side_day", 0.7, 0.5, 0.62, 0.85),), seed=16),
        ImageSpec("side_dark_rhodes", "cloud", "rhodes", (P("cu96_side_dense", 0.55, 0.6, 0.6, 0.7),), seed=17),
        ImageSpec("back_malpensa_sky", "cloud", "malpensa_sky", (P("wdas_back_day", 0.65, 0.45, 0.8, 0.9),),
                  seed=18),
        # the shadowed side lit by the blue sky (bluish ambient under a white sun), as in photographs
        ImageSpec("skyamb_side_nissi_x", "cloud", "nissi_x", (P("wdas_side_skyamb", 0.6, 0.45, 0.5, 0.9),),
                  seed=19),
        ImageSpec("skyamb_back_malpensa", "cloud", "malpensa", (P("cu64_back_skyamb", 0.5, 0.55, 0.6, 0.9),),
                  seed=20),
        # a bank of side-lit cumuli filling the middle rows, their shadowed sides lit by the blue
        # sky: on a plain sky, and on a grey-blue one as bright as those sides (a known failure:
        # the sides are seeds, smooth and brighter than the sky above, as a hazy sky low down is)
        ImageSpec("bank_skyamb_malpensa_sky", "cloud", "malpensa_sky",
                  (P("cu96_side_skyamb", 0.45, 0.15, 0.8, 0.95), P("cu96_side_skyamb", 0.45, 0.45, 0.85, 0.95, flip=True),
                   P("cu96_side_skyamb", 0.45, 0.72, 0.8, 0.95), P("cu96_side_skyamb", 0.4, 0.92, 0.85, 0.95, flip=True)),
                  seed=28),
        ImageSpec("bank_skyamb_nissi_z", "cloud", "nissi_z",
                  (P("cu96_side_skyamb", 0.45, 0.15, 0.42, 0.95), P("cu96_side_skyamb", 0.45, 0.45, 0.45, 0.95, flip=True),
                   P("cu96_side_skyamb", 0.45, 0.72, 0.42, 0.95), P("cu96_side_skyamb", 0.4, 0.92, 0.45, 0.95, flip=True)),
                  seed=29),
        # ground objects reaching into the sky
        ImageSpec("tower_nissi_x", "ground_object", "nissi_x", (P("wdas_front_day_amb", 0.5, 0.35, 0.45, 0.9),),
                  (O("tower", 0.75, 0.05, 0.55, 1),), seed=21),
        ImageSpec("tower_side_malpensa", "ground_object", "malpensa", (P("wdas_side_day", 0.5, 0.55, 0.65, 0.85),),
                  (O("tower", 0.3, 0.045, 0.7, 2),), seed=22),
        ImageSpec("snow_ryfjallet", "ground_object", "ryfjallet", (P("cu128_front_day", 0.45, 0.35, 0.4, 0.9),),
                  (O("snow", 0.7, 0.5, 0.35, 3),), seed=23),
        ImageSpec("snow_nissi_z", "ground_object", "nissi_z", (P("cu64_side_amb", 0.4, 0.6, 0.35, 0.85),),
                  (O("snow", 0.35, 0.6, 0.3, 4),), seed=24),
        ImageSpec("roofs_nissi_x", "ground_object", "nissi_x", (P("cu96_side_dense", 0.45, 0.5, 0.4, 0.9),),
                  (O("roofs", 0.5, 0.8, 0.15, 5),), seed=25),
        ImageSpec("roofs_tower_maskonaive", "ground_object", "maskonaive",
                  (P("wdas_front_day_amb", 0.5, 0.45, 0.45, 0.9),),
                  (O("roofs", 0.3, 0.4, 0.12, 6), O("tower", 0.8, 0.05, 0.6, 7)), seed=26),
        ImageSpec("tower_sunset", "ground_object", "nissi_z_sunset", (P("cu96_back_sunset", 0.45, 0.35, 0.45, 0.9),),
                  (O("tower", 0.7, 0.06, 0.6, 8),), seed=27),
        # overcast
        ImageSpec("heroes_overcast_a", "overcast", "heroes_a", seed=31),
        ImageSpec("heroes_overcast_b", "overcast", "heroes_b", seed=32),
        ImageSpec("grey_pond_nissi", "overcast", "nissi_x_grey", seed=33),
        ImageSpec("grey_malpensa", "overcast", "malpensa_grey", seed=34),
        ImageSpec("grey_maskonaive", "overcast", "maskonaive_grey", seed=35),
        ImageSpec("grey_layers_nissi", "overcast", "nissi_x_grey",
                  (P("wdas_front_day_amb", 0.6, 0.5, 0.45, 0.5),), grey_layers=True, seed=36),
        # clear skies (no cloud)
        ImageSpec("clear_malpensa", "clear", "malpensa", seed=41),
        ImageSpec("clear_nissi_z", "clear", "nissi_z", seed=42),
        ImageSpec("clear_ryfjallet_snow", "clear", "ryfjallet", (), (O("snow", 0.4, 0.5, 0.3, 9),), seed=43),
        ImageSpec("clear_rhodes_tower", "clear", "rhodes", (), (O("tower", 0.5, 0.06, 0.6, 10),), seed=44),
    )


def build_suite(layers: dict, data_dir, specs=None, log=None) -> list[BenchImage]:
    """All images of ``specs`` (default_suite), backgrounds built once each."""
    specs = default_suite() if specs is None else specs
    bgs_by_name = {b.name: b for b in BACKGROUNDS}
    cache: dict = {}
    out = []
    for s in specs:
        if s.background not in cache:
            cache[s.background] = build_background(bgs_by_name[s.background], data_dir)
        out.append(make_image(s, layers, cache, data_dir))
        if log:
            log(f"built {s.name}")
    return out


def layer_names(specs=None) -> list[str]:
    specs = default_suite() if specs is None else specs
    return sorted({p.layer for s in specs for p in s.layers})
