"""The four Alpamayo camera views of a simulated drive, drawn with OpenCV by pinhole projection.

Frames used here:
- world: x east, y north, z up (see `truckvla.world.types`);
- vehicle: origin at the vehicle control point (VCP) on the ground, x forward, y left, z up;
- camera: x right, y down, z along the optical axis (OpenCV convention).

Everything that is drawn is a planar polygon: ground quads (paved area, travel lanes, markings,
shadows) and the faces of "prisms" (boxes whose top face may be shrunk, so a cone is a frustum).
Per drive, static geometry is built once in the world frame; per frame it is moved into each camera
with one affine transform over all vertices, clipped at the near plane (Sutherland-Hodgman on a
whole batch at once), projected, and filled. Prisms are drawn far to near (painter's algorithm); the
visible faces of one convex prism never overlap, so sorting prisms (not faces) is enough.

Object conventions (from `truckvla.world.types`): a StaticObject's and an Actor's (x, y) is the
centre of its footprint on the ground, yaw its heading, size (length along yaw, width, height).
Flashing lights are lit when floor(t / 0.5) is even (emergency light bars alternate their red and
blue halves). The own semitrailer is drawn from `Drive.trailer_yaw` and the kingpin geometry of
`CameraRig.truck`; a NaN trailer yaw (a car) draws none.

Speed: a 128x96 image with JPEG encoding costs ~0.6 ms on one core (`bench/render.py`).
"""

from __future__ import annotations

import json
import math
import weakref
from dataclasses import dataclass, field

import cv2
import numpy as np

from truckvla.world.types import CAMERAS, Actor, CarGeometry, Drive, Road, StaticObject, TruckGeometry

HALF_PERIOD_S = 0.5  # flashing lights are lit on alternate half-periods of 0.5 s
NEAR = 0.25  # near clipping plane, metres
SHIFT = 4  # sub-pixel bits passed to OpenCV's polygon fill
_SCALE = float(1 << SHIFT)
_COORD_LIMIT = float(2**31 // (1 << SHIFT) // 4)
_MIN_PIXELS = 0.3  # prisms whose bounding sphere projects smaller than this (radius, px) are skipped

# Road samples relative to the ego's arc length: dense near, sparse far (all quads are planar, so
# the spacing only has to follow the curvature; radius >= 300 m keeps the chord error tiny).
_ROAD_OFFSETS = np.concatenate(
    [np.arange(-120.0, 60.0, 10.0), np.arange(60.0, 200.0, 20.0), np.arange(200.0, 451.0, 50.0)]
)
_DASH_PERIOD = 12.19  # 40 ft: 10 ft dash + 30 ft gap (MUTCD broken line)
_DASH_LENGTH = 3.05
_LINE_WIDTH = 0.15
_DASH_RANGE = (-80.0, 220.0)

# BGR colours.
SKY_TOP = (205, 160, 105)
SKY_HORIZON = (238, 222, 200)
GRASS_FAR = (120, 150, 135)
GRASS_NEAR = (55, 112, 68)
SHOULDER = (112, 112, 108)
ASPHALT = (84, 84, 82)
WHITE_LINE = (225, 225, 225)
YELLOW_LINE = (40, 190, 225)
SHADOW = (44, 44, 44)
HAZE = np.array(SKY_HORIZON, dtype=float)
_SUN = np.array([-0.35, 0.25, 0.90]) / np.linalg.norm([-0.35, 0.25, 0.90])
_DIM = 0.28  # unlit lamp brightness relative to the lit colour

# Prism vertex order: bottom (+l,+w), (-l,+w), (-l,-w), (+l,-w), then the same four on top.
_CORNERS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float) * 0.5
_FACES = np.array([[4, 5, 6, 7], [0, 3, 7, 4], [1, 0, 4, 5], [2, 1, 5, 6], [3, 2, 6, 7]])


# ---------------------------------------------------------------------------------------------
# Camera rig
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraSpec:
    """One pinhole camera mounted on the vehicle (square pixels, principal point at the centre)."""

    name: str
    hfov_deg: float
    x: float  # mount position in the vehicle (VCP) frame, metres
    y: float
    z: float
    yaw_deg: float  # counter-clockwise from the vehicle's forward axis
    pitch_deg: float  # positive looks down
    width: int = 128
    height: int = 96
    max_range: float = 150.0  # objects farther than this are not drawn

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2.0 - 0.5

    @property
    def cy(self) -> float:
        return self.height / 2.0 - 0.5

    @property
    def intrinsics(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def rotation(self) -> np.ndarray:
        """Rows: the camera's x (right), y (down), z (optical axis) in the vehicle frame."""
        psi, th = math.radians(self.yaw_deg), math.radians(self.pitch_deg)
        f = np.array([math.cos(th) * math.cos(psi), math.cos(th) * math.sin(psi), -math.sin(th)])
        r = np.array([math.sin(psi), -math.cos(psi), 0.0])
        return np.stack([r, np.cross(f, r), f])

    @property
    def horizon_row(self) -> float:
        return self.cy - self.fy * math.tan(math.radians(self.pitch_deg))

    def to_dict(self) -> dict:
        return {
            "hfov_deg": self.hfov_deg,
            "x": self.x,
            "y": self.y,
            "z": self.z,
            "yaw_deg": self.yaw_deg,
            "pitch_deg": self.pitch_deg,
            "width": self.width,
            "height": self.height,
            "fx": round(self.fx, 4),
            "fy": round(self.fy, 4),
            "cx": self.cx,
            "cy": self.cy,
        }


@dataclass(frozen=True)
class CameraRig:
    """The four cameras of one vehicle type, in `CAMERAS` order."""

    vehicle: str
    cameras: tuple[CameraSpec, ...]
    jpeg_quality: int = 85
    truck: TruckGeometry = field(default_factory=TruckGeometry)  # own trailer geometry

    @classmethod
    def for_vehicle(
        cls,
        vehicle: str,
        *,
        width: int = 128,
        height: int = 96,
        jpeg_quality: int = 85,
        truck: TruckGeometry | None = None,
        car: CarGeometry | None = None,
    ) -> CameraRig:
        """Default rig. Truck: cameras ~2.7 m high at the cab; car: ~1.5 m at the windscreen.

        The cross cameras look back over the shoulder (yaw 130 deg, 120 deg HFOV, so 70-190 deg
        from forward): the adjacent lanes beside and behind, and the own trailer when there is one.
        """
        truck = truck or TruckGeometry()
        car = car or CarGeometry()
        if vehicle == "truck":
            xf, xc, yc, z = truck.wheelbase - 1.0, truck.wheelbase - 0.8, truck.width / 2 + 0.25, 2.7
        elif vehicle == "car":
            xf, xc, yc, z = 0.55 * car.wheelbase, 0.65 * car.wheelbase, car.width / 2 + 0.12, 1.5
        else:
            raise ValueError(f"unknown vehicle {vehicle!r}: expected 'truck' or 'car'")
        common = {"width": int(width), "height": int(height)}
        cams = {
            "cross_left": CameraSpec("cross_left", 120.0, xc, yc, z, 130.0, 10.0, **common),
            "front_wide": CameraSpec("front_wide", 120.0, xf, 0.0, z, 0.0, 3.0, **common),
            "cross_right": CameraSpec("cross_right", 120.0, xc, -yc, z, -130.0, 10.0, **common),
            "front_tele": CameraSpec("front_tele", 30.0, xf, 0.0, z, 0.0, 0.5, max_range=300.0, **common),
        }
        return cls(vehicle, tuple(cams[c] for c in CAMERAS), int(jpeg_quality), truck)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def __getitem__(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_metadata(self) -> dict[str, str]:
        """MCAP metadata (all strings): one JSON entry per camera."""
        out = {"vehicle": self.vehicle, "jpeg_quality": str(self.jpeg_quality)}
        out.update({c.name: json.dumps(c.to_dict(), sort_keys=True) for c in self.cameras})
        return out


# ---------------------------------------------------------------------------------------------
# Prisms: the objects of the world
# ---------------------------------------------------------------------------------------------


@dataclass
class _Prisms:
    """A batch of n prisms. Vertices are in an owner frame (world, or an actor's local frame)."""

    verts: np.ndarray  # (n, 8, 3)
    color: np.ndarray  # (n, 3) float BGR, lit colour
    flash: np.ndarray  # (n,) int8: 0 steady, 1 lit on even half-periods, 2 on odd ones, 3 never lit
    glow: np.ndarray  # (n,) bool: draw a halo when lit
    owner: np.ndarray  # (n,) int: index of the owning actor (actors only), else -1

    @staticmethod
    def empty() -> _Prisms:
        return _Prisms(
            np.zeros((0, 8, 3)), np.zeros((0, 3)), np.zeros(0, np.int8), np.zeros(0, bool), np.zeros(0, int)
        )

    @staticmethod
    def concat(parts: list[_Prisms]) -> _Prisms:
        parts = [p for p in parts if len(p.verts)]
        if not parts:
            return _Prisms.empty()
        return _Prisms(
            *(
                np.concatenate([getattr(p, k) for p in parts])
                for k in ("verts", "color", "flash", "glow", "owner")
            )
        )


def _prism_verts(x, y, yaw, length, width, z0, z1, top_scale) -> np.ndarray:
    """(n, 8, 3) vertices of prisms centred at (x, y) with heading yaw."""
    x, y, yaw, length, width, z0, z1, top_scale = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(a, dtype=float)) for a in (x, y, yaw, length, width, z0, z1, top_scale))
    )
    n = x.shape[0]
    loc = np.empty((n, 8, 2))
    loc[:, :4] = _CORNERS[None] * np.stack([length, width], -1)[:, None]
    loc[:, 4:] = loc[:, :4] * top_scale[:, None, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    v = np.empty((n, 8, 3))
    v[..., 0] = x[:, None] + c * loc[..., 0] - s * loc[..., 1]
    v[..., 1] = y[:, None] + s * loc[..., 0] + c * loc[..., 1]
    v[:, :4, 2] = z0[:, None]
    v[:, 4:, 2] = z1[:, None]
    return v


# One part of an object model: (dx, dy, z0, z1, length, width, top_scale, colour, flash, glow), with
# dx, dy, z0, z1, length, width as fractions of the object's (length, width, height) unless noted.
_Part = tuple[float, float, float, float, float, float, float, tuple, int, bool]


def _static_parts(obj: StaticObject) -> list[_Part]:
    col = tuple(obj.color)
    flash = 1 if obj.flashing else 0
    dark = (34, 34, 34)
    grey = (90, 90, 95)
    k = obj.kind
    if k == "cone":
        return [(0, 0, 0, 1, 1, 1, 0.18, col, 0, False)]
    if k == "barrel":
        white = (235, 235, 235)
        return [
            (0, 0, 0, 0.55, 1, 1, 0.95, col, 0, False),
            (0, 0, 0.55, 0.72, 0.95, 0.95, 1.0, white, 0, False),
            (0, 0, 0.72, 1, 0.95, 0.95, 0.92, col, 0, False),
        ]
    if k == "flare":
        return [(0, 0, 0, 1, 1, 1, 1.0, col, flash, True)]  # a burning flare always glows
    if k == "sign":
        return [(0, 0, 0, 0.55, 0.08, 0.08, 1.0, grey, 0, False), (0, 0, 0.55, 1, 1, 1, 1.0, col, 0, False)]
    if k == "arrow_board":
        thin_l = obj.size[0] <= obj.size[1]
        lamp_l, lamp_w = (1.15, 0.8) if thin_l else (0.8, 1.15)
        return [
            (0, 0, 0, 0.3, 1, 1, 1.0, grey, 0, False),
            (0, 0, 0.3, 0.52, 0.1, 0.1, 1.0, grey, 0, False),
            (0, 0, 0.52, 1, 1, 1, 1.0, dark, 0, False),
            (0, 0, 0.6, 0.94, lamp_l, lamp_w, 1.0, col, flash, True),
        ]
    if k == "barrier":
        return [(0, 0, 0, 1, 1, 1, 0.55, col, 0, False)]
    return [(0, 0, 0, 1, 1, 1, 1.0, col, flash, obj.flashing)]


def _actor_parts(actor: Actor) -> list[_Part]:
    col = tuple(actor.color)
    glass = (72, 58, 48)
    dark = (38, 38, 40)
    length = actor.size[0]
    k = actor.kind
    wheels = (0, 0, 0, 0.24, 0.8, 0.97, 1.0, dark, 0, False)
    if k in ("car", "stopped_car"):
        parts = [
            wheels,
            (0, 0, 0.17, 0.55, 1, 1, 1.0, col, 0, False),
            (-0.06, 0, 0.55, 1, 0.52, 0.9, 0.82, glass, 0, False),
        ]
        if actor.flashing:  # hazard lights at the four corners
            amber = (0, 165, 255)
            parts += [
                (sx * 0.49, sy * 0.38, 0.36, 0.5, 0.04, 0.18, 1.0, amber, 1, True)
                for sx in (-1, 1)
                for sy in (-1, 1)
            ]
        return parts
    if k == "emergency":
        flash = 1 if actor.flashing else 3  # 3: never lit
        return [
            wheels,
            (0, 0, 0.15, 0.58, 1, 1, 1.0, col, 0, False),
            (-0.05, 0, 0.58, 0.88, 0.55, 0.9, 0.85, glass, 0, False),
            (-0.02, 0.22, 0.88, 1, 0.1, 0.42, 1.0, (40, 40, 235), flash, True),
            (-0.02, -0.22, 0.88, 1, 0.1, 0.42, 1.0, (235, 90, 30), 2 if actor.flashing else 3, True),
        ]
    if k == "truck":
        cab = min(6.0, 0.35 * length) / length
        gap = 0.5 / length
        trailer = 1 - cab - gap
        cab_col = tuple(int(0.75 * c) for c in col)
        return [
            (0.5 - cab / 2, 0, 0.1, 0.8, cab, 1, 0.9, cab_col, 0, False),
            (-0.5 + trailer / 2, 0, 0.28, 1, trailer, 1, 1.0, col, 0, False),
            (-0.5 + 0.12, 0, 0.02, 0.28, 0.2, 0.92, 1.0, dark, 0, False),
        ]
    if k == "pedestrian":
        skin = (140, 170, 205)
        return [
            (0, 0, 0, 0.5, 0.7, 0.7, 1.0, (70, 50, 45), 0, False),
            (0, 0, 0.5, 0.86, 1, 1, 0.9, col, 0, False),
            (0, 0, 0.86, 1, 0.5, 0.5, 1.0, skin, 0, False),
        ]
    return [(0, 0, 0, 1, 1, 1, 1.0, col, 0, False)]


def _parts_to_prisms(parts: list[_Part], size, x: float, y: float, yaw: float, owner: int) -> _Prisms:
    length, width, height = (float(v) for v in size)
    p = np.array([[a[0], a[1], a[2], a[3], a[4], a[5], a[6]] for a in parts], dtype=float)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = p[:, 0] * length, p[:, 1] * width
    verts = _prism_verts(
        x + c * dx - s * dy,
        y + s * dx + c * dy,
        yaw,
        p[:, 4] * length,
        p[:, 5] * width,
        p[:, 2] * height,
        p[:, 3] * height,
        p[:, 6],
    )
    return _Prisms(
        verts,
        np.array([a[7] for a in parts], dtype=float),
        np.array([a[8] for a in parts], dtype=np.int8),
        np.array([a[9] for a in parts], dtype=bool),
        np.full(len(parts), owner),
    )


def _trailer_prisms(g: TruckGeometry, ego: np.ndarray, trailer_yaw: float) -> _Prisms:
    """The own semitrailer (box on a deck + axle group) from the kingpin and the trailer yaw."""
    x, y, yaw = float(ego[0]), float(ego[1]), float(ego[2])
    kx, ky = x + g.kingpin_offset * math.cos(yaw), y + g.kingpin_offset * math.sin(yaw)
    c, s = math.cos(trailer_yaw), math.sin(trailer_yaw)
    front = g.trailer_front_overhang
    mid = front - g.trailer_length / 2
    box = _prism_verts(
        kx + c * mid, ky + s * mid, trailer_yaw, g.trailer_length, g.width, 1.25, g.trailer_height, 1.0
    )
    axle = -g.trailer_wheelbase
    bogie = _prism_verts(kx + c * axle, ky + s * axle, trailer_yaw, 3.2, g.width * 0.94, 0.0, 1.25, 1.0)
    return _Prisms(
        np.concatenate([box, bogie]),
        np.array([[232.0, 232.0, 228.0], [40.0, 40.0, 42.0]]),
        np.zeros(2, np.int8),
        np.zeros(2, bool),
        np.full(2, -2),
    )


# ---------------------------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------------------------


def road_arclength(road: Road, xy: np.ndarray) -> np.ndarray:
    """Arc length of the reference-line point nearest to each xy (projected onto the local tangent)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    out = np.empty(len(xy))
    step = max(1, 2_000_000 // max(1, len(road.s)))
    for a in range(0, len(xy), step):
        p = xy[a : a + step]
        d2 = ((p[:, None, :] - road.xy[None, :, :]) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        h = road.heading[k]
        along = (p[:, 0] - road.xy[k, 0]) * np.cos(h) + (p[:, 1] - road.xy[k, 1]) * np.sin(h)
        out[a : a + step] = road.s[k] + along
    return np.where(np.isfinite(out), out, road.s[0])


_NEXT = {k: np.roll(np.arange(k), -1) for k in (3, 4, 5, 6, 8)}


def clip_near(poly: np.ndarray, near: float = NEAR) -> tuple[np.ndarray, np.ndarray]:
    """Clip a batch of convex polygons (n, k, 3) in camera coordinates at the plane z = near.

    Returns (clipped, kept): `kept` (n,) marks the polygons not wholly behind the plane; `clipped`
    holds those, in order: unchanged (k vertices) when nothing needed clipping, otherwise as 2k
    vertices, each edge's clipped segment in turn (Sutherland-Hodgman for one plane, branch-free).
    An edge wholly behind the plane contributes two copies of the polygon's exit point, so every
    polygon has the same vertex count; repeated vertices leave the filled area unchanged.
    """
    n, k, _ = poly.shape
    z = poly[..., 2]
    if n == 0 or z.min() >= near:
        return poly, np.ones(n, dtype=bool)
    inside = z >= near
    kept = inside.any(1)
    if not kept.all():
        poly, inside, z = poly[kept], inside[kept], z[kept]
    nxt = _NEXT[k] if k in _NEXT else np.roll(np.arange(k), -1)
    q, inq = poly[:, nxt], inside[:, nxt]
    cross = inside != inq
    dz = z[:, nxt] - z
    t = (near - z) / np.where(cross, dz, 1.0)
    cut = poly + t[..., None] * (q - poly)
    cut[..., 2] = near
    exit_pt = cut[np.arange(len(poly)), np.argmax(inside & ~inq, axis=1)][:, None]  # (m, 1, 3)
    filler = np.where(cross[..., None], cut, exit_pt)
    start = np.where(inside[..., None], poly, filler)
    end = np.where(inq[..., None], q, filler)
    return np.stack([start, end], axis=2).reshape(len(poly), 2 * k, 3), kept


def _project(cam_pts: np.ndarray, spec: CameraSpec) -> np.ndarray:
    """Camera points (..., 3) with z >= NEAR -> fixed-point pixel coordinates (..., 2) int32."""
    uv = cam_pts[..., :2] / cam_pts[..., 2:3]
    uv *= (spec.fx * _SCALE, spec.fy * _SCALE)
    uv += (spec.cx * _SCALE, spec.cy * _SCALE)
    np.clip(uv, -_COORD_LIMIT, _COORD_LIMIT, out=uv)
    return np.rint(uv).astype(np.int32)


def _background(spec: CameraSpec) -> np.ndarray:
    h, w = spec.height, spec.width
    rows = np.arange(h, dtype=float)[:, None]
    hr = spec.horizon_row
    sky_t = np.clip(rows / max(hr, 1.0), 0, 1) ** 0.7
    sky = np.array(SKY_TOP) * (1 - sky_t) + np.array(SKY_HORIZON) * sky_t
    g_t = np.clip((rows - hr) / max(h - hr, 1.0), 0, 1) ** 0.5
    grass = np.array(GRASS_FAR) * (1 - g_t) + np.array(GRASS_NEAR) * g_t
    col = np.where(rows <= hr, sky, grass)
    return np.ascontiguousarray(np.broadcast_to(col[:, None, :], (h, w, 3)).round().astype(np.uint8))


@dataclass
class _Solids:
    """Prisms with their faces, outward unit normals, face centres and sun shading (world frame)."""

    faces: np.ndarray  # (n, 5, 4, 3)
    nrm: np.ndarray  # (n, 5, 3), zero for degenerate faces
    fc: np.ndarray  # (n, 5, 3)
    centre: np.ndarray  # (n, 3)
    radius: np.ndarray  # (n,)
    shade: np.ndarray  # (n, 5)
    color: np.ndarray  # (n, 3) lit colour
    flash: np.ndarray  # (n,)
    glow: np.ndarray  # (n,)

    @staticmethod
    def build(p: _Prisms) -> _Solids:
        v = p.verts
        faces = v[:, _FACES]
        nrm = np.cross(faces[:, :, 2] - faces[:, :, 0], faces[:, :, 3] - faces[:, :, 1])
        fc = faces.mean(2)
        centre = v.mean(1)
        outward = np.einsum("nfk,nfk->nf", nrm, fc - centre[:, None])
        nlen = np.sqrt((nrm**2).sum(-1))
        scale = np.where(nlen > 1e-9, np.where(outward < 0, -1.0, 1.0) / np.maximum(nlen, 1e-12), 0.0)
        nrm = nrm * scale[..., None]
        radius = np.sqrt(((v - centre[:, None]) ** 2).sum(-1)).max(1) if len(v) else np.zeros(0)
        shade = 0.55 + 0.45 * np.clip(nrm @ _SUN, 0.0, 1.0)
        return _Solids(faces, nrm, fc, centre, radius, shade, p.color, p.flash, p.glow)

    def select(self, m: np.ndarray) -> _Solids:
        return _Solids(*(getattr(self, k)[m] for k in _SOLID_FIELDS))

    @staticmethod
    def concat(parts: list[_Solids]) -> _Solids | None:
        parts = [p for p in parts if p is not None and len(p.centre)]
        if not parts:
            return None
        if len(parts) == 1:
            return parts[0]
        return _Solids(*(np.concatenate([getattr(p, k) for p in parts]) for k in _SOLID_FIELDS))


_SOLID_FIELDS = ("faces", "nrm", "fc", "centre", "radius", "shade", "color", "flash", "glow")


# ---------------------------------------------------------------------------------------------
# The renderer
# ---------------------------------------------------------------------------------------------

_GRID_STEP = 10.0


class DriveRenderer:
    """Renders every frame of one drive with one rig. Build once per drive, call `frame(i)`."""

    def __init__(self, drive: Drive, rig: CameraRig):
        self.drive = drive
        self.rig = rig
        road = drive.road
        self._ego = np.asarray(drive.ego, dtype=float)
        self._trailer_yaw = (
            np.full(len(drive.t), np.nan)
            if drive.trailer_yaw is None
            else np.asarray(drive.trailer_yaw, dtype=float)
        )
        self._s_ego = road_arclength(road, self._ego[:, :2])
        lo, hi = float(road.s[0]), float(road.s[-1])
        width = road.n_lanes * road.lane_width
        # Ground strips (paved area, travel lanes, right edge line, left edge line) as d pairs, sampled
        # once on a global arc-length grid; a frame picks grid rows (dense near the ego, sparse far).
        lw = _LINE_WIDTH
        strip_d = np.array(
            [
                -road.shoulder_right,
                width + road.shoulder_left,
                0.0,
                width,
                0.06,
                0.06 + lw,
                width - 0.06 - lw,
                width - 0.06,
            ]
        )
        s_grid = np.append(np.arange(lo, hi, _GRID_STEP), hi)
        gx, gy, _ = road.to_world(s_grid[:, None], strip_d[None, :])
        self._grid = np.stack([gx, gy], -1).reshape(len(s_grid), 4, 2, 2)  # (G, strip, side, xy)
        self._grid_lo = lo
        # Dashed lane lines, anchored at s = 0, for the whole road (sorted by s).
        lane_d = np.array([i * road.lane_width for i in range(1, road.n_lanes)])
        k0, k1 = math.ceil(lo / _DASH_PERIOD), math.floor((hi - _DASH_LENGTH) / _DASH_PERIOD)
        if len(lane_d) and k1 >= k0:
            ss = np.arange(k0, k1 + 1) * _DASH_PERIOD
            sq = np.stack([ss, ss, ss + _DASH_LENGTH, ss + _DASH_LENGTH], -1)
            hw = _LINE_WIDTH / 2
            sd = np.broadcast_to(sq[:, None, :], (len(ss), len(lane_d), 4))
            dd = lane_d[None, :, None] + np.array([-hw, hw, hw, -hw])[None, None, :]
            dx, dy, _ = road.to_world(sd, dd)
            self._dashes = np.stack([dx, dy], -1).reshape(-1, 4, 2)
            self._dash_s = np.repeat(ss, len(lane_d))
        else:
            self._dashes, self._dash_s = np.zeros((0, 4, 2)), np.zeros(0)
        statics = [_parts_to_prisms(_static_parts(o), o.size, o.x, o.y, o.yaw, -1) for o in drive.statics]
        self._statics = _Solids.build(_Prisms.concat(statics))
        # Actor models in the actor's own frame (centre of the footprint at the origin, heading +x).
        local = [
            _parts_to_prisms(_actor_parts(a), a.size, 0.0, 0.0, 0.0, j) for j, a in enumerate(drive.actors)
        ]
        self._actor_local = _Prisms.concat(local)
        self._actor_size = np.array([a.size for a in drive.actors], dtype=float).reshape(-1, 3)
        n = len(drive.t)
        self._actor_poses = np.full((len(drive.actors), n, 3), np.nan)
        for j, a in enumerate(drive.actors):
            p = np.asarray(a.poses, dtype=float).reshape(-1, 3)[:n]
            self._actor_poses[j, : len(p)] = p
        self._cams = []
        for spec in rig.cameras:
            hh = math.atan(spec.width / 2.0 / spec.fx)
            vh = math.atan(spec.height / 2.0 / spec.fy)
            self._cams.append(
                (
                    spec,
                    spec.rotation,
                    np.array([spec.x, spec.y, spec.z]),
                    _background(spec),
                    (math.cos(hh), math.sin(hh), math.cos(vh), math.sin(vh)),
                )
            )
        self._range = max(c.max_range for c in rig.cameras)

    def set_frame(self, i: int, ego: np.ndarray, trailer_yaw: float, actor_poses: np.ndarray) -> None:
        """Frame i's state, for a drive rendered while it is simulated (truckvla.closed_loop): the ego
        (x, y, yaw, ...), the trailer yaw (NaN for a car) and every actor's (x, y, yaw) (A, 3)."""
        self._ego[i] = ego[: self._ego.shape[1]]
        self._trailer_yaw[i] = trailer_yaw
        self._s_ego[i] = road_arclength(self.drive.road, self._ego[i : i + 1, :2])[0]
        self._actor_poses[:, i] = actor_poses

    # -- per-frame world geometry (shared by all cameras) --------------------------------------

    def _ground(self, i: int) -> tuple[np.ndarray, list[tuple[int, tuple]]]:
        s0 = self._s_ego[i]
        g = len(self._grid)
        base = (s0 - self._grid_lo) / _GRID_STEP
        a, b = int(math.floor(base - 12)), int(math.ceil(base + 6))
        c, d = b + 14, b + 14 + 25
        idx = np.concatenate([np.arange(a, b), np.arange(b, c, 2), np.arange(c, d + 1, 5)])
        idx = idx[(idx >= 0) & (idx < g)]
        pts = self._grid[idx]  # (K, strip, side, 2)
        quads = np.stack([pts[:-1, :, 0], pts[:-1, :, 1], pts[1:, :, 1], pts[1:, :, 0]], axis=2)
        quads = quads.transpose(1, 0, 2, 3)  # (strip, K-1, 4, 2)
        n = quads.shape[1]
        d0, d1 = np.searchsorted(self._dash_s, (s0 + _DASH_RANGE[0], s0 + _DASH_RANGE[1]))
        dashes = self._dashes[d0:d1]
        shadows = self._shadows(i)
        parts = [quads[0], quads[1], quads[2], dashes, quads[3], shadows]
        groups = [
            (n, SHOULDER),
            (n, ASPHALT),
            (n + len(dashes), WHITE_LINE),
            (n, YELLOW_LINE),
            (len(shadows), SHADOW),
        ]
        q2 = np.concatenate(parts)
        q3 = np.zeros(q2.shape[:2] + (3,))
        q3[..., :2] = q2
        return q3, groups

    def _shadows(self, i: int) -> np.ndarray:
        ex, ey = self._ego[i, 0], self._ego[i, 1]
        parts = []
        if len(self._actor_poses):
            poses = self._actor_poses[:, i]
            ok = np.isfinite(poses).all(1)
            ok &= (poses[:, 0] - ex) ** 2 + (poses[:, 1] - ey) ** 2 < self._range**2
            if ok.any():
                sz = self._actor_size[ok]
                v = _prism_verts(
                    poses[ok, 0], poses[ok, 1], poses[ok, 2], sz[:, 0] + 0.3, sz[:, 1] + 0.3, 0.0, 0.0, 1.0
                )
                parts.append(v[:, :4, :2])
        ty = self._trailer_yaw[i]
        if np.isfinite(ty):
            g = self.rig.truck
            e = self._ego[i]
            kx, ky = e[0] + g.kingpin_offset * math.cos(e[2]), e[1] + g.kingpin_offset * math.sin(e[2])
            mid = g.trailer_front_overhang - g.trailer_length / 2
            v = _prism_verts(
                kx + mid * math.cos(ty),
                ky + mid * math.sin(ty),
                ty,
                g.trailer_length + 0.2,
                g.width + 0.2,
                0.0,
                0.0,
                1.0,
            )
            parts.append(v[:, :4, :2])
        return np.concatenate(parts) if parts else np.zeros((0, 4, 2))

    def _solids(self, i: int) -> _Solids | None:
        ex, ey = self._ego[i, 0], self._ego[i, 1]
        parts: list[_Solids | None] = []
        st = self._statics
        if len(st.centre):
            near = (st.centre[:, 0] - ex) ** 2 + (st.centre[:, 1] - ey) ** 2 < self._range**2
            parts.append(st if near.all() else st.select(near) if near.any() else None)
        al = self._actor_local
        moving = []
        if len(al.verts):
            poses = self._actor_poses[al.owner, i]  # (m, 3) pose of each part's actor
            ok = np.isfinite(poses).all(1)
            ok &= (poses[:, 0] - ex) ** 2 + (poses[:, 1] - ey) ** 2 < self._range**2
            if ok.any():
                p = poses[ok]
                lv = al.verts[ok]
                c, s = np.cos(p[:, 2])[:, None], np.sin(p[:, 2])[:, None]
                v = np.empty_like(lv)
                v[..., 0] = p[:, 0:1] + c * lv[..., 0] - s * lv[..., 1]
                v[..., 1] = p[:, 1:2] + s * lv[..., 0] + c * lv[..., 1]
                v[..., 2] = lv[..., 2]
                moving.append(_Prisms(v, al.color[ok], al.flash[ok], al.glow[ok], al.owner[ok]))
        ty = self._trailer_yaw[i]
        if np.isfinite(ty):
            moving.append(_trailer_prisms(self.rig.truck, self._ego[i], float(ty)))
        if moving:
            parts.append(_Solids.build(_Prisms.concat(moving)))
        return _Solids.concat(parts)

    # -- per camera ------------------------------------------------------------------------------

    def frame(self, i: int) -> dict[str, np.ndarray]:
        """Render frame i: {camera name: (H, W, 3) uint8 BGR}."""
        ex, ey, eyaw = (float(v) for v in self._ego[i, :3])
        ground, groups = self._ground(i)
        solids = self._solids(i)
        color = glow = None
        if solids is not None:
            phase = int(math.floor(float(self.drive.t[i]) / HALF_PERIOD_S)) % 2
            fl = solids.flash
            lit = (fl == 0) | ((fl == 1) & (phase == 0)) | ((fl == 2) & (phase == 1))
            color = np.where(lit[:, None], solids.color, solids.color * _DIM)
            glow = solids.glow & lit
        cy, sy = math.cos(eyaw), math.sin(eyaw)
        world_to_veh = np.array([[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]])
        origin = np.array([ex, ey, 0.0])
        out = {}
        for spec, rot, mount, bg, fr in self._cams:
            m = rot @ world_to_veh  # world -> camera rotation
            campos = origin + world_to_veh.T @ mount
            img = bg.copy()
            self._draw_ground(img, spec, (ground - campos) @ m.T, groups)
            if solids is not None:
                self._draw_solids(img, spec, m, campos, solids, color, glow, fr)
            out[spec.name] = img
        return out

    @staticmethod
    def _draw_ground(img, spec, cam, groups) -> None:
        poly, kept = clip_near(cam)
        if not len(poly):
            return
        pts = _project(poly, spec)
        counts = np.array([g[0] for g in groups])
        if not kept.all():
            gid = np.repeat(np.arange(len(groups)), counts)[kept]
            counts = np.bincount(gid, minlength=len(groups))
        a = 0
        for cnt, (_, colour) in zip(counts.tolist(), groups, strict=True):
            if cnt:
                cv2.fillPoly(img, pts[a : a + cnt], colour, cv2.LINE_8, SHIFT)
            a += cnt

    @staticmethod
    def _draw_solids(img, spec, m, campos, so: _Solids, color, glow, fr) -> None:
        ch, sh, cv_, sv = fr
        rel = so.centre - campos
        dist = np.sqrt((rel**2).sum(1))
        c = rel @ m.T  # centres in the camera frame
        r = so.radius
        x, y, z = c[:, 0], c[:, 1], c[:, 2]
        keep = (dist < spec.max_range) & (z + r >= NEAR)
        keep &= (r * spec.fx >= _MIN_PIXELS * np.maximum(z, NEAR)) | glow
        keep &= (
            (x * ch - z * sh <= r)
            & (-x * ch - z * sh <= r)
            & (y * cv_ - z * sv <= r)
            & (-y * cv_ - z * sv <= r)
        )
        idx = np.nonzero(keep)[0]
        if not len(idx):
            return
        dist = dist[idx]
        vis = np.einsum("nfk,nfk->nf", so.nrm[idx], campos - so.fc[idx]) > 1e-6
        fi, ff = np.nonzero(vis)
        pi = idx[fi]
        haze = 1.0 - np.exp(-dist / 900.0)
        base = color[idx] * (1 - haze[:, None]) + HAZE * haze[:, None]  # (n, 3)
        fcol = base[fi] * so.shade[pi, ff][:, None]
        cam = (so.faces[pi, ff] - campos) @ m.T  # (k, 4, 3)
        poly, kept = clip_near(cam)
        pts = _project(poly, spec)
        fcol = fcol[kept].round().astype(int).tolist()
        depth = dist[fi][kept]
        n_faces = len(fcol)
        # Halo around lit lamps, drawn just after the lamp's own faces.
        g = np.nonzero(glow[idx] & (z[idx] >= NEAR))[0]
        halos = []
        if len(g):
            gc = c[idx[g]]
            u = gc[:, 0] / gc[:, 2] * spec.fx + spec.cx
            w = gc[:, 1] / gc[:, 2] * spec.fy + spec.cy
            rad = np.clip(spec.fx * 0.45 / gc[:, 2], 1.0, 8.0)
            inside = (u > -rad) & (u < spec.width + rad) & (w > -rad) & (w < spec.height + rad)
            if inside.any():
                g = g[inside]
                cols = (color[idx[g]] * 0.6 + 255 * 0.4).round().astype(int).tolist()
                halos = [
                    ((int(round(a * _SCALE)), int(round(bb * _SCALE))), int(round(rr * _SCALE)), col)
                    for a, bb, rr, col in zip(u[inside], w[inside], rad[inside], cols, strict=True)
                ]
                depth = np.concatenate([depth, dist[g] - 1e-3])
        order = np.argsort(-depth, kind="stable").tolist()
        fill = cv2.fillConvexPoly
        for j in order:
            if j < n_faces:
                fill(img, pts[j], fcol[j], cv2.LINE_8, SHIFT)
            else:
                cc, rr, col = halos[j - n_faces]
                cv2.circle(img, cc, rr, col, -1, cv2.LINE_AA, SHIFT)


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------

_CACHE: list = [None, None, None]  # weakref to the last drive, its rig, its renderer


def _renderer(drive: Drive, rig: CameraRig) -> DriveRenderer:
    ref, cached_rig, r = _CACHE
    if ref is not None and ref() is drive and cached_rig == rig:
        return r
    r = DriveRenderer(drive, rig)
    _CACHE[:] = [weakref.ref(drive), rig, r]
    return r


def render_frame(drive: Drive, i: int, rig: CameraRig | None = None) -> dict[str, np.ndarray]:
    """Frame i of a drive in every camera of the rig: {camera: (H, W, 3) uint8 BGR}."""
    rig = rig or CameraRig.for_vehicle(drive.spec.vehicle)
    return _renderer(drive, rig).frame(int(i))


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG image")
    return buf.tobytes()


def render_drive_jpeg(drive: Drive, rig: CameraRig | None = None) -> dict[str, list[bytes]]:
    """Every frame of a drive in every camera, JPEG-encoded: {camera: [bytes per frame]}."""
    rig = rig or CameraRig.for_vehicle(drive.spec.vehicle)
    r = DriveRenderer(drive, rig)
    out: dict[str, list[bytes]] = {name: [] for name in rig.names}
    params = [cv2.IMWRITE_JPEG_QUALITY, int(rig.jpeg_quality)]
    for i in range(len(drive.t)):
        for name, img in r.frame(i).items():
            ok, buf = cv2.imencode(".jpg", img, params)
            if not ok:
                raise RuntimeError("OpenCV could not encode a JPEG image")
            out[name].append(buf.tobytes())
    return out
