"""Procedural generators, one per category.

Each generator takes a seeded ``numpy.random.Generator`` and a target largest extent (metres)
and returns a list of convex primitives placed roughly at that size, z up, standing on z = 0.
The library then centres the parts on their bounding box and rescales them so the largest
extent is exactly the manifest's value. Absolute sizes (handle thickness, wall thickness) are
chosen in metres so handles stay finger-sized whatever the instance's scale.

The primitives double as the collision decomposition, so every generator keeps its part count
at or below ``MAX_PARTS`` and makes attached parts overlap (never merely touch) so that the
boolean union is one connected, watertight body.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from . import primitives as P

MAX_PARTS = 24

Parts = list[trimesh.Trimesh]
Builder = Callable[[np.random.Generator, float], Parts]


@dataclass(frozen=True)
class CategorySpec:
    """How a category is generated and what its instances weigh."""

    name: str
    extent_range: tuple[float, float]  # largest bbox extent, metres
    mass_range: tuple[float, float]  # kg, of the real (hollow) household object
    build: Builder
    novel: bool = False
    description: str = ""


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _loop_handle(base: np.ndarray, outward: np.ndarray, along: np.ndarray, reach: float,
                 width: float, radius: float, embed: float) -> Parts:
    """A closed loop handle: two posts out of a surface and a grip bar joining them.

    ``base`` is the point on the surface, ``outward`` the surface normal, ``along`` the grip
    direction. Posts start ``embed`` inside the surface so the union fuses them to the body.
    """
    outward = outward / np.linalg.norm(outward)
    along = along / np.linalg.norm(along)
    ends = []
    parts: Parts = []
    for s in (-0.5, 0.5):
        p0 = base + s * width * along - embed * outward
        p1 = base + s * width * along + reach * outward
        parts.append(P.capsule(p0, p1, radius))
        ends.append(p1)
    parts.append(P.capsule(ends[0], ends[1], radius))
    return parts


# --------------------------------------------------------------------------- seen categories


def build_pot(rng: np.random.Generator, extent: float) -> Parts:
    """Cooking pot: cylinder body (slightly flared), optional lid + knob, two side handles."""
    reach = _u(rng, 0.035, 0.06)
    r_top = 0.5 * extent - reach
    r_bot = r_top / _u(rng, 1.0, 1.08)
    height = 2.0 * r_top * _u(rng, 0.45, 0.85)
    parts: Parts = [P.lathe([(0.0, r_bot * 0.96), (0.008, r_bot), (height, r_top)], 48)]
    if rng.random() < 0.75:
        lid_t = _u(rng, 0.008, 0.014)
        parts.append(P.cylinder(r_top * 1.02, height - 0.004, height + lid_t, sections=48))
        knob_r = _u(rng, 0.012, 0.02)
        top = height + lid_t
        parts.append(P.lathe([(top - 0.003, knob_r * 0.7), (top + 0.015, knob_r),
                              (top + 0.025, knob_r * 0.8)], 16))
    z_h = height * _u(rng, 0.72, 0.88)
    r_at = r_bot + (r_top - r_bot) * z_h / height
    loop = rng.random() < 0.6
    width = _u(rng, 0.06, 0.1)
    radius = _u(rng, 0.007, 0.01)
    for s in (-1.0, 1.0):
        base = np.array([s * r_at, 0.0, z_h])
        out = np.array([s, 0.0, 0.0])
        if loop:
            parts += _loop_handle(base, out, np.array([0.0, 1.0, 0.0]), reach, width, radius,
                                  0.01)
        else:  # flat tab handle, the kind cast-iron casseroles have
            parts.append(P.flat_bar(base - 0.01 * out, base + reach * out, width,
                                    _u(rng, 0.01, 0.016)))
    return parts


def build_tray(rng: np.random.Generator, extent: float) -> Parts:
    """Serving tray: flat slab, four rim walls, a handle at each short end."""
    reach = _u(rng, 0.025, 0.045)
    length = extent - 2.0 * reach
    width = length * _u(rng, 0.55, 0.8)
    slab_t = _u(rng, 0.008, 0.014)
    rim_h = _u(rng, 0.015, 0.045)
    wall_t = _u(rng, 0.006, 0.01)
    z_wall = slab_t + 0.5 * rim_h - 0.001
    parts: Parts = [P.box((length, width, slab_t), (0.0, 0.0, 0.5 * slab_t))]
    for s in (-1.0, 1.0):
        parts.append(P.box((length, wall_t, rim_h), (0.0, s * (0.5 * width - 0.5 * wall_t),
                                                        z_wall)))
        parts.append(P.box((wall_t, width - wall_t, rim_h),
                           (s * (0.5 * length - 0.5 * wall_t), 0.0, z_wall)))
    radius = _u(rng, 0.006, 0.009)
    z_h = slab_t + rim_h * _u(rng, 0.5, 0.9)
    grip_w = min(width * _u(rng, 0.35, 0.6), 0.16)
    bar = rng.random() < 0.6
    for s in (-1.0, 1.0):
        base = np.array([s * 0.5 * length, 0.0, z_h])
        out = np.array([s, 0.0, 0.0])
        if bar:
            parts += _loop_handle(base, out, np.array([0.0, 1.0, 0.0]), reach, grip_w, radius,
                                  wall_t)
        else:  # a flat tab, slightly upturned
            tip = base + reach * out + np.array([0.0, 0.0, 0.25 * reach])
            parts.append(P.flat_bar(base - wall_t * out, tip, grip_w, _u(rng, 0.008, 0.012)))
    return parts


def build_box(rng: np.random.Generator, extent: float) -> Parts:
    """Storage or moving box: main block, optional overhanging lid, optional end grips."""
    grips = rng.random() < 0.6
    ledge = _u(rng, 0.012, 0.02) if grips else 0.0
    length = extent - 2.0 * ledge
    width = length * _u(rng, 0.5, 0.9)
    height = length * _u(rng, 0.4, 0.9)
    parts: Parts = [P.box((length, width, height), (0.0, 0.0, 0.5 * height))]
    if rng.random() < 0.5:
        over = _u(rng, 0.004, 0.01)
        lid_h = _u(rng, 0.02, 0.05)
        parts.append(P.box((length + 2 * over, width + 2 * over, lid_h),
                           (0.0, 0.0, height - 0.5 * lid_h + 0.003)))
    if grips:
        z_g = height * _u(rng, 0.6, 0.8)
        for s in (-1.0, 1.0):
            parts.append(P.box((ledge + 0.004, width * _u(rng, 0.3, 0.5), _u(rng, 0.02, 0.035)),
                               (s * (0.5 * length + 0.5 * ledge - 0.002), 0.0, z_g)))
    return parts


def build_bucket(rng: np.random.Generator, extent: float) -> Parts:
    """Bucket: tapered body, rolled rim, two ears and an arched bail from capsule segments."""
    r_top = 0.5 * extent * _u(rng, 0.82, 0.92)
    r_bot = r_top * _u(rng, 0.7, 0.86)
    height = 2.0 * r_top * _u(rng, 0.8, 1.05)
    parts: Parts = [P.lathe([(0.0, r_bot), (height, r_top)], 48)]
    rim = _u(rng, 0.005, 0.009)
    z_r = height - 0.02
    r_z = r_bot + (r_top - r_bot) * z_r / height
    parts.append(P.lathe([(z_r, r_z + rim), (height, r_top + rim)], 48))
    z_e = height - _u(rng, 0.025, 0.045)
    r_e = r_bot + (r_top - r_bot) * z_e / height
    for s in (-1.0, 1.0):
        parts.append(P.box((0.02, 0.03, 0.04), (s * (r_e + 0.006), 0.0, z_e)))
    tilt = _u(rng, 0.0, 0.45)  # the bail may lean to one side
    rise = height * _u(rng, 0.35, 0.6) + (height - z_e)
    v = np.array([0.0, np.sin(tilt), np.cos(tilt)])
    pts = P.arc_points((0.0, 0.0, z_e), r_e + 0.014, rise, (1.0, 0.0, 0.0), v, 0.0, np.pi, 8)
    parts += P.polyline_capsules(pts, _u(rng, 0.004, 0.006))
    return parts


def build_basin(rng: np.random.Generator, extent: float) -> Parts:
    """Wash basin: open flared bowl from convex wall sectors, bottom plate, two lugs."""
    n = 12
    lug = _u(rng, 0.02, 0.035)
    r_top = 0.5 * extent - lug
    r_bot = r_top * _u(rng, 0.55, 0.75)
    depth = r_top * _u(rng, 0.35, 0.6)
    wall = _u(rng, 0.006, 0.01)
    bottom_t = _u(rng, 0.008, 0.012)
    parts: Parts = []
    step = 2.0 * np.pi / n
    eps = 0.003  # angular overlap so neighbouring sectors fuse instead of touching
    for k in range(n):
        a0 = (k - 0.5) * step - eps
        a1 = (k + 0.5) * step + eps
        parts.append(P.wall_sector(a0, a1, 0.0, depth, r_bot - wall, r_bot, r_top - wall, r_top))
    slope = (r_top - r_bot) / depth
    parts.append(P.hull(np.concatenate([
        P.ring(0.0, r_bot - 0.5 * wall, n, phase=-0.5 * step),
        P.ring(bottom_t, r_bot - 0.5 * wall + slope * bottom_t, n, phase=-0.5 * step)])))
    width = _u(rng, 0.05, 0.09)
    thick = _u(rng, 0.008, 0.012)
    for s in (-1.0, 1.0):
        z = depth - 0.5 * thick
        base = np.array([s * (r_top - wall), 0.0, z])
        parts.append(P.flat_bar(base, base + np.array([s * (wall + lug), 0.0, 0.0]), width,
                                thick))
    return parts


def build_crate(rng: np.random.Generator, extent: float) -> Parts:
    """Plastic crate: open box of wall slabs, corner posts, hand slots in both short ends."""
    length = extent
    width = length * _u(rng, 0.6, 0.78)
    height = length * _u(rng, 0.45, 0.7)
    t = _u(rng, 0.008, 0.012)
    bottom_t = 0.012
    slot_h = _u(rng, 0.03, 0.045)
    bar_h = _u(rng, 0.025, 0.04)
    slot_w = min(width * _u(rng, 0.35, 0.5), 0.14)
    parts: Parts = [P.box((length, width, bottom_t), (0.0, 0.0, 0.5 * bottom_t))]
    for s in (-1.0, 1.0):
        parts.append(P.box((length, t, height), (0.0, s * (0.5 * width - 0.5 * t), 0.5 * height)))
    z_slot = height - bar_h - slot_h  # bottom of the hand slot
    inner_w = width - t  # end walls reach halfway into the long walls
    side_w = 0.5 * (inner_w - slot_w)
    for s in (-1.0, 1.0):
        x = s * (0.5 * length - 0.5 * t)
        parts.append(P.box((t, inner_w, z_slot), (x, 0.0, 0.5 * z_slot)))
        parts.append(P.box((t, inner_w, bar_h), (x, 0.0, height - 0.5 * bar_h)))
        for side in (-1.0, 1.0):
            parts.append(P.box((t, side_w + 0.002, slot_h + 0.004),
                               (x, side * (0.5 * slot_w + 0.5 * side_w), z_slot + 0.5 * slot_h)))
    post = _u(rng, 0.018, 0.028)
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            parts.append(P.box((post, post, height), (sx * (0.5 * length - 0.5 * post),
                                                      sy * (0.5 * width - 0.5 * post),
                                                      0.5 * height)))
    rib = _u(rng, 0.006, 0.01)
    for s in (-1.0, 1.0):  # vertical stiffening ribs outside the long walls
        parts.append(P.box((0.02, rib + 0.002, height * 0.9),
                           (0.0, s * (0.5 * width + 0.5 * rib - 0.001), 0.45 * height)))
    return parts


def build_barrel(rng: np.random.Generator, extent: float) -> Parts:
    """Small barrel / drum: bulged body of revolution, hoops, optional carry lugs and bung."""
    height = extent
    r_mid = height / (2.0 * _u(rng, 1.2, 1.6))
    r_end = r_mid * _u(rng, 0.8, 0.92)

    def radius(z: float) -> float:
        return r_end + (r_mid - r_end) * (1.0 - (2.0 * z / height - 1.0) ** 2)

    zs = np.linspace(0.0, height, 9)
    parts: Parts = [P.lathe([(float(z), radius(float(z))) for z in zs], 48)]
    hoop_d = _u(rng, 0.003, 0.006)
    hoop_h = _u(rng, 0.015, 0.03)
    n_hoops = int(rng.integers(2, 5))
    for z in np.linspace(0.08 * height, 0.92 * height, n_hoops):
        z0, z1 = float(z) - 0.5 * hoop_h, float(z) + 0.5 * hoop_h
        parts.append(P.lathe([(z0, radius(z0) + hoop_d), (z1, radius(z1) + hoop_d)], 48))
    if rng.random() < 0.5:
        parts.append(P.cylinder(_u(rng, 0.015, 0.025), height - 0.005, height + 0.012,
                                center_xy=(0.5 * r_end, 0.0), sections=16))
    if rng.random() < 0.5:
        width = _u(rng, 0.06, 0.1)
        z = height - _u(rng, 0.04, 0.07)
        r = radius(z)
        for s in (-1.0, 1.0):
            base = np.array([0.0, s * r, z])
            parts += _loop_handle(base, np.array([0.0, s, 0.0]), np.array([1.0, 0.0, 0.0]),
                                  _u(rng, 0.03, 0.045), width, _u(rng, 0.007, 0.01), 0.012)
    return parts


def build_kettle(rng: np.random.Generator, extent: float) -> Parts:
    """Kettle: domed body, lid and knob, two-segment spout, side or top handle."""
    r_bot = extent * _u(rng, 0.26, 0.32)
    r_top = r_bot * _u(rng, 0.55, 0.75)
    height = 2.0 * r_bot * _u(rng, 0.8, 1.1)

    def radius(z: float) -> float:
        return r_bot - (r_bot - r_top) * (z / height) ** 2

    zs = np.linspace(0.012, height, 7)
    parts: Parts = [P.lathe([(0.0, r_bot * 0.95)] + [(float(z), radius(float(z))) for z in zs],
                            40)]
    lid_t = _u(rng, 0.008, 0.012)
    parts.append(P.cylinder(r_top * 1.04, height - 0.003, height + lid_t, sections=40))
    knob_r = _u(rng, 0.01, 0.016)
    top = height + lid_t
    parts.append(P.lathe([(top - 0.003, knob_r * 0.8), (top + 0.012, knob_r),
                          (top + 0.02, knob_r * 0.6)], 16))
    # Spout on -x: a tapered stub out of the body, then an upturned tip.
    z_s = height * _u(rng, 0.25, 0.4)
    r_s = radius(z_s)
    ang = _u(rng, 0.5, 0.9)
    length = extent * _u(rng, 0.18, 0.26)
    p0 = np.array([-(r_s - 0.02), 0.0, z_s])
    p1 = np.array([-(r_s + 0.5 * length * np.cos(ang)), 0.0, z_s + 0.5 * length * np.sin(ang)])
    tip_ang = ang + _u(rng, 0.1, 0.35)
    p2 = p1 + 0.5 * length * np.array([-np.cos(tip_ang), 0.0, np.sin(tip_ang)])
    r0 = _u(rng, 0.016, 0.022)
    parts.append(P.tapered_rod(p0, p1, r0, 0.7 * r0))
    back = 0.004 * (p1 - p0) / np.linalg.norm(p1 - p0)  # start inside the stub: they fuse
    parts.append(P.tapered_rod(p1 - back, p2, 0.7 * r0, 0.45 * r0))
    radius_h = _u(rng, 0.008, 0.012)
    if rng.random() < 0.6:  # side C handle opposite the spout
        z_lo, z_hi = height * _u(rng, 0.3, 0.4), height * _u(rng, 0.8, 0.92)
        x_attach = min(radius(z_lo), radius(z_hi)) - 0.008
        pts = P.arc_points((x_attach, 0.0, 0.5 * (z_lo + z_hi)), _u(rng, 0.045, 0.065) +
                           (r_bot - x_attach), 0.5 * (z_hi - z_lo), (1.0, 0.0, 0.0),
                           (0.0, 0.0, 1.0), -0.5 * np.pi, 0.5 * np.pi, 6)
        parts += P.polyline_capsules(pts, radius_h)
    else:  # top arch handle over the lid, in the spout plane
        span = r_top * _u(rng, 0.75, 0.95)
        rise = _u(rng, 0.06, 0.09)
        pts = P.arc_points((0.0, 0.0, height - 0.01), span, rise + 0.01, (1.0, 0.0, 0.0),
                           (0.0, 0.0, 1.0), 0.0, np.pi, 7)
        parts += P.polyline_capsules(pts, radius_h)
    return parts


def build_jug(rng: np.random.Generator, extent: float) -> Parts:
    """Jug / water container: round or square body with shoulders, neck, cap, side handle."""
    height_total = extent
    neck_h = _u(rng, 0.02, 0.04)
    cap_h = _u(rng, 0.012, 0.02)
    body_h = height_total - neck_h - cap_h
    half = body_h * _u(rng, 0.25, 0.38)  # half width of the body
    shoulder = body_h * _u(rng, 0.65, 0.8)
    r_neck = min(half * _u(rng, 0.3, 0.45), 0.035)
    parts: Parts = []
    if rng.random() < 0.5:
        parts.append(P.lathe([(0.0, half * 0.95), (0.01, half), (shoulder, half),
                              (body_h, r_neck * 1.4)], 40))
    else:  # squared body: hull of two rectangles and a neck ring
        depth = half * _u(rng, 0.7, 1.0)
        rect = np.array([[sx * half, sy * depth, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        pts = np.concatenate([rect, rect + [0.0, 0.0, shoulder], P.ring(body_h, r_neck * 1.4, 24)])
        parts.append(P.hull(pts))
    parts.append(P.cylinder(r_neck, body_h - 0.01, body_h + neck_h, sections=24))
    parts.append(P.cylinder(r_neck * 1.2, body_h + neck_h - 0.002, height_total, sections=24))
    z_lo = body_h * _u(rng, 0.3, 0.45)
    z_hi = shoulder * _u(rng, 0.9, 1.0)
    attach = half - 0.008
    n = int(rng.integers(5, 8))
    pts = P.arc_points((attach, 0.0, 0.5 * (z_lo + z_hi)), _u(rng, 0.04, 0.06) + 0.008,
                       0.5 * (z_hi - z_lo), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0),
                       -0.5 * np.pi, 0.5 * np.pi, n)
    parts += P.polyline_capsules(pts, _u(rng, 0.009, 0.013))
    return parts


def build_appliance(rng: np.random.Generator, extent: float) -> Parts:
    """Countertop appliance: microwave (door, panel, knobs, door bar) or roaster (side handles)."""
    microwave = rng.random() < 0.5
    reach = 0.0 if microwave else _u(rng, 0.03, 0.045)
    length = extent - 2.0 * reach
    width = length * _u(rng, 0.55, 0.85)
    height = length * _u(rng, 0.45, 0.72)
    foot_h = _u(rng, 0.008, 0.015)
    parts: Parts = [P.rounded_box((length, width, height), _u(rng, 0.006, 0.02),
                                  (0.0, 0.0, foot_h + 0.5 * height))]
    foot_r = _u(rng, 0.012, 0.02)
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            parts.append(P.cylinder(foot_r, 0.0, foot_h + 0.004,
                                    (sx * (0.5 * length - 2 * foot_r),
                                     sy * (0.5 * width - 2 * foot_r)), sections=16))
    zc = foot_h + 0.5 * height
    front = -0.5 * width
    if microwave:
        door_l = length * _u(rng, 0.62, 0.72)
        x_door = -0.5 * length + 0.5 * door_l + 0.02
        parts.append(P.box((door_l, 0.012, height - 0.04), (x_door, front - 0.004, zc)))
        x_panel = 0.5 * length - 0.5 * (length - door_l - 0.04)
        for k in range(int(rng.integers(2, 4))):
            z = foot_h + height * (0.75 - 0.22 * k)
            parts.append(P.rod((x_panel, front + 0.005, z), (x_panel, front - 0.018, z),
                               _u(rng, 0.01, 0.016)))
        x_bar = x_door + 0.5 * door_l - 0.03
        parts += _loop_handle(np.array([x_bar, front - 0.01, zc]), np.array([0.0, -1.0, 0.0]),
                              np.array([0.0, 0.0, 1.0]), _u(rng, 0.025, 0.035),
                              height * _u(rng, 0.45, 0.65), _u(rng, 0.007, 0.01), 0.006)
    else:
        width_h = min(width * _u(rng, 0.35, 0.5), 0.14)
        z_h = foot_h + height * _u(rng, 0.6, 0.8)
        radius = _u(rng, 0.008, 0.011)
        for s in (-1.0, 1.0):
            parts += _loop_handle(np.array([s * 0.5 * length, 0.0, z_h]), np.array([s, 0, 0.0]),
                                  np.array([0.0, 1.0, 0.0]), reach, width_h, radius, 0.01)
        parts.append(P.rod((0.0, front + 0.005, zc), (0.0, front - 0.02, zc),
                           _u(rng, 0.012, 0.018)))
    return parts


def build_suitcase(rng: np.random.Generator, extent: float) -> Parts:
    """Upright suitcase: rounded shell, top and side carry handles, wheels, trolley housing."""
    wheel_r = _u(rng, 0.018, 0.03)
    handle_h = _u(rng, 0.03, 0.04)
    height = extent - handle_h - wheel_r
    length = height * _u(rng, 0.6, 0.75)
    depth = height * _u(rng, 0.3, 0.42)
    z0 = wheel_r  # the shell sits on its wheels
    parts: Parts = [P.rounded_box((length, depth, height), _u(rng, 0.02, 0.035),
                                  (0.0, 0.0, z0 + 0.5 * height))]
    grip_r = _u(rng, 0.008, 0.011)
    top_w = _u(rng, 0.1, 0.14)
    parts += _loop_handle(np.array([0.0, 0.0, z0 + height]), np.array([0.0, 0.0, 1.0]),
                          np.array([1.0, 0.0, 0.0]), handle_h, top_w, grip_r, 0.01)
    parts += _loop_handle(np.array([0.5 * length, 0.0, z0 + 0.5 * height]),
                          np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                          _u(rng, 0.025, 0.035), top_w, grip_r, 0.01)
    spinner = rng.random() < 0.5
    corners = [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] if spinner \
        else [(-1.0, 1.0), (1.0, 1.0)]
    for sx, sy in corners:
        x = sx * (0.5 * length - 1.5 * wheel_r)
        y = sy * (0.5 * depth - 1.5 * wheel_r) if spinner else 0.5 * depth - 1.2 * wheel_r
        parts.append(P.rod((x, y - 0.012, wheel_r), (x, y + 0.012, wheel_r), wheel_r))
    if not spinner or rng.random() < 0.5:  # trolley handle housings on the back
        for s in (-1.0, 1.0):
            parts.append(P.box((0.022, 0.016, height * 0.85),
                               (s * 0.25 * length, 0.5 * depth + 0.004, z0 + 0.5 * height)))
    return parts


# --------------------------------------------------------------------------- novel categories


def build_lamp(rng: np.random.Generator, extent: float) -> Parts:
    """Lamp: round or square base, straight or bent pole, frustum shade, optional finial."""
    height = extent
    base_r = height * _u(rng, 0.16, 0.24)
    base_h = _u(rng, 0.02, 0.04)
    if rng.random() < 0.6:
        parts: Parts = [P.lathe([(0.0, base_r), (base_h, base_r * 0.85)], 40)]
    else:
        parts = [P.box((2 * base_r, 2 * base_r, base_h), (0.0, 0.0, 0.5 * base_h))]
    pole_r = _u(rng, 0.008, 0.014)
    shade_h = height * _u(rng, 0.25, 0.38)
    shade_bot = height * _u(rng, 0.2, 0.3)
    shade_top = shade_bot * _u(rng, 0.45, 0.75)
    if rng.random() < 0.6:  # table lamp: straight pole into a horizontal shade
        top = height - shade_h
        parts.append(P.rod((0.0, 0.0, base_h - 0.005), (0.0, 0.0, top + 0.3 * shade_h), pole_r))
        parts.append(P.lathe([(top, shade_bot), (height, shade_top)], 40))
    else:  # desk lamp: bent arm, the shade tilted along the second segment
        elbow = np.array([0.0, 0.0, height * _u(rng, 0.45, 0.6)])
        lean = _u(rng, 0.5, 1.0)
        arm = height * _u(rng, 0.3, 0.4)
        head = elbow + arm * np.array([np.sin(lean), 0.0, np.cos(lean)])
        parts.append(P.capsule((0.0, 0.0, base_h - 0.005), elbow, pole_r))
        parts.append(P.capsule(elbow, head, pole_r))
        shade = P.lathe([(-0.2 * shade_h, shade_top), (0.8 * shade_h, shade_bot)], 32)
        tilt = np.pi - _u(rng, 0.3, 0.7)  # wide opening faces down and forward
        mat = trimesh.transformations.rotation_matrix(tilt, (0.0, 1.0, 0.0))
        mat[:3, 3] = head
        parts.append(P.transform(shade, mat))
    if rng.random() < 0.4:
        parts.append(P.cylinder(_u(rng, 0.02, 0.03), base_h - 0.002, base_h + 0.012,
                                sections=24))
    return parts


def build_basket(rng: np.random.Generator, extent: float) -> Parts:
    """Basket: open round (wall sectors) or rectangular body with an arched carry handle."""
    span = extent * _u(rng, 0.85, 1.0)  # body diameter / length
    body_h = span * _u(rng, 0.35, 0.55)
    rise = span * _u(rng, 0.3, 0.5)  # handle apex above the rim
    wall = _u(rng, 0.006, 0.01)
    parts: Parts = []
    if rng.random() < 0.5:
        n = 10
        r_top = 0.5 * span
        r_bot = r_top * _u(rng, 0.75, 0.92)
        step = 2.0 * np.pi / n
        for k in range(n):
            a0, a1 = (k - 0.5) * step - 0.003, (k + 0.5) * step + 0.003
            parts.append(P.wall_sector(a0, a1, 0.0, body_h, r_bot - wall, r_bot,
                                       r_top - wall, r_top))
        slope = (r_top - r_bot) / body_h
        parts.append(P.hull(np.concatenate([
            P.ring(0.0, r_bot - 0.5 * wall, n, phase=-0.5 * step),
            P.ring(0.01, r_bot - 0.5 * wall + 0.01 * slope, n, phase=-0.5 * step)])))
        attach = r_top * np.cos(0.5 * step) - 0.5 * wall
    else:
        width = span * _u(rng, 0.55, 0.8)
        parts.append(P.box((span, width, 0.01), (0.0, 0.0, 0.005)))
        for s in (-1.0, 1.0):
            parts.append(P.box((span, wall, body_h), (0.0, s * (0.5 * width - 0.5 * wall),
                                                      0.5 * body_h)))
            parts.append(P.box((wall, width - wall, body_h),
                               (s * (0.5 * span - 0.5 * wall), 0.0, 0.5 * body_h)))
        attach = 0.5 * span - 0.5 * wall
    z_a = body_h - 0.03
    pts = P.arc_points((0.0, 0.0, z_a), attach, rise + 0.03, (1.0, 0.0, 0.0), (0.0, 0.0, 1.0),
                       0.0, np.pi, 8)
    parts += P.polyline_capsules(pts, _u(rng, 0.007, 0.011))
    return parts


CATEGORIES: dict[str, CategorySpec] = {
    spec.name: spec
    for spec in [
        CategorySpec("pot", (0.26, 0.45), (0.8, 2.5), build_pot,
                     description="cylinder body, optional lid and knob, loop or tab handles"),
        CategorySpec("tray", (0.35, 0.60), (0.3, 0.8), build_tray,
                     description="slab, four rim walls, bar or tab end handles"),
        CategorySpec("box", (0.25, 0.55), (0.3, 1.5), build_box,
                     description="block, optional lid, optional end grip ledges"),
        CategorySpec("bucket", (0.25, 0.40), (0.4, 1.5), build_bucket,
                     description="tapered body, rim, ears, arched bail"),
        CategorySpec("basin", (0.30, 0.50), (0.3, 1.0), build_basin,
                     description="open flared bowl of wall sectors, two lugs"),
        CategorySpec("crate", (0.30, 0.60), (0.8, 2.2), build_crate,
                     description="open box, corner posts, ribs, hand slots"),
        CategorySpec("barrel", (0.30, 0.60), (1.5, 3.0), build_barrel,
                     description="bulged body, hoops, optional bung and lugs"),
        CategorySpec("kettle", (0.22, 0.35), (0.6, 1.5), build_kettle,
                     description="domed body, lid, knob, spout, side or top handle"),
        CategorySpec("jug", (0.22, 0.40), (0.3, 1.5), build_jug,
                     description="round or square body, neck, cap, side handle"),
        CategorySpec("appliance", (0.30, 0.55), (1.5, 3.0), build_appliance,
                     description="microwave (door, knobs, bar) or roaster (side handles)"),
        CategorySpec("suitcase", (0.40, 0.70), (1.8, 3.0), build_suitcase,
                     description="rounded shell, top and side handles, wheels"),
        CategorySpec("lamp", (0.30, 0.65), (0.8, 2.5), build_lamp, novel=True,
                     description="base, straight or bent pole, frustum shade"),
        CategorySpec("basket", (0.30, 0.55), (0.3, 1.0), build_basket, novel=True,
                     description="open round or rectangular body, arched handle"),
    ]
}
