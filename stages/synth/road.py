"""The synthetic road scene: a curved, graded, crowned road with potholes whose truth is exact.

World frame: right-handed, z up, metres. The centreline starts at the origin heading +x and
bends gently (one bend over 60 m, S-curves over long roads). Road coordinates are (s, t): s the arc
length along the centreline, t the lateral offset (positive to the left of the direction of travel).

The ground is `undamaged(s, t) - sum(feature depth)`. The undamaged surface carries everything
a real road has (longitudinal grade that changes, crown/cross-slope, a slow warp, unevenness,
macro-texture, curbs, grassy verges), so no single plane fits the whole road. Potholes and dips
are irregular bowls defined in world x/y around their centre:

    rim radius   R(phi) = r0 * (1 + sum_k a_k cos(k phi + phase_k)),   k = 2..10
    depth        d(rho, phi) = D * (1 - rho**p)**q * (1 + b rho cos(phi - psi)),  rho = r / R(phi) < 1

so the truth is analytic: area = 1/2 int R^2 dphi, volume = D int R^2 [I1 + b cos(phi-psi) I2] dphi
with I1 = B(2/p, q+1)/p and I2 = B(3/p, q+1)/p (Beta functions). The angular integrals are
trapezoid sums over 4096 angles, which are exact for these trigonometric polynomials. Large p with
small q gives steep walls, p ~ 2 a sloped bowl; b tilts the bottom. Patches are saw-cut rectangles,
flush or raised, with a linear bevel (also closed form). Depth is vertical, below the undamaged
surface, so it is independent of the crown, grade and texture underneath.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import beta as beta_fn

from stages.potholes.severity import severity_astm, severity_fhwa

N_RIM_ANGLES = 4096
POTHOLE_MIN_DEPTH_M = 0.013  # shallower bowls are "dips": not potholes (ASTM D6433 lower bound)
GROWTH_HEADROOM = 1.4  # features are spaced so a repeat survey may widen them by this factor
CURVE_PEAK = 1.5  # peak curvature / curvature_per_m
CURVE_WAVELENGTH_M = (200.0, 400.0)  # of the curvature's oscillation along the road

# ---------------------------------------------------------------------------------------------
# deterministic value noise (permutation lattice): no stored grids per scene, same on every call
# ---------------------------------------------------------------------------------------------

_LATTICE_BITS = 16
_LATTICE_MASK = (1 << _LATTICE_BITS) - 1
_lattice_rng = np.random.default_rng(20240613)
_PERM = _lattice_rng.permutation(1 << _LATTICE_BITS).astype(np.int64)
_VALUES = _lattice_rng.uniform(-1.0, 1.0, 1 << _LATTICE_BITS)
_VALUES32 = _VALUES.astype(np.float32)


def _salt_offsets(salt: int) -> tuple[int, int]:
    h = (salt * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) & 0xFFFFFFFFFFFFFFFF
    return h & _LATTICE_MASK, (h >> 32) & _LATTICE_MASK


def lattice(iu: np.ndarray, iv: np.ndarray, salt: int) -> np.ndarray:
    """Uniform [-1, 1) per integer lattice cell, a pure function of (iu, iv, salt); period 65536 cells."""
    ou, ov = _salt_offsets(salt)
    return _VALUES[(_PERM[(iu + ou) & _LATTICE_MASK] + iv + ov) & _LATTICE_MASK]


def value_noise(u: np.ndarray, v: np.ndarray, cell: float, salt: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] (float32) with lattice spacing `cell` (same units as u, v)."""
    gu = np.asarray(u, dtype=np.float64) * (1.0 / cell)
    gv = np.asarray(v, dtype=np.float64) * (1.0 / cell)
    fu = np.floor(gu)
    fv = np.floor(gv)
    ou, ov = _salt_offsets(salt)
    iu = fu.astype(np.int64)
    iv = fv.astype(np.int64)
    iu += ou
    iv += ov
    fu = (gu - fu).astype(np.float32)
    fv = (gv - fv).astype(np.float32)
    fu = fu * fu * (3.0 - 2.0 * fu)
    fv = fv * fv * (3.0 - 2.0 * fv)
    pa = _PERM[iu & _LATTICE_MASK]
    pb = _PERM[(iu + 1) & _LATTICE_MASK]
    pa += iv
    pb += iv
    n00 = _VALUES32[pa & _LATTICE_MASK]
    n10 = _VALUES32[pb & _LATTICE_MASK]
    pa += 1
    pb += 1
    n01 = _VALUES32[pa & _LATTICE_MASK]
    n11 = _VALUES32[pb & _LATTICE_MASK]
    r0 = n00 + (n10 - n00) * fu
    r1 = n01 + (n11 - n01) * fu
    return r0 + (r1 - r0) * fv


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ---------------------------------------------------------------------------------------------
# parameters and scene elements
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoadParams:
    length_m: float = 60.0
    width_m: float = 7.0
    lanes: int = 2
    seed: int = 0
    cross_slope: float = 0.02  # crown fall each side (one-way fall when lanes == 1)
    curvature_per_m: float = 0.002  # horizontal curvature scale (1/m): peaks at 1.5x, bends both ways on long roads
    n_potholes: int = 8  # true potholes (max depth >= 13 mm)
    n_low_severity: int = 2  # of those, 13-25 mm deep
    n_clustered: int = 3  # of those, placed as one tight cluster
    n_edge: int = 2  # of those, with the rim within 0.1-0.3 m of the road edge
    n_dips: int = 3  # depressions shallower than 13 mm: not potholes
    n_patches: int = 2  # saw-cut patches, raised or flush
    n_water: int = 1  # potholes filled with standing water (flat surface hides the depth)
    # other distresses and fixtures, drawn from a stream of their own after everything above, so a
    # road without them is bit for bit the road it always was
    n_manholes: int = 0  # utility lids: 0.6-0.7 m discs or squares, flat, sharp-edged, sunk/flush/raised
    n_ruts: int = 0  # wheel-path ruts along the road: 6-15 mm deep, 0.5-0.7 m wide, 8-14 m long
    n_depressions: int = 0  # wide (1.2-2.5 m), shallow (6-22 mm), smooth sags of intact pavement
    n_parked_cars: int = 2
    n_bushes: int = 10
    n_trees: int = 4
    n_cones: int = 1
    pole_spacing_m: float = 25.0
    curb_height_m: float = 0.13
    verge_width_m: float = 4.0
    grade: float | None = None  # mean longitudinal grade; None draws one in +-2% from the seed
    grade_change: float = 0.015  # amplitude of the grade variation along the road
    grade_wavelength_m: float = 70.0
    unevenness_m: float = 0.003  # long-wave surface unevenness amplitude
    texture_m: float = 0.0008  # asphalt macro-texture amplitude
    margin_m: float = 10.0  # scene extends this far before s=0 and beyond s=length

    def validate(self) -> None:
        if not (1.0 <= self.length_m <= 5000.0):
            raise ValueError(f"length_m must be in 1..5000, got {self.length_m}")
        if not (2.0 <= self.width_m <= 30.0):
            raise ValueError(f"width_m must be in 2..30, got {self.width_m}")
        if self.lanes < 1:
            raise ValueError(f"lanes must be >= 1, got {self.lanes}")
        if 2 * CURVE_PEAK * abs(self.curvature_per_m) * CURVE_WAVELENGTH_M[1] / (2 * math.pi) > 1.2:
            raise ValueError("curvature_per_m too large: the road would turn more than ~70 degrees")
        if abs(self.curvature_per_m) * CURVE_PEAK * (self.width_m / 2 + self.verge_width_m + 3) > 0.3:
            raise ValueError("curvature_per_m too large for this width: the road coordinates would fold")
        counts = ("n_potholes", "n_low_severity", "n_clustered", "n_edge", "n_dips", "n_patches", "n_water",
                  "n_parked_cars", "n_bushes", "n_trees", "n_cones", "n_manholes", "n_ruts", "n_depressions")
        for name in counts:
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if self.n_low_severity > self.n_potholes:
            raise ValueError("n_low_severity cannot exceed n_potholes")
        if self.n_clustered + self.n_edge > self.n_potholes:
            raise ValueError("n_clustered + n_edge cannot exceed n_potholes")
        if self.n_water > self.n_potholes - self.n_low_severity:
            raise ValueError("n_water cannot exceed the potholes deeper than 25 mm")


@dataclass(frozen=True)
class PotholeTruth:
    """One surface feature: a pothole, dip or depression (irregular bowl), a patch (bevelled rectangle),
    a manhole lid (flat disc or square, sharp edge) or a rut (a long trough along the road)."""

    pothole_id: int
    kind: str  # "pothole" | "dip" | "patch" | "depression" | "manhole" | "rut"
    x: float  # shape centre, world (the area centroid is in the truth row)
    y: float
    angle: float  # orientation of the feature's local u axis in the world (rad)
    radius_m: float = 0.0  # bowls: mean rim radius r0
    harmonics: tuple[tuple[int, float, float], ...] = ()  # bowls: (k, a_k, phase_k), k = 2..10
    depth_m: float = 0.0  # bowls: depth scale D
    wall_p: float = 2.0
    wall_q: float = 1.0
    tilt: float = 0.0  # bowls: b in (1 + b rho cos(phi - psi))
    tilt_dir: float = 0.0  # psi
    water_filled: bool = False
    water_z: float | None = None  # world z of the flat water surface when water_filled
    half_length_m: float = 0.0  # patches: half size along local u
    half_width_m: float = 0.0  # patches: half size along local v
    raise_m: float = 0.0  # patches: height above the undamaged surface (0 = flush)
    bevel_m: float = 0.03  # patches and lids: edge width; ruts: taper length at either end
    disc: bool = False  # manholes: a disc of radius_m (else a square of half size half_length_m)

    @property
    def is_bowl(self) -> bool:
        return self.kind in ("pothole", "dip", "depression")

    @property
    def is_disc(self) -> bool:
        return self.kind == "manhole" and self.disc

    @property
    def bound_radius(self) -> float:
        """A radius around (x, y) that contains the whole footprint."""
        if self.is_bowl:
            return self.radius_m * (1.0 + sum(abs(a) for _, a, _ in self.harmonics))
        if self.is_disc:
            return self.radius_m
        return math.hypot(self.half_length_m, self.half_width_m)

    @property
    def rut_depth_m(self) -> float:
        """Ruts: the mean over the rut's length of the depth under a straightedge laid across it (ASTM D6433)."""
        return self.depth_m * (2.0 * self.half_length_m - self.bevel_m) / (2.0 * self.half_length_m)

    def rim_radius(self, phi: np.ndarray) -> np.ndarray:
        r = np.ones_like(phi, dtype=np.float64)
        for k, a, ph in self.harmonics:
            r = r + a * np.cos(k * phi + ph)
        return self.radius_m * r

    def _local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx = x - self.x
        dy = y - self.y
        c, s = math.cos(self.angle), math.sin(self.angle)
        return c * dx + s * dy, -s * dx + c * dy

    def depth(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Depth below the undamaged surface (m, >= 0 for bowls, <= 0 for raised patches)."""
        u, v = self._local(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        if self.is_bowl:
            phi = np.arctan2(v, u)
            rho = np.hypot(u, v) / self.rim_radius(phi)
            inside = rho < 1.0
            rho_in = rho[inside]
            prof = (1.0 - rho_in ** self.wall_p) ** self.wall_q
            prof *= 1.0 + self.tilt * rho_in * np.cos(phi[inside] - self.tilt_dir)
            out = np.zeros_like(u)
            out[inside] = self.depth_m * prof
            return out
        if self.kind == "rut":
            across = np.clip(1.0 - (v / self.half_width_m) ** 2, 0.0, None) ** 2
            along = np.clip((self.half_length_m - np.abs(u)) / self.bevel_m, 0.0, 1.0)
            return self.depth_m * across * along * along * (3.0 - 2.0 * along)
        if self.is_disc:
            inner = self.radius_m - np.hypot(u, v)
            return self.depth_m * np.clip(inner / self.bevel_m, 0.0, 1.0)
        inner = np.minimum(self.half_length_m - np.abs(u), self.half_width_m - np.abs(v))
        if self.kind == "manhole":
            return self.depth_m * np.clip(inner / self.bevel_m, 0.0, 1.0)
        ramp = np.clip(inner / self.bevel_m, 0.0, 1.0) if self.bevel_m > 0 else (inner > 0).astype(np.float64)
        return -self.raise_m * ramp

    def footprint(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True inside the rim (bowls) or the saw-cut rectangle (patches)."""
        u, v = self._local(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        if self.is_bowl:
            return np.hypot(u, v) < self.rim_radius(np.arctan2(v, u))
        if self.is_disc:
            return np.hypot(u, v) < self.radius_m
        return (np.abs(u) < self.half_length_m) & (np.abs(v) < self.half_width_m)

    def rim_polygon(self, n: int = N_RIM_ANGLES) -> np.ndarray:
        """(n, 2) world x/y of the rim (bowls) or the rectangle corners (patches)."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        if self.is_bowl:
            phi = np.arange(n) * (2.0 * math.pi / n)
            r = self.rim_radius(phi)
            u, v = r * np.cos(phi), r * np.sin(phi)
        elif self.is_disc:
            phi = np.arange(n) * (2.0 * math.pi / n)
            u, v = self.radius_m * np.cos(phi), self.radius_m * np.sin(phi)
        else:
            a, b = self.half_length_m, self.half_width_m
            u, v = np.array([a, -a, -a, a]), np.array([b, b, -b, -b])
        return np.column_stack([self.x + c * u - s * v, self.y + s * u + c * v])

    def geometry(self) -> dict:
        """Exact planimetric truth: area, volume, max depth, area centroid, deepest point (world)."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        if self.is_bowl:
            n = N_RIM_ANGLES
            phi = np.arange(n) * (2.0 * math.pi / n)
            r = self.rim_radius(phi)
            two_pi = 2.0 * math.pi
            area = 0.5 * two_pi * float(np.mean(r**2))
            p, q, b = self.wall_p, self.wall_q, self.tilt
            i1 = beta_fn(2.0 / p, q + 1.0) / p
            i2 = beta_fn(3.0 / p, q + 1.0) / p
            volume = self.depth_m * two_pi * (float(np.mean(r**2)) * i1 + b * float(np.mean(r**2 * np.cos(phi - self.tilt_dir))) * i2)
            cu = two_pi * float(np.mean(r**3 * np.cos(phi))) / 3.0 / area
            cv = two_pi * float(np.mean(r**3 * np.sin(phi))) / 3.0 / area
            rho_star, g_star = _max_profile(p, q, b)
            max_depth = self.depth_m * g_star
            r_star = rho_star * float(self.rim_radius(np.array([self.tilt_dir]))[0])
            du, dv = r_star * math.cos(self.tilt_dir), r_star * math.sin(self.tilt_dir)
        elif self.kind == "rut":
            a, bb, taper = self.half_length_m, self.half_width_m, self.bevel_m
            area = 4.0 * a * bb
            volume = self.depth_m * (16.0 / 15.0) * bb * (2.0 * a - taper)
            cu = cv = du = dv = 0.0
            max_depth = self.depth_m
        elif self.kind == "manhole":
            w, h = self.bevel_m, self.depth_m
            if self.disc:
                r = self.radius_m
                area = math.pi * r * r
                volume = h * math.pi * (r * r - r * w + w * w / 3.0)
            else:
                a = bb = self.half_length_m
                area = 4.0 * a * bb
                volume = (4.0 * h / w) * (a * bb * w - (a + bb) * w * w / 2.0 + w**3 / 3.0)
            cu = cv = du = dv = 0.0
            max_depth = h
        else:
            a, bb, w, h = self.half_length_m, self.half_width_m, self.bevel_m, self.raise_m
            area = 4.0 * a * bb
            if w > 0:
                volume = -(4.0 * h / w) * (a * bb * w - (a + bb) * w * w / 2.0 + w**3 / 3.0)
            else:
                volume = -h * area
            cu = cv = du = dv = 0.0
            max_depth = -h
        return {
            "area_m2": area,
            "volume_m3": volume,
            "max_depth_m": max_depth,
            "centroid_xy": (self.x + c * cu - s * cv, self.y + s * cu + c * cv),
            "deepest_xy": (self.x + c * du - s * dv, self.y + s * du + c * dv),
        }


def _max_profile(p: float, q: float, b: float) -> tuple[float, float]:
    """argmax and max over rho in [0, 1] of (1 - rho^p)^q (1 + b rho): the deepest point's profile."""
    if b <= 0:
        return 0.0, 1.0
    rho = np.linspace(0.0, 1.0, 20001)
    g = (1.0 - rho**p) ** q * (1.0 + b * rho)
    i = int(np.argmax(g))
    lo, hi = rho[max(i - 1, 0)], rho[min(i + 1, len(rho) - 1)]
    for _ in range(60):  # golden-section refinement of the bracketing interval
        m1 = hi - (hi - lo) * 0.6180339887498949
        m2 = lo + (hi - lo) * 0.6180339887498949
        g1 = (1.0 - m1**p) ** q * (1.0 + b * m1)
        g2 = (1.0 - m2**p) ** q * (1.0 + b * m2)
        if g1 < g2:
            lo = m1
        else:
            hi = m2
    r = 0.5 * (lo + hi)
    return float(r), float((1.0 - r**p) ** q * (1.0 + b * r))


@dataclass(frozen=True)
class SceneObject:
    """Something standing on the ground: a car body part, pole, bush, tree trunk or crown, cone."""

    object_id: int
    kind: str  # "car" | "pole" | "bush" | "tree" | "cone"
    shape: str  # "box" | "cylinder" | "ellipsoid"
    x: float  # box/cylinder: bottom centre; ellipsoid: centre
    y: float
    z: float
    size: tuple[float, float, float]  # box: length, width, height; cylinder: r_bottom, r_top, height; ellipsoid: semi-axes
    yaw: float = 0.0
    color: tuple[int, int, int] = (128, 128, 128)

    @property
    def footprint_radius(self) -> float:
        if self.shape == "box":
            return 0.5 * math.hypot(self.size[0], self.size[1])
        if self.shape == "cylinder":
            return max(self.size[0], self.size[1])
        return max(self.size[0], self.size[1])

    def _local(self, xyz: np.ndarray) -> np.ndarray:
        d = xyz - np.array([self.x, self.y, self.z])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])

    def contains(self, xyz: np.ndarray, pad: float = 0.0) -> np.ndarray:
        """True for points inside the solid grown by `pad` metres."""
        p = self._local(np.asarray(xyz, dtype=np.float64).reshape(-1, 3))
        if self.shape == "box":
            lx, ly, lz = self.size
            return (np.abs(p[:, 0]) <= lx / 2 + pad) & (np.abs(p[:, 1]) <= ly / 2 + pad) & (p[:, 2] >= -pad) & (p[:, 2] <= lz + pad)
        if self.shape == "cylinder":
            r0, r1, h = self.size
            frac = np.clip(p[:, 2] / h, 0.0, 1.0)
            return (np.hypot(p[:, 0], p[:, 1]) <= r0 + (r1 - r0) * frac + pad) & (p[:, 2] >= -pad) & (p[:, 2] <= h + pad)
        a, b, c = (v + pad for v in self.size)
        return (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 + (p[:, 2] / c) ** 2 <= 1.0

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, triangles) of the solid's surface, outward-facing."""
        if self.shape == "box":
            lx, ly, lz = self.size
            v = np.array([[sx * lx / 2, sy * ly / 2, sz * lz] for sz in (0, 1) for sy in (-1, 1) for sx in (-1, 1)])
            t = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                          [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
        elif self.shape == "cylinder":
            r0, r1, h = self.size
            n = 16
            a = np.arange(n) * (2 * math.pi / n)
            ring0 = np.column_stack([r0 * np.cos(a), r0 * np.sin(a), np.zeros(n)])
            ring1 = np.column_stack([r1 * np.cos(a), r1 * np.sin(a), np.full(n, h)])
            v = np.vstack([ring0, ring1, [[0, 0, h]]])
            i = np.arange(n)
            j = (i + 1) % n
            side = np.vstack([np.column_stack([i, j, n + i]), np.column_stack([j, n + j, n + i])])
            top = np.column_stack([n + i, n + j, np.full(n, 2 * n)])
            t = np.vstack([side, top])
        else:
            nu, nv = 16, 9
            th = np.linspace(0, math.pi, nv)
            ph = np.arange(nu) * (2 * math.pi / nu)
            st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
            a, b, c = self.size
            v = np.column_stack([(a * st * np.cos(ph)).ravel(), (b * st * np.sin(ph)).ravel(), (c * ct * np.ones(nu)).ravel()])
            tris = []
            for r in range(nv - 1):
                for k in range(nu):
                    p00, p01 = r * nu + k, r * nu + (k + 1) % nu
                    p10, p11 = (r + 1) * nu + k, (r + 1) * nu + (k + 1) % nu
                    tris += [[p00, p10, p01], [p01, p10, p11]]
            t = np.array(tris)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        world = np.column_stack([self.x + cy * v[:, 0] - sy * v[:, 1], self.y + sy * v[:, 0] + cy * v[:, 1], self.z + v[:, 2]])
        return world, t.astype(np.int32)


# ---------------------------------------------------------------------------------------------
# the scene
# ---------------------------------------------------------------------------------------------


@dataclass
class RoadScene:
    params: RoadParams
    potholes: list[PotholeTruth]
    objects: list[SceneObject] = field(default_factory=list)
    shape: dict = field(default_factory=dict)  # random but fixed road-shape constants (from the seed)

    CENTERLINE_STEP_M = 0.02
    NEWTON_STEPS = 3

    def __post_init__(self) -> None:
        p = self.params
        self.s_min = -p.margin_m
        self.s_max = p.length_m + p.margin_m
        self.half_width = p.width_m / 2.0
        self.t_extent = self.half_width + p.verge_width_m + 3.0
        n = int(math.ceil((self.s_max - self.s_min) / self.CENTERLINE_STEP_M)) + 1
        self._s_grid = self.s_min + np.arange(n) * self.CENTERLINE_STEP_M
        th = self.heading(self._s_grid)
        i0 = int(round(-self.s_min / self.CENTERLINE_STEP_M))
        cx = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(th[1:]) + np.cos(th[:-1])) * self.CENTERLINE_STEP_M)])
        cy = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(th[1:]) + np.sin(th[:-1])) * self.CENTERLINE_STEP_M)])
        self._cx = cx - cx[i0]
        self._cy = cy - cy[i0]
        self._frame_tables = (self._cx, self._cy, np.cos(th), np.sin(th), self.curvature(self._s_grid))
        self._frame_slopes = tuple(np.append(np.diff(a), 0.0) for a in self._frame_tables)
        self._features_by_id = {f.pothole_id: f for f in self.potholes}

    # --- centreline and road coordinates ------------------------------------------------------

    def curvature(self, s: np.ndarray) -> np.ndarray:
        """1.5 k0 cos(w s + phase): one gentle bend over a short road, S-curves over a long one."""
        sh = self.shape
        w = 2 * math.pi / sh["curve_wavelength"]
        return CURVE_PEAK * self.params.curvature_per_m * np.cos(w * np.asarray(s, dtype=np.float64) + sh["curve_phase"])

    def heading(self, s: np.ndarray) -> np.ndarray:
        """Heading (rad from +x): the integral of the curvature, 0 at s = 0."""
        sh = self.shape
        w = 2 * math.pi / sh["curve_wavelength"]
        s = np.asarray(s, dtype=np.float64)
        k = CURVE_PEAK * self.params.curvature_per_m
        return k / w * (np.sin(w * s + sh["curve_phase"]) - math.sin(sh["curve_phase"]))

    def _frame(self, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """Centreline x, y, cos/sin heading and curvature at s, interpolated on the 2 cm grid."""
        g = (np.asarray(s, dtype=np.float64) - self.s_min) * (1.0 / self.CENTERLINE_STEP_M)
        i = np.clip(np.floor(g), 0, len(self._s_grid) - 2).astype(np.int64)
        f = g - i
        return tuple(a[i] + f * d[i] for a, d in zip(self._frame_tables, self._frame_slopes))

    def centerline(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y and heading (rad) of the centreline at arc length s."""
        s = np.asarray(s, dtype=np.float64)
        cx, cy, _, _, _ = self._frame(s)
        return cx, cy, self.heading(s)

    def to_world(self, s, t) -> tuple[np.ndarray, np.ndarray]:
        cx, cy, ct, st, _ = self._frame(s)
        t = np.asarray(t, dtype=np.float64)
        return cx - t * st, cy + t * ct

    def to_road(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(s, t) of world points: Newton on the foot-point condition (inverse of to_world to ~1e-8 m)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        s = np.interp(x, self._cx, self._s_grid)  # the centreline never turns past 90 degrees
        t = np.zeros_like(s)
        for _ in range(self.NEWTON_STEPS):  # the last step moves s by ~1e-7 m: t is final to ~1e-12 m
            cx, cy, ct, st, k = self._frame(s)
            dx, dy = x - cx, y - cy
            t = -dx * st + dy * ct
            s = s + (dx * ct + dy * st) / (1.0 - k * t)
        return s, t

    def road_mask(self, x, y) -> np.ndarray:
        """True on the carriageway (between the curbs)."""
        _, t = self.to_road(x, y)
        return np.abs(t) <= self.half_width

    # --- surface --------------------------------------------------------------------------------

    _SURFACE_NOISE = {"uneven_long": (1.7, 1, True), "uneven_mid": (0.45, 2, True), "tex_fine": (0.012, 3, False),
                      "tex_mid": (0.035, 4, False)}  # name: (cell m, salt offset, clipped to the carriageway)

    def surface_noise(self, s: np.ndarray, t: np.ndarray, fields=tuple(_SURFACE_NOISE)) -> dict[str, np.ndarray]:
        """The noise fields the surface is made of; the albedo reuses them (aggregate relief shows in colour)."""
        salt = self.shape["salt"]
        tc = np.clip(t, -self.half_width, self.half_width)
        out = {}
        for name in fields:
            cell, k, clipped = self._SURFACE_NOISE[name]
            out[name] = value_noise(s, tc if clipped else t, cell, salt + k)
        return out

    def _road_profile(self, s: np.ndarray, t: np.ndarray, noise: dict | None = None) -> np.ndarray:
        """Smooth carriageway surface (grade, crown, warp, unevenness) at road coords; no texture."""
        p, sh = self.params, self.shape
        wg = 2 * math.pi / p.grade_wavelength_m
        z = sh["grade"] * s - p.grade_change / wg * (np.cos(wg * s + sh["grade_phase"]) - math.cos(sh["grade_phase"]))
        if p.lanes >= 2:
            r = 0.4
            z = z - p.cross_slope * (np.sqrt(t * t + r * r) - r)
        else:
            z = z - p.cross_slope * t
        z = z + sh["warp"] * np.sin(2 * math.pi * s / sh["warp_wavelength"] + sh["warp_phase"]) * t
        if noise is None:
            noise = self.surface_noise(s, t, ("uneven_long", "uneven_mid"))
        return z + p.unevenness_m * (0.7 * noise["uneven_long"] + 0.3 * noise["uneven_mid"])

    def _undamaged_st(self, s: np.ndarray, t: np.ndarray, noise: dict | None = None) -> np.ndarray:
        p, sh = self.params, self.shape
        hw = self.half_width
        noise = noise if noise is not None else self.surface_noise(s, t)
        z = self._road_profile(s, np.clip(t, -hw, hw), noise)
        z += p.texture_m * (0.65 * noise["tex_fine"] + 0.35 * noise["tex_mid"])
        e = np.abs(t) - hw  # distance outside the carriageway edge
        off = e > 0
        if np.any(off):
            eo = e[off]
            so, to = s[off], t[off]
            salt = sh["salt"]
            curb = p.curb_height_m * _smoothstep(eo / 0.03)
            verge = _smoothstep((eo - 0.18) / 0.08)
            grass = 0.02 + 0.015 * value_noise(so, to, 0.6, salt + 5) + 0.006 * value_noise(so, to, 0.15, salt + 6)
            z[off] += curb + verge * (grass - 0.02 * np.maximum(eo - 0.26, 0.0))
        return z

    def undamaged_height(self, x, y) -> np.ndarray:
        """Ground z without potholes, dips and patches: the reference the truth depths are below."""
        s, t = self.to_road(x, y)
        return self._undamaged_st(s, t)

    FEATURE_CELL_M = 0.25

    def _feature_cells(self) -> tuple[np.ndarray, float, float]:
        """World-aligned raster of which features (bit k = self.potholes[k]) may touch each 25 cm cell."""
        if not hasattr(self, "_feature_raster"):
            c = self.FEATURE_CELL_M
            if self.potholes:
                lo = np.min([[f.x - f.bound_radius, f.y - f.bound_radius] for f in self.potholes], axis=0) - c
                hi = np.max([[f.x + f.bound_radius, f.y + f.bound_radius] for f in self.potholes], axis=0) + c
            else:
                lo, hi = np.zeros(2), np.full(2, c)
            shape = (int(math.ceil((hi[0] - lo[0]) / c)) + 1, int(math.ceil((hi[1] - lo[1]) / c)) + 1)
            bits = [np.zeros(shape, dtype=np.uint64) for _ in range((len(self.potholes) + 63) // 64 or 1)]
            for k, f in enumerate(self.potholes):
                i0, i1 = (int(math.floor((v - lo[0]) / c)) for v in (f.x - f.bound_radius, f.x + f.bound_radius))
                j0, j1 = (int(math.floor((v - lo[1]) / c)) for v in (f.y - f.bound_radius, f.y + f.bound_radius))
                bits[k // 64][i0:i1 + 1, j0:j1 + 1] |= np.uint64(1 << (k % 64))
            self._feature_raster = (bits, float(lo[0]), float(lo[1]))
        return self._feature_raster

    def feature_depth(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Summed feature depth (m, negative where patches are raised) and the feature id (-1 none)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        shape = np.broadcast(x, y).shape
        x, y = np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()
        depth = np.zeros(len(x))
        ids = np.full(len(x), -1, dtype=np.int32)
        if self.potholes:
            bits, x0, y0 = self._feature_cells()
            c = self.FEATURE_CELL_M
            i = np.floor((x - x0) / c).astype(np.int64)
            j = np.floor((y - y0) / c).astype(np.int64)
            cand = np.flatnonzero((i >= 0) & (i < bits[0].shape[0]) & (j >= 0) & (j < bits[0].shape[1]))
            ic, jc = i[cand], j[cand]
            for word, raster in enumerate(bits):
                w = raster[ic, jc]
                busy = w != 0
                cw, w = cand[busy], w[busy]
                for k in range(64 * word, min(64 * word + 64, len(self.potholes))):
                    sel = cw[(w & np.uint64(1 << (k % 64))) != 0]
                    if len(sel) == 0:
                        continue
                    f = self.potholes[k]
                    depth[sel] += f.depth(x[sel], y[sel])
                    ids[sel[f.footprint(x[sel], y[sel])]] = f.pothole_id
        return depth.reshape(shape), ids.reshape(shape)

    def height(self, x, y) -> np.ndarray:
        """Ground z at world x, y: surface with crown, grade, texture, curbs, verges, potholes, patches."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        s, t = self.to_road(x, y)
        return self.height_st(s, t, x, y)

    def height_st(self, s: np.ndarray, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """height() for points whose road coordinates (s, t) are already known (no inversion)."""
        depth, _ = self.feature_depth(x, y)
        return self._undamaged_st(s, t) - depth

    def water_surface(self, x, y) -> np.ndarray:
        """z of standing water at x, y (flat per pothole), NaN where there is none."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        out = np.full(np.broadcast(x, y).shape, np.nan)
        for f in self.potholes:
            if not f.water_filled:
                continue
            rb = f.bound_radius
            sel = np.flatnonzero((np.abs(x - f.x) < rb) & (np.abs(y - f.y) < rb))
            if len(sel) == 0:
                continue
            xs, ys = x.flat[sel], y.flat[sel]
            inside = f.footprint(xs, ys)
            wet = inside & (self.height(xs, ys) < f.water_z)
            out.flat[sel[wet]] = f.water_z
        return out

    # --- truth ------------------------------------------------------------------------------------

    def truth_table(self) -> list[dict]:
        """One row per feature with exact (analytic) geometry; see the module docstring.

        pothole_id, kind (pothole | dip | patch), is_pothole (max depth >= 13 mm and not a dip/patch),
        x, y: area centroid of the footprint (world m); z: undamaged surface there; s, t: road coords;
        max_depth_m, mean_depth_m (= volume / area): vertical, below the undamaged surface (negative
        for raised patches); area_m2: planimetric, where depth > 0; volume_m3: integral of depth over
        the area; diameter_m = sqrt(4 area / pi); length_m / width_m: rim extents along / across the
        road heading at the centroid; deepest_x/y; severity_fhwa, severity_astm ("none" unless a
        pothole); water_filled, water_z (flat water surface, world z); steep_walls (profile p >= 4).
        """
        rows = []
        for f in self.potholes:
            g = f.geometry()
            cx, cy = g["centroid_xy"]
            s_c, _ = self.to_road(np.array([cx]), np.array([cy]))
            th = float(self.heading(s_c)[0])
            rim = f.rim_polygon()
            along = rim[:, 0] * math.cos(th) + rim[:, 1] * math.sin(th)
            across = -rim[:, 0] * math.sin(th) + rim[:, 1] * math.cos(th)
            area = g["area_m2"]
            diameter = math.sqrt(4.0 * area / math.pi)
            max_depth = g["max_depth_m"]
            is_pothole = f.kind == "pothole" and max_depth >= POTHOLE_MIN_DEPTH_M
            s_t = self.to_road(np.array([cx]), np.array([cy]))
            rows.append({
                "pothole_id": f.pothole_id,
                "kind": f.kind,
                "is_pothole": bool(is_pothole),
                "x": cx,
                "y": cy,
                "z": float(self.undamaged_height(np.array([cx]), np.array([cy]))[0]),
                "s": float(s_t[0][0]),
                "t": float(s_t[1][0]),
                "max_depth_m": max_depth,
                "mean_depth_m": float(g["volume_m3"] / area),
                "area_m2": area,
                "volume_m3": float(g["volume_m3"]),
                "diameter_m": diameter,
                "length_m": float(np.ptp(along)),
                "width_m": float(np.ptp(across)),
                "deepest_x": g["deepest_xy"][0],
                "deepest_y": g["deepest_xy"][1],
                "severity_fhwa": severity_fhwa(max_depth) if is_pothole else "none",
                "severity_astm": severity_astm(max_depth, diameter) if is_pothole else "none",
                "water_filled": bool(f.water_filled),
                "water_z": float(f.water_z) if f.water_filled else None,
                "steep_walls": bool(f.is_bowl and f.wall_p >= 4.0),
            })
        return rows

    def heightfield(self, res_m: float = 0.02) -> dict[str, np.ndarray]:
        """The true ground as a world-aligned raster over the sampled road (s in 0..length).

        Keys: x0, y0, res_m, x (nx,), y (ny,) cell centres; z (ny, nx) ground z, NaN off the road
        and verges; depth (feature depth below the undamaged surface); feature_id (-1 none);
        road_mask (carriageway); water_z (NaN where no standing water).
        """
        if res_m <= 0:
            raise ValueError(f"res_m must be > 0, got {res_m}")
        s_edge = np.linspace(0.0, self.params.length_m, 64)
        t_edge = self.half_width + self.params.verge_width_m
        xs, ys = [], []
        for tt in (-t_edge, t_edge):
            x, y = self.to_world(s_edge, np.full_like(s_edge, tt))
            xs.append(x)
            ys.append(y)
        x0, x1 = float(np.min(xs)), float(np.max(xs))
        y0, y1 = float(np.min(ys)), float(np.max(ys))
        gx = x0 + res_m * (np.arange(int(math.ceil((x1 - x0) / res_m)) + 1))
        gy = y0 + res_m * (np.arange(int(math.ceil((y1 - y0) / res_m)) + 1))
        X, Y = np.meshgrid(gx, gy)
        s, t = self.to_road(X.ravel(), Y.ravel())
        undamaged = self._undamaged_st(s, t)
        depth, ids = self.feature_depth(X.ravel(), Y.ravel())
        inside = (s >= 0) & (s <= self.params.length_m) & (np.abs(t) <= t_edge)
        z = np.where(inside, undamaged - depth, np.nan)
        water = self.water_surface(X.ravel(), Y.ravel())
        shp = X.shape
        return {
            "x0": np.float64(x0), "y0": np.float64(y0), "res_m": np.float64(res_m),
            "x": gx, "y": gy,
            "z": z.reshape(shp).astype(np.float32),
            "depth": np.where(inside, depth, 0.0).reshape(shp).astype(np.float32),
            "feature_id": np.where(inside, ids, -1).reshape(shp).astype(np.int32),
            "road_mask": (inside & (np.abs(t) <= self.half_width)).reshape(shp),
            "water_z": water.reshape(shp).astype(np.float32),
        }

    # --- appearance and mesh ---------------------------------------------------------------------

    def ground_albedo_st(self, s: np.ndarray, t: np.ndarray, x: np.ndarray, y: np.ndarray,
                         z: np.ndarray | None = None, noise: dict | None = None) -> np.ndarray:
        """Ground colour at known road coordinates; with z, points on standing water are coloured as water.

        `noise` is surface_noise(s, t) when the caller has it already (the cloud sampler does).
        Grain at 6, 12 and 35 mm plus 0.45 m blotches: contrast at every scale a feature detector uses.
        """
        salt = self.shape["salt"] + 100
        hw = self.half_width
        if noise is None:
            noise = self.surface_noise(s, t, ("uneven_mid", "tex_fine", "tex_mid"))
        n_fine = value_noise(s, t, 0.006, salt)
        grain = 0.45 * n_fine + 0.35 * noise["tex_fine"] + 0.2 * noise["tex_mid"]
        blotch = noise["uneven_mid"]
        grey = 88.0 + 28.0 * grain + 10.0 * blotch
        stones = lattice(np.floor(s / 0.008).astype(np.int64), np.floor(t / 0.008).astype(np.int64), salt + 4)
        grey = np.where(stones > 0.86, grey + 70.0, np.where(stones < -0.9, grey - 35.0, grey))
        rgb = np.stack([grey, grey, grey * 1.02], axis=-1)
        # lane markings: solid edge lines, dashed lane dividers (3 m line, 6 m gap), worn
        paint = np.abs(np.abs(t) - (hw - 0.25)) < 0.06
        lanes = max(self.params.lanes, 1)
        for k in range(1, lanes):
            t_div = -hw + k * self.params.width_m / lanes
            paint |= (np.abs(t - t_div) < 0.06) & (np.mod(s, 9.0) < 3.0)
        paint = np.flatnonzero(paint)
        paint = paint[value_noise(s[paint], t[paint], 0.05, salt + 5) > -0.55]
        rgb[paint] = np.array([225.0, 225.0, 215.0]) + 15.0 * grain[paint, None]
        # patches darker and smoother, pothole interiors brown-grey loose aggregate
        depth, ids = self.feature_depth(x, y)
        inside = np.flatnonzero(ids >= 0)
        for f in self.potholes:
            on = inside[ids[inside] == f.pothole_id]
            if len(on) == 0:
                continue
            if f.kind == "patch":
                rgb[on] = (52.0 + 10.0 * grain[on])[:, None] * np.array([1.0, 1.0, 1.03])
            elif f.kind == "manhole":  # cast iron with a cast grid pattern
                u, v = f._local(x[on], y[on])
                bars = (np.mod(u, 0.06) < 0.015) | (np.mod(v, 0.06) < 0.015)
                rgb[on] = (62.0 + 8.0 * grain[on] + 14.0 * bars)[:, None] * np.array([1.0, 1.0, 1.06])
            elif f.kind == "pothole":
                dd = np.clip(depth[on] / max(f.depth_m, 1e-6), 0, 1)
                base = 105.0 + 30.0 * grain[on] - 35.0 * dd
                rgb[on] = base[:, None] * np.array([1.08, 1.0, 0.9])
        # curbs (concrete) and verges (grass with dirt)
        e = np.abs(t) - hw
        curb = (e > 0) & (e < 0.2)
        rgb[curb] = (165.0 + 20.0 * grain[curb])[:, None] * np.array([1.0, 1.0, 0.98])
        verge = e >= 0.2
        g = value_noise(s[verge], t[verge], 0.25, salt + 6)
        gf = n_fine[verge]
        rgb[verge] = np.column_stack([70 + 20 * g + 15 * gf, 110 + 30 * g + 20 * gf, 45 + 10 * g + 10 * gf])
        if z is not None:
            water = self.water_surface(x, y)
            wet = np.isfinite(water) & (np.abs(z - np.nan_to_num(water)) < 0.01)
            rgb[wet] = np.array([48.0, 58.0, 70.0]) + 12.0 * blotch[wet, None]
        return np.clip(rgb, 0, 255).astype(np.uint8)

    def albedo(self, xyz) -> np.ndarray:
        """(N, 3) uint8 deterministic colour of scene points (ground texture, markings, objects)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        s, t = self.to_road(xyz[:, 0], xyz[:, 1])
        rgb = np.empty((len(xyz), 3), np.uint8)
        on_object = np.zeros(len(xyz), bool)
        if self.objects:
            near = np.flatnonzero(self._near_objects(s, t))
            ground = self.height_st(s[near], t[near], xyz[near, 0], xyz[near, 1])
            above = near[xyz[near, 2] > ground + 0.02]
            if len(above):
                pts = xyz[above]
                shade = value_noise(pts[:, 0] + pts[:, 2], pts[:, 1] - pts[:, 2], 0.05, self.shape["salt"] + 200)
                pad = 0.03
                for obj in self.objects:  # later objects win where solids overlap
                    r = obj.footprint_radius + 2 * pad  # contains() is inside this square
                    cand = np.flatnonzero((np.abs(pts[:, 0] - obj.x) <= r) & (np.abs(pts[:, 1] - obj.y) <= r))
                    hit = cand[obj.contains(pts[cand], pad=pad)] if len(cand) else cand
                    if len(hit):
                        col = np.array(obj.color, dtype=np.float64) * (1.0 + 0.12 * shade[hit, None])
                        rgb[above[hit]] = np.clip(col, 0, 255).astype(np.uint8)
                        on_object[above[hit]] = True
        rest = np.flatnonzero(~on_object)  # ground colour only where no object claimed the point
        if len(rest):
            rgb[rest] = self.ground_albedo_st(s[rest], t[rest], xyz[rest, 0], xyz[rest, 1], xyz[rest, 2])
        return rgb

    OBJECT_CELL_M = 0.25

    def _near_objects(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """True for road coordinates within ~a cell of some object's footprint (a cached coarse raster)."""
        if not hasattr(self, "_object_cells"):
            c = self.OBJECT_CELL_M
            ns = int(math.ceil((self.s_max - self.s_min) / c)) + 1
            nt = int(math.ceil(2 * self.t_extent / c)) + 1
            cells = np.zeros((ns, nt), dtype=bool)
            gs = self.s_min + c * np.arange(ns)
            gt = -self.t_extent + c * np.arange(nt)
            for obj in self.objects:
                so, to = (float(v[0]) for v in self.to_road(np.array([obj.x]), np.array([obj.y])))
                r = obj.footprint_radius + 2 * c
                i0, i1 = np.searchsorted(gs, [so - r, so + r])
                j0, j1 = np.searchsorted(gt, [to - r, to + r])
                cells[max(i0 - 1, 0):i1 + 1, max(j0 - 1, 0):j1 + 1] = True
            self._object_cells = cells
        cells = self._object_cells
        i = np.floor((s - self.s_min) / self.OBJECT_CELL_M).astype(np.int64)
        j = np.floor((t + self.t_extent) / self.OBJECT_CELL_M).astype(np.int64)
        ok = (i >= 0) & (i < cells.shape[0]) & (j >= 0) & (j < cells.shape[1])
        out = np.zeros(len(s), dtype=bool)
        out[ok] = cells[i[ok], j[ok]]
        return out

    def mesh_parts(self, res_m: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """mesh() plus, per triangle, the object index it belongs to (-1 for the ground)."""
        if res_m <= 0:
            raise ValueError(f"res_m must be > 0, got {res_m}")
        ns = int(math.ceil((self.s_max - self.s_min) / res_m)) + 1
        nt = int(math.ceil(2 * self.t_extent / res_m)) + 1
        S, T = np.meshgrid(np.linspace(self.s_min, self.s_max, ns), np.linspace(-self.t_extent, self.t_extent, nt))
        S, T = S.ravel(), T.ravel()
        x, y = self.to_world(S, T)
        z = self.height_st(S, T, x, y)
        water = self.water_surface(x, y)
        z = np.where(np.isfinite(water), np.maximum(z, np.nan_to_num(water)), z)
        verts = [np.column_stack([x, y, z])]
        colors = [self.ground_albedo_st(S, T, x, y, z)]
        i = np.arange(nt - 1)[:, None] * ns + np.arange(ns - 1)[None, :]
        i = i.ravel()
        tris = [np.vstack([np.column_stack([i, i + 1, i + ns]), np.column_stack([i + 1, i + ns + 1, i + ns])]).astype(np.int32)]
        owner = [np.full(len(tris[0]), -1, dtype=np.int32)]
        base = len(x)
        for k, obj in enumerate(self.objects):
            v, t = obj.mesh()
            verts.append(v)
            tris.append(t + base)
            colors.append(np.tile(np.array(obj.color, dtype=np.uint8), (len(v), 1)))
            owner.append(np.full(len(t), k, dtype=np.int32))
            base += len(v)
        return np.vstack(verts), np.vstack(tris), np.vstack(colors), np.concatenate(owner)

    def mesh(self, res_m: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Whole scene as a triangle mesh: ground grid (water as flat surfaces) plus objects."""
        v, t, c, _ = self.mesh_parts(res_m)
        return v, t, c

    def feature(self, pothole_id: int) -> PotholeTruth:
        return self._features_by_id[pothole_id]


# ---------------------------------------------------------------------------------------------
# generation
# ---------------------------------------------------------------------------------------------


def _draw_shape(rng: np.random.Generator, params: RoadParams) -> dict:
    grade = params.grade if params.grade is not None else float(rng.uniform(-0.02, 0.02))
    return {
        "grade": grade,
        "grade_phase": float(rng.uniform(0, 2 * math.pi)),
        "curve_wavelength": float(rng.uniform(CURVE_WAVELENGTH_M[0], CURVE_WAVELENGTH_M[1])),
        "curve_phase": float(rng.uniform(-0.4, 0.4)),
        "warp": float(rng.uniform(0.003, 0.006)),
        "warp_wavelength": float(rng.uniform(30.0, 60.0)),
        "warp_phase": float(rng.uniform(0, 2 * math.pi)),
        "salt": int(rng.integers(1, 2**31 - 1)),
    }


def _harmonics(rng: np.random.Generator, irregularity: float) -> tuple[tuple[int, float, float], ...]:
    """Rim harmonics k = 2..10: an elongation, lobes, and a ragged edge (sum of |a_k| <= 0.45)."""
    amps = np.array([rng.uniform(0.05, 0.30), rng.uniform(0.0, 0.12), rng.uniform(0.0, 0.08), rng.uniform(0.0, 0.05)]
                    + [rng.uniform(0.0, 0.03) * 6.0 / k for k in range(6, 11)])
    amps *= irregularity
    total = float(np.sum(amps))
    if total > 0.45:
        amps *= 0.45 / total
    return tuple((k, float(a), float(rng.uniform(0, 2 * math.pi))) for k, a in zip(range(2, 11), amps))


def make_bowl(rng: np.random.Generator, pothole_id: int, kind: str, x: float, y: float, diameter_m: float,
              depth_m: float, steep: bool) -> PotholeTruth:
    """An irregular bowl whose rim area equals that of a circle of `diameter_m`, of depth scale `depth_m`."""
    harm = _harmonics(rng, 1.0 if kind == "pothole" else 0.5)
    r0 = diameter_m / 2.0 / math.sqrt(1.0 + 0.5 * sum(a * a for _, a, _ in harm))
    if kind in ("dip", "depression"):
        p, q, tilt = 2.0, 2.0, 0.0
    elif steep:
        p, q, tilt = float(rng.uniform(4.0, 10.0)), float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.0, 0.3))
    else:
        p, q, tilt = float(rng.uniform(1.6, 2.6)), float(rng.uniform(1.0, 2.0)), float(rng.uniform(0.0, 0.35))
    return PotholeTruth(pothole_id=pothole_id, kind=kind, x=x, y=y, angle=float(rng.uniform(0, 2 * math.pi)),
                        radius_m=r0, harmonics=harm, depth_m=depth_m, wall_p=p, wall_q=q, tilt=tilt,
                        tilt_dir=float(rng.uniform(0, 2 * math.pi)))


class _Placer:
    """Rejection placement of non-overlapping features on the carriageway, away from parked cars."""

    def __init__(self, scene: RoadScene, rng: np.random.Generator, blocked: list[tuple[float, float, float]]):
        self.scene = scene
        self.rng = rng
        self.taken: list[tuple[float, float, float]] = list(blocked)  # (x, y, radius)

    def free(self, x: float, y: float, r: float, gap: float = 0.08) -> bool:
        return all(math.hypot(x - ox, y - oy) > r + orad + gap for ox, oy, orad in self.taken)

    def claim(self, x: float, y: float, r: float) -> bool:
        if self.free(x, y, r):
            self.taken.append((x, y, r))
            return True
        return False

    def place_at_edge(self, bowl: PotholeTruth, r: float, side: float, gap: float, tries: int = 200):
        """The bowl moved so its rim comes within `gap` of the curb on `side` (+1 left, -1 right)."""
        scene, hw = self.scene, self.scene.half_width
        L = scene.params.length_m
        for _ in range(tries):
            s = np.array([float(self.rng.uniform(1.0, L - 1.0))])
            t = np.array([side * (hw - gap - bowl.bound_radius)])
            for _step in range(2):  # the rim's lateral reach depends a little on where the road bends
                x, y = scene.to_world(s, t)
                rim = replace(bowl, x=float(x[0]), y=float(y[0])).rim_polygon(720)
                reach = float(np.max(side * scene.to_road(rim[:, 0], rim[:, 1])[1]))
                t = t - side * (reach - (hw - gap))
            x, y = scene.to_world(s, t)
            if self.claim(float(x[0]), float(y[0]), r):
                return replace(bowl, x=float(x[0]), y=float(y[0]))
        return None

    def place(self, r: float, s_range: tuple[float, float], t_range: tuple[float, float], tries: int = 400):
        hw = self.scene.half_width
        for _ in range(tries):
            s = float(self.rng.uniform(*s_range))
            t = float(self.rng.uniform(*t_range))
            if abs(t) + r > hw - 0.05:
                continue
            x, y = self.scene.to_world(np.array([s]), np.array([t]))
            x, y = float(x[0]), float(y[0])
            if self.free(x, y, r):
                self.taken.append((x, y, r))
                return x, y
        return None


def _stratified(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """n log-spaced draws covering [lo, hi] (one per stratum, shuffled)."""
    if n == 0:
        return np.zeros(0)
    u = (np.arange(n) + rng.uniform(0, 1, n)) / n
    vals = np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo)))
    return vals[rng.permutation(n)]


def make_road(params: RoadParams) -> RoadScene:
    """A deterministic scene from `params` (same params, same scene, bit for bit)."""
    params.validate()
    rng = np.random.default_rng(np.random.SeedSequence([params.seed, 3]))
    scene = RoadScene(params=params, potholes=[], objects=[], shape=_draw_shape(rng, params))
    L, hw = params.length_m, scene.half_width
    objects: list[SceneObject] = []
    blocked: list[tuple[float, float, float]] = []

    def ground_z(s: float, t: float) -> float:
        x, y = scene.to_world(np.array([s]), np.array([t]))
        return float(scene._undamaged_st(np.array([s]), np.array([t]))[0]), float(x[0]), float(y[0])

    # parked cars along the curbs, on either side
    car_colors = [(160, 20, 25), (25, 45, 120), (200, 200, 205), (30, 30, 32), (90, 95, 100), (210, 180, 40)]
    s_cars = []
    for _ in range(params.n_parked_cars):
        for _try in range(100):
            s = float(rng.uniform(2.0, max(L - 2.0, 2.5)))
            if all(abs(s - o) > 6.0 for o in s_cars):
                break
        s_cars.append(s)
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        length, width = float(rng.uniform(4.1, 4.8)), float(rng.uniform(1.72, 1.9))
        t = side * (hw - 0.25 - width / 2)
        z, x, y = ground_z(s, t)
        yaw = float(scene.heading(np.array([s]))[0] + rng.normal(0, 0.02))
        color = car_colors[int(rng.integers(len(car_colors)))]
        cid = len(objects)
        objects.append(SceneObject(cid, "car", "box", x, y, z + 0.22, (length, width, 0.78), yaw, color))
        back = -0.08 * length
        cx, cy = x + back * math.cos(yaw), y + back * math.sin(yaw)
        objects.append(SceneObject(cid + 1, "car", "box", cx, cy, z + 1.0, (0.55 * length, 0.9 * width, 0.45), yaw,
                                   tuple(int(c * 0.8) for c in color)))
        blocked.append((x, y, 0.5 * length + 0.2))
    # traffic cones on the road
    for _ in range(params.n_cones):
        s, t = float(rng.uniform(1.0, L - 1.0)), float(rng.uniform(-hw + 0.5, hw - 0.5))
        z, x, y = ground_z(s, t)
        objects.append(SceneObject(len(objects), "cone", "cylinder", x, y, z, (0.16, 0.03, 0.55), 0.0, (240, 90, 20)))
        blocked.append((x, y, 0.3))
    # poles on the verge, bushes and trees behind the curb
    n_poles = int(L // params.pole_spacing_m) + 1 if params.pole_spacing_m > 0 else 0
    pole_side = 1.0 if rng.uniform() < 0.5 else -1.0
    for k in range(n_poles):
        s = min(k * params.pole_spacing_m + float(rng.uniform(0.0, 3.0)), L)
        t = pole_side * (hw + 0.6)
        z, x, y = ground_z(s, t)
        objects.append(SceneObject(len(objects), "pole", "cylinder", x, y, z - 0.1, (0.09, 0.07, 7.5), 0.0, (120, 122, 125)))
    vw = params.verge_width_m
    for _ in range(params.n_bushes):
        s = float(rng.uniform(0.0, L))
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        a, b, c = float(rng.uniform(0.4, 1.0)), float(rng.uniform(0.4, 1.0)), float(rng.uniform(0.3, 0.8))
        t = side * (hw + 0.4 + max(a, b) + float(rng.uniform(0.0, max(vw - 0.8 - 2 * max(a, b), 0.01))))
        z, x, y = ground_z(s, t)
        objects.append(SceneObject(len(objects), "bush", "ellipsoid", x, y, z + 0.6 * c, (a, b, c),
                                   float(rng.uniform(0, math.pi)), (45, int(rng.integers(80, 110)), 35)))
    for _ in range(params.n_trees):
        s = float(rng.uniform(0.0, L))
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        t = side * (hw + vw - float(rng.uniform(0.3, 1.2)))
        z, x, y = ground_z(s, t)
        h = float(rng.uniform(2.5, 4.0))
        objects.append(SceneObject(len(objects), "tree", "cylinder", x, y, z - 0.1, (0.18, 0.14, h + 0.3), 0.0, (85, 65, 45)))
        cr = float(rng.uniform(1.5, 2.6))
        # crowns overhang the carriageway edge: clutter above the road
        cx, cy = scene.to_world(np.array([s]), np.array([t - side * 0.8 * cr]))
        objects.append(SceneObject(len(objects), "tree", "ellipsoid", float(cx[0]), float(cy[0]), z + h + 0.6 * cr,
                                   (cr, cr, 0.8 * cr), 0.0, (40, int(rng.integers(90, 125)), 38)))

    placer = _Placer(scene, rng, blocked)
    features: list[PotholeTruth] = []
    n = params.n_potholes
    diam = _stratified(rng, n, 0.10, 2.0)
    n_low = min(params.n_low_severity, n)
    order = rng.permutation(n)
    depths = np.empty(n)
    depths[order[:n_low]] = rng.uniform(0.0135, 0.0245, n_low)
    deep = _stratified(rng, n - n_low, 0.026, 0.150)
    depths[order[n_low:]] = np.minimum(deep, 0.012 + 0.6 * diam[order[n_low:]])
    # role of each pothole: cluster members first, then edge ones, then free
    roles = ["cluster"] * params.n_clustered + ["edge"] * params.n_edge
    roles += ["free"] * (n - len(roles))
    roles = [roles[i] for i in rng.permutation(n)]
    cluster_centre = None
    next_id = 0
    for i in range(n):
        r_place = 0.5 * diam[i] * 1.35 * GROWTH_HEADROOM
        pos = None
        steep = bool(rng.uniform() < 0.5)
        if roles[i] == "edge":
            bowl = make_bowl(rng, next_id, "pothole", 0.0, 0.0, float(diam[i]), float(depths[i]), steep)
            side = 1.0 if rng.uniform() < 0.5 else -1.0
            placed = placer.place_at_edge(bowl, r_place, side, float(rng.uniform(0.1, 0.3)))
            if placed is not None:
                features.append(placed)
                next_id += 1
                continue
        if roles[i] == "cluster":
            if cluster_centre is None:
                cluster_centre = (float(rng.uniform(0.15 * L, 0.85 * L)), float(rng.uniform(-hw * 0.5, hw * 0.5)))
            cs, ct = cluster_centre
            pos = placer.place(r_place, (cs - 1.8, cs + 1.8), (ct - 1.5, ct + 1.5))
        if pos is None:
            pos = placer.place(r_place, (1.0, L - 1.0), (-hw, hw))
        if pos is None:
            continue  # the road is too crowded: fewer potholes (the truth table says how many)
        features.append(make_bowl(rng, next_id, "pothole", pos[0], pos[1], float(diam[i]), float(depths[i]), steep))
        next_id += 1
    dips = _smooth_bowls(rng, placer, params.n_dips, "dip", next_id, (0.4, 1.6), (0.003, 0.011), L, hw)
    features += dips
    next_id += len(dips)
    for _ in range(params.n_patches):
        a, b = float(rng.uniform(0.4, 1.4)), float(rng.uniform(0.3, 0.9))
        pos = placer.place(math.hypot(a, b), (1.0, L - 1.0), (-hw, hw))
        if pos is None:
            continue
        s_p, _ = scene.to_road(np.array([pos[0]]), np.array([pos[1]]))
        raise_m = 0.0 if rng.uniform() < 0.5 else float(rng.uniform(0.003, 0.008))
        features.append(PotholeTruth(pothole_id=next_id, kind="patch", x=pos[0], y=pos[1],
                                     angle=float(scene.heading(s_p)[0]), half_length_m=a, half_width_m=b, raise_m=raise_m))
        next_id += 1
    features += _more_distresses(scene, params, placer.taken, next_id)
    scene = RoadScene(params=params, potholes=features, objects=objects, shape=scene.shape)
    wet_candidates = [f for f in features if f.kind == "pothole" and f.depth_m > 0.025]
    wet = rng.permutation(len(wet_candidates))[: params.n_water]
    wet_ids = {wet_candidates[i].pothole_id for i in wet}
    fills = {pid: float(rng.uniform(0.55, 0.85)) for pid in sorted(wet_ids)}
    return with_water(scene, fills)


def _more_distresses(scene: RoadScene, params: RoadParams, taken: list, next_id: int) -> list[PotholeTruth]:
    """Ruts, lids and depressions, placed around what is already there with a random stream of their own."""
    rng = np.random.default_rng(np.random.SeedSequence([params.seed, 5]))
    placer = _Placer(scene, rng, taken)
    L, hw = params.length_m, scene.half_width
    lanes = max(params.lanes, 1)
    out: list[PotholeTruth] = []
    for _ in range(params.n_ruts):
        length, width = float(rng.uniform(8.0, 14.0)), float(rng.uniform(0.5, 0.7))
        length = min(length, L - 2.0)
        for _try in range(200):
            lane = int(rng.integers(lanes))
            t_lane = -hw + (lane + 0.5) * params.width_m / lanes
            t = t_lane + (1.0 if rng.uniform() < 0.5 else -1.0) * 0.85 + float(rng.normal(0.0, 0.05))
            s = float(rng.uniform(1.0 + length / 2, max(L - 1.0 - length / 2, 1.0 + length / 2 + 1e-6)))
            if abs(t) + width / 2 > hw - 0.1:
                continue
            ss = np.arange(s - length / 2, s + length / 2 + 1e-9, 0.25)
            xs, ys = scene.to_world(ss, np.full_like(ss, t))
            r = width / 2 + 0.05
            if all(placer.free(float(a), float(b), r) for a, b in zip(xs, ys)):
                placer.taken += [(float(a), float(b), r) for a, b in zip(xs, ys)]
                x, y = scene.to_world(np.array([s]), np.array([t]))
                out.append(PotholeTruth(pothole_id=next_id, kind="rut", x=float(x[0]), y=float(y[0]),
                                        angle=float(scene.heading(np.array([s]))[0]), half_length_m=length / 2,
                                        half_width_m=width / 2, depth_m=float(rng.uniform(0.006, 0.015)), bevel_m=0.5))
                next_id += 1
                break
    for _ in range(params.n_manholes):
        size = float(rng.uniform(0.6, 0.7))
        disc = bool(rng.uniform() < 0.6)
        u = rng.uniform()
        offset = float(rng.uniform(0.010, 0.020)) if u < 0.5 else (0.0 if u < 0.75 else -float(rng.uniform(0.005, 0.012)))
        pos = placer.place(size / 2 * (1.0 if disc else math.sqrt(2.0)) + 0.1, (1.0, L - 1.0), (-hw + 0.3, hw - 0.3))
        if pos is None:
            continue
        s_p, _ = scene.to_road(np.array([pos[0]]), np.array([pos[1]]))
        out.append(PotholeTruth(pothole_id=next_id, kind="manhole", x=pos[0], y=pos[1],
                                angle=float(scene.heading(s_p)[0]), radius_m=size / 2 if disc else 0.0,
                                half_length_m=0.0 if disc else size / 2, half_width_m=0.0 if disc else size / 2,
                                depth_m=offset, bevel_m=0.005, disc=disc))
        next_id += 1
    return out + _smooth_bowls(rng, placer, params.n_depressions, "depression", next_id, (1.2, 2.5), (0.006, 0.022),
                               L, hw)


def _smooth_bowls(rng: np.random.Generator, placer: _Placer, n: int, kind: str, first_id: int,
                  diameters: tuple[float, float], depths: tuple[float, float], L: float, hw: float) -> list:
    """Up to `n` smooth sags (dips, depressions) placed where the road has room; ids from `first_id`."""
    bowls = []
    for _ in range(n):
        dia = float(rng.uniform(*diameters))
        pos = placer.place(0.5 * dia * 1.2, (1.0, L - 1.0), (-hw, hw))
        if pos is not None:
            bowls.append(make_bowl(rng, first_id + len(bowls), kind, pos[0], pos[1], dia,
                                   float(rng.uniform(*depths)), False))
    return bowls


def with_water(scene: RoadScene, fills: dict[int, float]) -> RoadScene:
    """Fill potholes with water to `fill` of the way from their lowest point to their lowest rim point."""
    features = []
    for f in scene.potholes:
        if f.pothole_id in fills and f.is_bowl:
            features.append(replace(f, water_filled=True, water_z=water_level(scene, f, fills[f.pothole_id])))
        else:
            features.append(replace(f, water_filled=False, water_z=None))
    return RoadScene(params=scene.params, potholes=features, objects=scene.objects, shape=scene.shape)


def water_level(scene: RoadScene, f: PotholeTruth, fill: float) -> float:
    rim = f.rim_polygon(720)
    z_rim = float(np.min(scene.undamaged_height(rim[:, 0], rim[:, 1])))
    rb = f.bound_radius
    g = np.arange(-rb, rb, 0.005)
    X, Y = np.meshgrid(f.x + g, f.y + g)
    X, Y = X.ravel(), Y.ravel()
    inside = f.footprint(X, Y)
    z_bottom = float(np.min(scene.height(X[inside], Y[inside])))
    return z_bottom + fill * (z_rim - z_bottom)
