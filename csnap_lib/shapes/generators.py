"""The six category generators and their parameter spaces (notebook ``02``).

One generator per NOCS category (ids from ``geometry.CLASS_NAMES``) turns a parameter dict into named parts
in its own units; :func:`csnap_lib.shapes.build_shape` then canonicalises them. The parameters of an
instance come from :func:`sample_params`, seeded by ``(class_id, seed, GENERATOR_VERSION)`` only.

=========  ====  =================================================================================
category    id   how it is built
=========  ====  =================================================================================
bottle       1   surface of revolution of a random profile: body, shoulder, neck, cap (wine / water /
                 beer / soda styles)
bowl         2   revolved *open* profile with wall thickness, depth, roundness and flare, optional foot
camera       3   box body + lens barrel (1-3 rings) of random length/radius + grip, viewfinder, button
can          4   revolved cylinder with rims: drink can (necked top) or food tin (rolled rims, beads)
laptop       5   wedge base + lid hinged at a random opening angle (60-150 degrees), screen, keyboard
mug          6   revolved open cup with wall thickness + a swept handle on +x (breaks the symmetry)
=========  ====  =================================================================================

Class 0 gives a distractor: a box, ellipsoid, tilted torus or cylinder pile (:data:`DISTRACTOR_KINDS`).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import trimesh

from ..geometry import CLASS_NAMES, rot_x
from .ids import _check_class, _check_seed
from .meshes import _arc, _box, _cylinder, _homog, _mesh, _offset_polyline, _revolve_y, _tube

GENERATOR_VERSION = 1
"""Bumped whenever a generator changes its output; cached shape banks are keyed by it."""

DISTRACTOR_KINDS = ("box", "ellipsoid", "torus", "cylinder_pile")


# ====================================================================================== parameter spaces
# Each entry: name -> (low, high) for a float, or a tuple of strings for a style. sample_params draws
# style-specific sub-ranges inside these; build_shape accepts any value inside them (the explorer's sliders).
PARAM_SPACES: dict[int, dict[str, tuple]] = {
    1: {  # bottle (units: total height ~ 1)
        "style": ("wine", "water", "beer", "soda"),
        "body_radius": (0.09, 0.22),
        "body_height": (0.30, 0.75),
        "shoulder_height": (0.05, 0.30),
        "shoulder_roundness": (0.0, 1.0),  # 0: S-shaped slope (beer), 1: round (wine)
        "neck_radius": (0.25, 0.60),  # fraction of body_radius
        "neck_length": (0.04, 0.30),
        "cap_height": (0.025, 0.09),
        "cap_flare": (1.0, 1.35),  # cap radius / neck radius
        "waist": (0.0, 0.15),  # soda-bottle waist depth (fraction of body radius)
        "bottom_fillet": (0.05, 0.35),  # fraction of body radius
    },
    2: {  # bowl (units: rim radius = 1)
        "depth": (0.35, 1.0),
        "base_radius": (0.25, 0.65),
        "roundness": (1.0, 3.5),  # 1: conical wall, 2: elliptical, the upper end: nearly vertical wall
        "flare": (0.0, 0.25),  # outward lip at the rim
        "thickness": (0.025, 0.08),
        "foot_height": (0.0, 0.08),
    },
    3: {  # camera (units: body width = 1)
        "style": ("dslr", "mirrorless", "compact"),
        "body_height": (0.50, 0.80),
        "body_depth": (0.22, 0.55),
        "lens_radius": (0.12, 0.34),
        "lens_length": (0.05, 0.80),
        "lens_rings": (1.0, 3.0),
        "lens_offset_x": (-0.12, 0.12),
        "grip_width": (0.0, 0.28),
        "grip_depth": (0.0, 0.30),
        "viewfinder_height": (0.0, 0.28),
        "viewfinder_width": (0.15, 0.45),
    },
    4: {  # can (units: radius = 1)
        "style": ("drink", "food"),
        "aspect": (1.2, 2.0),  # height / diameter
        "neck_height": (0.0, 0.35),
        "neck_radius": (0.75, 1.0),
        "rim_height": (0.04, 0.14),
        "rim_width": (0.0, 0.07),  # how far the rolled rims stand out (food tins)
        "beads": (0.0, 5.0),
        "bead_depth": (0.0, 0.035),
        "lid_depth": (0.02, 0.10),
        "dome_depth": (0.0, 0.25),
    },
    5: {  # laptop (units: width = 1)
        "depth": (0.60, 0.78),
        "base_front": (0.012, 0.035),
        "base_back": (0.02, 0.06),
        "lid_thickness": (0.008, 0.03),
        "lid_depth": (0.92, 1.0),  # fraction of the base depth
        "opening_deg": (60.0, 150.0),
        "bezel": (0.02, 0.07),
        "hinge_radius": (0.0, 0.02),
    },
    6: {  # mug (units: radius = 1)
        "height": (1.8, 3.0),  # height / diameter is half of this: about as tall as wide with the handle
        "taper": (0.82, 1.18),  # top radius / bottom radius
        "bulge": (-0.08, 0.15),  # radius added (removed) half-way up: barrel (waisted) mugs
        "thickness": (0.05, 0.12),
        "bottom_thickness": (0.06, 0.18),
        "handle_top": (0.72, 0.92),  # attach heights, fractions of the height
        "handle_bottom": (0.12, 0.40),
        "handle_reach": (0.30, 0.75),
        "handle_squareness": (2.0, 5.0),
        "handle_skew": (-0.35, 0.35),
        "handle_width": (0.07, 0.16),  # in-plane half-width of the handle section
        "handle_depth": (0.07, 0.22),  # half-width along z
    },
    0: {  # distractors
        "kind": DISTRACTOR_KINDS,
        "a": (0.3, 1.0),
        "b": (0.3, 1.0),
        "c": (0.3, 1.0),
        "count": (2.0, 4.0),
    },
}

STYLE_RANGES = {  # class -> style -> parameter -> the range sample_params draws from for that style
    1: {
        "wine": dict(body_radius=(0.11, 0.14), body_height=(0.52, 0.62), shoulder_height=(0.09, 0.14),
                     shoulder_roundness=(0.7, 1.0), neck_radius=(0.28, 0.36), neck_length=(0.18, 0.28),
                     cap_height=(0.05, 0.09), cap_flare=(1.0, 1.1), waist=(0.0, 0.0), bottom_fillet=(0.05, 0.15)),
        "water": dict(body_radius=(0.15, 0.21), body_height=(0.55, 0.72), shoulder_height=(0.10, 0.20),
                      shoulder_roundness=(0.2, 0.8), neck_radius=(0.28, 0.40), neck_length=(0.04, 0.08),
                      cap_height=(0.04, 0.07), cap_flare=(1.15, 1.35), waist=(0.0, 0.08), bottom_fillet=(0.15, 0.35)),
        "beer": dict(body_radius=(0.11, 0.14), body_height=(0.42, 0.55), shoulder_height=(0.17, 0.28),
                     shoulder_roundness=(0.0, 0.4), neck_radius=(0.30, 0.40), neck_length=(0.10, 0.18),
                     cap_height=(0.025, 0.04), cap_flare=(1.1, 1.25), waist=(0.0, 0.0), bottom_fillet=(0.05, 0.15)),
        "soda": dict(body_radius=(0.14, 0.19), body_height=(0.58, 0.72), shoulder_height=(0.12, 0.20),
                     shoulder_roundness=(0.3, 0.7), neck_radius=(0.32, 0.42), neck_length=(0.04, 0.07),
                     cap_height=(0.04, 0.06), cap_flare=(1.15, 1.3), waist=(0.06, 0.15), bottom_fillet=(0.2, 0.35)),
    },
    3: {
        "dslr": dict(body_height=(0.62, 0.76), body_depth=(0.42, 0.55), lens_radius=(0.24, 0.34),
                     lens_length=(0.30, 0.80), lens_rings=(2, 3), lens_offset_x=(0.0, 0.10),
                     grip_width=(0.18, 0.28), grip_depth=(0.15, 0.30), viewfinder_height=(0.12, 0.22),
                     viewfinder_width=(0.28, 0.45)),
        "mirrorless": dict(body_height=(0.55, 0.68), body_depth=(0.28, 0.40), lens_radius=(0.20, 0.30),
                           lens_length=(0.15, 0.55), lens_rings=(1, 3), lens_offset_x=(-0.05, 0.12),
                           grip_width=(0.12, 0.22), grip_depth=(0.08, 0.20), viewfinder_height=(0.0, 0.14),
                           viewfinder_width=(0.15, 0.30)),
        "compact": dict(body_height=(0.50, 0.65), body_depth=(0.22, 0.32), lens_radius=(0.12, 0.22),
                        lens_length=(0.05, 0.25), lens_rings=(1, 2), lens_offset_x=(-0.12, 0.12),
                        grip_width=(0.0, 0.12), grip_depth=(0.0, 0.08), viewfinder_height=(0.0, 0.0),
                        viewfinder_width=(0.15, 0.25)),
    },
    4: {
        "drink": dict(aspect=(1.55, 2.0), neck_height=(0.12, 0.35), neck_radius=(0.78, 0.9),
                      rim_height=(0.04, 0.08), rim_width=(0.0, 0.0), beads=(0, 0), bead_depth=(0.0, 0.0),
                      lid_depth=(0.04, 0.10), dome_depth=(0.12, 0.25)),
        "food": dict(aspect=(1.2, 1.6), neck_height=(0.0, 0.0), neck_radius=(1.0, 1.0),
                     rim_height=(0.06, 0.14), rim_width=(0.02, 0.07), beads=(0, 5), bead_depth=(0.01, 0.035),
                     lid_depth=(0.02, 0.06), dome_depth=(0.0, 0.06)),
    },
}


def param_space(class_id: int) -> dict:
    """The range of every parameter of a category: name -> (low, high) or a tuple of styles (notebook 02)."""
    return dict(PARAM_SPACES[_check_class(class_id)])


def sample_params(class_id: int, seed: int) -> dict:
    """The random parameters of instance ``seed`` of category ``class_id`` (notebook 02).

    Seeded from ``(class_id, seed, GENERATOR_VERSION)`` only, so an instance never depends on which other
    instances were generated before it. Categories with styles (bottle, camera, can) pick a style first and
    then draw each parameter uniformly inside that style's range.
    """
    class_id, seed = _check_class(class_id), _check_seed(seed)
    rng = np.random.default_rng([class_id, seed, GENERATOR_VERSION])
    space = PARAM_SPACES[class_id]
    params: dict = {}
    ranges = dict(space)
    if class_id == 0:
        params["kind"] = DISTRACTOR_KINDS[int(rng.integers(len(DISTRACTOR_KINDS)))]
    elif "style" in space:
        styles = space["style"]
        params["style"] = styles[int(rng.integers(len(styles)))]
        ranges.update(STYLE_RANGES[class_id][params["style"]])
    for name, rg in ranges.items():
        if name in ("style", "kind"):
            continue
        params[name] = float(rng.uniform(rg[0], rg[1]))
    for name in ("lens_rings", "beads", "count"):  # integer-valued parameters
        if name in params:
            params[name] = int(round(params[name]))
    return params


def _check_params(class_id: int, params: dict) -> dict:
    if not isinstance(params, dict):
        raise ValueError(f"params: expected a dict, got {type(params).__name__}")
    space = PARAM_SPACES[class_id]
    missing = [k for k in space if k not in params]
    if missing:
        raise ValueError(f"params for {CLASS_NAMES[class_id]}: missing {missing}; expected keys {list(space)}")
    out = {}
    for name, rg in space.items():
        v = params[name]
        if isinstance(rg[0], str):
            if v not in rg:
                raise ValueError(f"params[{name!r}]: expected one of {rg}, got {v!r}")
            out[name] = v
            continue
        v = float(v)
        if not np.isfinite(v) or not rg[0] - 1e-9 <= v <= rg[1] + 1e-9:
            raise ValueError(f"params[{name!r}] of {CLASS_NAMES[class_id]}: expected a number in "
                             f"[{rg[0]}, {rg[1]}], got {params[name]!r}")
        out[name] = v
    return out


# ================================================================================== the six generators
def _bottle_profile(p: dict) -> np.ndarray:
    R, rn = p["body_radius"], p["body_radius"] * p["neck_radius"]
    hb, hs, hn, hc = p["body_height"], p["shoulder_height"], p["neck_length"], p["cap_height"]
    f = p["bottom_fillet"] * R
    prof = [(0.0, 0.0)]
    prof += list(_arc((R - f, f), f, -np.pi / 2, 0.0, 4))  # rounded bottom edge
    yb = np.linspace(f, hb, 7)[1:]  # body wall, optionally with a waist
    w = p["waist"] * np.sin(np.clip((yb - f) / max(hb - f, 1e-6), 0, 1) * np.pi) ** 2
    prof += [(R * (1 - wi), yi) for wi, yi in zip(w, yb, strict=True)]
    t = np.linspace(0.0, 1.0, 8)[1:]  # shoulder: blend of an S-curve (beer) and a quarter ellipse (wine)
    s_curve = 3 * t**2 - 2 * t**3
    ellipse = 1 - np.sqrt(np.clip(1 - t**2, 0, 1))
    drop = (1 - p["shoulder_roundness"]) * s_curve + p["shoulder_roundness"] * ellipse
    prof += [(rn + (R - rn) * (1 - d), hb + hs * ti) for d, ti in zip(drop, t, strict=True)]
    y_cap = hb + hs + hn
    prof += [(rn, y_cap)]  # neck
    rc, ch = rn * p["cap_flare"], 0.25 * min(rn * p["cap_flare"], hc)
    prof += [(rc, y_cap), (rc, y_cap + hc - ch), (rc - ch, y_cap + hc), (0.0, y_cap + hc)]  # cap
    return np.asarray(prof, dtype=np.float64)


def _bowl_profile(p: dict) -> np.ndarray:
    R, d, b, t = 1.0, p["depth"], p["base_radius"], p["thickness"]
    fh, pw = p["foot_height"], 2.0 / p["roundness"]
    phi = np.linspace(0.0, np.pi / 2, 9)
    outer = np.stack([b + (R - b) * np.sin(phi) ** pw, fh + d * (1 - np.cos(phi) ** pw)], -1)  # (9, 2)
    if p["flare"] > 0:  # the lip turns outward
        outer = np.vstack([outer, [R + p["flare"] * 0.25, fh + d + p["flare"] * 0.15]])
    inner = _offset_polyline(outer, t)  # the wall's inside, offset by the thickness
    inner[0] = (max(b - t, 0.0), fh + t)
    rim_c = (outer[-1] + inner[-1]) / 2
    tang = outer[-1] - outer[-2]
    a0 = math.atan2(tang[1], tang[0]) - np.pi / 2
    rim = _arc(rim_c, t / 2, a0, a0 + np.pi, 5)[1:-1]  # rounded rim
    prof = [(0.0, fh)]
    if fh > 1e-3:  # foot ring
        fw = min(0.1, 0.5 * b)
        prof += [(b - fw, fh), (b - fw, 0.0), (b, 0.0)]
    prof += list(outer) + list(rim) + list(inner[::-1]) + [(0.0, fh + t)]
    return np.asarray(prof, dtype=np.float64)


def _can_profile(p: dict) -> np.ndarray:
    R = 1.0
    rh, rw = p["rim_height"], p["rim_width"]
    H = 2 * (R + rw) * p["aspect"]  # aspect = height / overall diameter (rims included)
    rt = R * p["neck_radius"]  # top radius
    dome, lid = p["dome_depth"], p["lid_depth"]
    prof = [(0.0, dome)]
    ring = 0.82 * R if p["neck_height"] > 0 else R - 0.04
    # domed bottom on a standing ring
    prof += [(0.5 * ring, 0.6 * dome), (ring - 0.04, 0.0), (ring, 0.0)]
    prof += [(R + rw, 0.3 * rh), (R + rw, rh), (R, rh * 1.2)]  # bottom rim (rolled for food tins)
    y0, y1 = rh * 1.2, H - rh * 1.2 - p["neck_height"] * R
    n_beads = int(round(p["beads"]))
    if n_beads > 0 and p["bead_depth"] > 0:  # circumferential beads of food tins
        ys = np.linspace(y0, y1, 3 * n_beads + 3)[1:-1]  # 3 points per groove
        phase = np.sin(np.linspace(0, n_beads * np.pi, len(ys))) ** 2
        prof += [(R - p["bead_depth"] * ph, y) for ph, y in zip(phase, ys, strict=True)]
    prof += [(R, y1)]
    if p["neck_height"] > 0:  # drink cans narrow towards the top
        u = np.linspace(0, 1, 5)[1:]
        prof += [(R - (R - rt) * (3 * ui**2 - 2 * ui**3), y1 + p["neck_height"] * R * ui) for ui in u]
    top = H - rh
    prof += [(rt + rw, top), (rt + rw, H - 0.3 * rh), (rt, H), (rt - 0.05, H)]  # top rim
    prof += [(rt - 0.07, H - lid), (0.0, H - lid)]  # recessed lid
    return np.asarray(prof, dtype=np.float64)


def _mug_radius(p: dict, y):
    """Outer radius of the mug body at height ``y``: a tapered wall, bulging (or waisted) in the middle."""
    u = np.asarray(y, dtype=np.float64) / p["height"]
    return 1.0 + (p["taper"] - 1.0) * u + p["bulge"] * np.sin(np.pi * np.clip(u, 0, 1))


def _mug_profile(p: dict) -> np.ndarray:
    H, t, tb = p["height"], p["thickness"], p["bottom_thickness"]
    r_out = functools.partial(_mug_radius, p)
    f = 0.12
    prof = [(0.0, 0.0)] + list(_arc((1.0 - f, f), f, -np.pi / 2, -0.05, 3))
    prof += [(r_out(y), y) for y in np.linspace(f, H, 6)]  # outer wall
    rt = r_out(H)
    prof += list(_arc((rt - t / 2, H), t / 2, 0.0, np.pi, 5)[1:-1])  # rounded rim
    prof += [(r_out(y) - t, y) for y in np.linspace(H, tb + 0.1, 5)]  # inner wall
    prof += [(r_out(tb) - t - 0.08, tb), (0.0, tb)]
    return np.asarray(prof, dtype=np.float64)


def _bottle(p: dict) -> dict:
    """The bottle: its profile revolved about y, one part ``"body"``."""
    return {"body": _revolve_y(_bottle_profile(p))}


def _bowl(p: dict) -> dict:
    """The bowl: its profile revolved about y, one part ``"body"``."""
    return {"body": _revolve_y(_bowl_profile(p))}


def _can(p: dict) -> dict:
    """The can: its profile revolved about y, one part ``"body"``."""
    return {"body": _revolve_y(_can_profile(p))}


def _mug(p: dict) -> dict:
    H, t = p["height"], p["thickness"]
    r_out = functools.partial(_mug_radius, p)
    body = _revolve_y(_mug_profile(p))
    # handle: half a superellipse on +x, its ends buried half-way into the wall
    y_top, y_bot = H * p["handle_top"], H * p["handle_bottom"]
    yc, hh = (y_top + y_bot) / 2, (y_top - y_bot) / 2
    th = np.linspace(-np.pi / 2, np.pi / 2, 22)
    e = 2.0 / p["handle_squareness"]
    c, s = np.cos(th), np.sin(th)
    ys = yc + hh * np.sign(s) * np.abs(s) ** e
    x0 = r_out(ys) - t / 2
    xs = x0 + p["handle_reach"] * (1 + p["handle_skew"] * s) * np.abs(c) ** e
    handle = _tube(np.stack([xs, ys, np.zeros_like(xs)], -1), p["handle_width"], p["handle_depth"])
    return {"body": body, "handle": handle}


def _laptop(p: dict) -> dict:
    W, D = 1.0, p["depth"]
    tf, tb = p["base_front"], max(p["base_back"], p["base_front"])
    base = trimesh.creation.box(extents=(W, 1.0, D))
    v = base.vertices.copy()
    top = v[:, 1] > 0
    v[:, 1] = np.where(top, tf + (tb - tf) * (0.5 - v[:, 2] / D), 0.0)  # wedge: thicker at the back (-z)
    base = _mesh(v, base.faces)
    kb = _box((W * 0.86, 0.004, D * 0.42), center=(0.0, tf + (tb - tf) * 0.7 + 0.002, -D * 0.18))
    pad = _box((W * 0.28, 0.003, D * 0.2), center=(0.0, tf + (tb - tf) * 0.25 + 0.0015, D * 0.3))
    # lid: built closed (lying on the base, reaching to +z), then rotated about the hinge (x axis)
    tl, Dl, bz = p["lid_thickness"], D * p["lid_depth"], p["bezel"]
    lid = _box((W, tl, Dl), center=(0.0, tl / 2, Dl / 2))
    # faces the keyboard
    screen = _box((W - 2 * bz, 0.003, Dl - 2 * bz), center=(0.0, -0.0015, Dl / 2))
    a = np.radians(p["opening_deg"])
    T = _homog(rot_x(-a), (0.0, tb, -D / 2))
    for m in (lid, screen):
        m.apply_transform(T)
    parts = {"body": base, "keyboard": trimesh.util.concatenate([kb, pad]), "lid": lid, "screen": screen}
    if p["hinge_radius"] > 1e-3:
        parts["hinge"] = _cylinder(p["hinge_radius"], W * 0.8, (0.0, tb, -D / 2), axis="x", sections=16)
    return parts


def _camera(p: dict) -> dict:
    W, Hb, Db = 1.0, p["body_height"], p["body_depth"]
    parts = {"body": _box((W, Hb, Db))}
    rl, L = p["lens_radius"] * min(1.0, Hb / 0.6), p["lens_length"]
    lx, ly = p["lens_offset_x"], -0.05 * Hb
    n = max(1, int(round(p["lens_rings"])))
    # mount, focus ring, front element
    radii = rl * np.array([1.0, 1.08, 0.92])[:n]
    lengths = L * np.array([0.45, 0.35, 0.2])[:n] / np.array([0.45, 0.35, 0.2])[:n].sum()
    z = Db / 2 - 0.01
    lens = []
    for r_i, l_i in zip(radii, lengths, strict=True):
        lens.append(_cylinder(r_i, l_i + 0.01, (lx, ly, z + l_i / 2), axis="z", sections=32))
        z += l_i
    parts["lens"] = trimesh.util.concatenate(lens)
    if p["grip_width"] > 0.02 and p["grip_depth"] > 0.01:  # hand grip on the photographer's right (-x)
        gw, gd = p["grip_width"], min(p["grip_depth"], 0.8 * L)  # the lens stays the frontmost part
        parts["grip"] = _box((gw, Hb * 0.92, Db + gd - 0.01), center=(-W / 2 + gw / 2, -0.02 * Hb, gd / 2))
    if p["viewfinder_height"] > 0.02:  # prism hump above the lens (dslr) or a smaller one (mirrorless)
        vh, vw = p["viewfinder_height"], p["viewfinder_width"]
        zc = -0.1 * Db
        hump = _box((vw, vh + 0.01, Db * 0.7), center=(lx, Hb / 2 + vh / 2 - 0.005, zc))
        v = hump.vertices.copy()
        top = v[:, 1] > Hb / 2  # narrow the top face: a trapezoidal prism
        v[top, 0] = lx + (v[top, 0] - lx) * 0.6
        v[top, 2] = zc + (v[top, 2] - zc) * 0.8
        parts["viewfinder"] = _mesh(v, hump.faces)
    bx = -W / 2 + max(p["grip_width"], 0.12) / 2
    parts["button"] = _cylinder(0.035, 0.05, (bx, Hb / 2 + 0.02, 0.05 * Db), axis="y", sections=16)
    return parts


def _distractor(p: dict) -> dict:
    kind, a, b, c = p["kind"], p["a"], p["b"], p["c"]
    if kind == "box":
        return {"body": _box((a, b, c))}
    if kind == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=2)
        m.apply_scale((a, b, c))
        return {"body": m}
    if kind == "torus":
        m = trimesh.creation.torus(major_radius=1.0, minor_radius=0.15 + 0.35 * b, major_sections=32,
                                   minor_sections=12)
        m.apply_transform(_homog(rot_x(np.pi / 2 * c)))  # tilted ring
        return {"body": m}
    n = int(round(p["count"]))  # cylinder pile: discs of decreasing radius stacked along y
    y, cyl = 0.0, []
    for i in range(n):
        r = a * (1.0 - 0.5 * i / n) * (0.6 + 0.4 * ((i * 7919 + int(1000 * b)) % 10) / 10)
        h = 0.15 + 0.5 * c * (1 + (i % 2)) / 2
        off = 0.15 * a * np.array([np.cos(2.4 * i + 9 * b), np.sin(2.4 * i + 9 * b)])
        cyl.append(_cylinder(r, h, (off[0], y + h / 2, off[1]), axis="y", sections=24))
        y += h
    return {"body": trimesh.util.concatenate(cyl)}


_PROFILES = {1: _bottle_profile, 2: _bowl_profile, 4: _can_profile, 6: _mug_profile}

_GENERATORS = {0: _distractor, 1: _bottle, 2: _bowl, 3: _camera, 4: _can, 5: _laptop, 6: _mug}


# ======================================================================================== public helpers
def profile(class_id: int, params: dict) -> np.ndarray:
    """The closed (radius, height) profile (N, 2) revolved into a bottle, bowl, can or mug body (notebook 02).

    It starts and ends on the axis (radius 0) and is listed counter-clockwise, generator units.
    """
    class_id = _check_class(class_id)
    if class_id not in _PROFILES:
        raise ValueError(f"profile: only bottle, bowl, can and mug are revolved, got class {class_id}")
    return _PROFILES[class_id](_check_params(class_id, params))


def unnormalized_parts(class_id: int, params: dict) -> dict:
    """The generator's raw parts *before* canonicalisation (its own units), for notebook 02's figure."""
    class_id = _check_class(class_id)
    return _GENERATORS[class_id](_check_params(class_id, params))
