"""Stored high-sample Mitsuba references, so CI compares against a low-noise
reference without paying for it every run.

A reference is keyed by everything it depends on (volume content, camera, sun,
medium parameters, orders, Mitsuba version, this harness's version); a test that
finds a stale or missing file renders live at its own (smaller) sample count
instead. Regenerate with::

    .venv/bin/python -m tests.reference.golden            # writes tests/reference/data/*.npz

(about 10 min on 2 busy cores for the CI case at 1024 spp).
"""
from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import blob, mitsuba_ref as mr

DATA = Path(__file__).resolve().parent / "data"
HARNESS_VERSION = 1

#: the CI case: blob n=48 at 96×72; σ_t and g sit on nodes of an 11×11 (σ, g)
#: grid with sigma_max = 16 (σ = 6.4 is node 4, g = 0.63 node 7); k_max = 32 as
#: the precompute's default
CI_CASE = dict(name="blob48_96x72", n=48, width=96, height=72, seed=0,
               sigma_t=6.4, g=0.63, albedo=0.9, orders=[1, 2, 3, 4, [5, 32], [1, 32]],
               spp=1024, tau_spp=2048)


def scene_for(case: dict):
    return blob.blob_scene(n=case["n"], width=case["width"], height=case["height"], seed=case["seed"])


def key_for(case: dict) -> str:
    import mitsuba
    sc = scene_for(case)
    cam = sc.camera
    d = {"volume": sc.volume.content_hash(), "camera": np.round(cam.camera_to_world, 9).tolist(),
         "view_plane": list(cam.view_plane()), "wh": [cam.width, cam.height],
         "sun": np.round(sc.sun.direction, 9).tolist(),
         "case": {k: case[k] for k in ("sigma_t", "g", "albedo", "orders", "spp", "tau_spp")},
         "mitsuba": mitsuba.__version__, "harness": HARNESS_VERSION}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def _order_key(o):
    return o if isinstance(o, int) else tuple(o)


def render_case(case: dict, spp: int | None = None, tau_spp: int | None = None, seed: int = 1000) -> dict:
    """Live Mitsuba reference: {'tau': (mean, stderr), order: (mean, stderr)}."""
    sc = scene_for(case)
    spp = spp or case["spp"]
    tau_spp = tau_spp or case["tau_spp"]
    tau = mr.transmittance(sc, case["sigma_t"], spp=tau_spp, seed=seed + 7919)
    out = {"tau": (tau, np.sqrt(np.maximum(tau * (1 - tau), 0.0) / tau_spp))}
    out.update(mr.order_images(sc, case["sigma_t"], case["albedo"], case["g"],
                               orders=[_order_key(o) for o in case["orders"]], spp=spp, seed=seed))
    return out


def _name(o) -> str:
    return "tau" if o == "tau" else (f"o{o}" if isinstance(o, int) else f"o{o[0]}_{o[1]}")


def save(case: dict, ref: dict, path: Path) -> None:
    arrays = {}
    for o, (m, e) in ref.items():
        arrays[_name(o) + "_mean"] = m.astype(np.float32)
        arrays[_name(o) + "_err"] = e.astype(np.float32)
    arrays["key"] = np.array(key_for(case))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def load(case: dict):
    """The stored reference for case, or None when missing or stale."""
    path = DATA / f"{case['name']}.npz"
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        if str(z["key"]) != key_for(case):
            return None
        out = {}
        for o in ["tau"] + [_order_key(o) for o in case["orders"]]:
            out[o] = (z[_name(o) + "_mean"].astype(np.float64), z[_name(o) + "_err"].astype(np.float64))
    return out


def main(argv=None) -> int:
    case = dict(CI_CASE)
    t = time.time()
    ref = render_case(case)
    path = DATA / f"{case['name']}.npz"
    save(case, ref, path)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB) in {time.time() - t:.0f} s, key {key_for(case)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
