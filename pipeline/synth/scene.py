"""The synthetic scene: camera rig, table, blue plate, food pieces, and how a camera sees them.

World frame as in the published dataset (the published dataset's layout): the motion-capture table body, +Y up,
table surface at y = TABLE_Y. The camera's orientation is the one the paper's food frames imply: every food frame in
the paper CSV has XYZ Euler X ~ -1.6008, Y ~ -0.026 and Z in [-2.86, 0.27], which is world <- camera * Rx(pi) * Rz(-angle)
with world <- camera = Rxyz(-1.6008, -0.026, CAMERA_YAW) * Rx(pi) and angle in [pi, 2 pi). So the synthetic food frames
span the same world orientations as the paper's, and the participant (mouth) sits toward the top of the image.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.synth.model import Camera
from stages.common import frames

TABLE_Y = 0.010            # table surface height (m)
PLATE_HEIGHT = 0.008       # plate surface above the table (m)
PLATE_RADIUS = 0.115       # m; at CAMERA_DISTANCE this is ~128 px (the reference looks for 103-140 px)
CAMERA_DISTANCE = 0.55     # m along the optical axis to the plate centre
PLATE_PIXEL = (400.0, 275.0)   # where the nominal plate centre projects: clear of the crop margins x >= 160, y >= 60
CAMERA_YAW = np.pi + 0.275
PLATE_CENTRE = np.array([-0.41, TABLE_Y + PLATE_HEIGHT, 0.125])   # near the paper's food-frame translations

PLATE_RGB = np.array([45.0, 85.0, 195.0])      # blue: B > 85, B > 1.75 R, B > 1.75 G; G < 110 so it is not "glare"
RIM_RGB = np.array([60.0, 98.0, 212.0])
TABLE_RGB = np.array([150.0, 138.0, 118.0])    # blue channel far below 185 (glare) and not dark (cable)
GLARE_RGB = np.array([236.0, 240.0, 250.0])

# Per food (normalised name): semi-axes a >= b (m), thickness (m), pieces on the plate, base RGB, texture amplitude.
# Sizes give min-area rectangles of ~600-12000 px^2 at the camera distance; colours are neither blue nor dark.
FOODS = {
    "bagel":          dict(a=0.032, b=0.021, h=0.022, n=3, rgb=(192, 142, 82), tex=8),
    "broccoli":       dict(a=0.025, b=0.017, h=0.028, n=4, rgb=(88, 152, 62), tex=12),
    "chickentenders": dict(a=0.040, b=0.015, h=0.015, n=3, rgb=(202, 142, 72), tex=8),
    "donutholes":     dict(a=0.019, b=0.0145, h=0.022, n=4, rgb=(166, 108, 62), tex=6),
    "fries":          dict(a=0.040, b=0.0075, h=0.010, n=5, rgb=(232, 192, 92), tex=5),
    "jello":          dict(a=0.019, b=0.014, h=0.020, n=5, rgb=(205, 45, 55), tex=5),
    "lettuce":        dict(a=0.034, b=0.024, h=0.010, n=4, rgb=(122, 192, 82), tex=10),
    "mashedpotatoes": dict(a=0.040, b=0.029, h=0.020, n=2, rgb=(226, 206, 160), tex=5),
    "noodles":        dict(a=0.040, b=0.029, h=0.018, n=2, rgb=(230, 200, 122), tex=10),
    "pizza":          dict(a=0.048, b=0.030, h=0.012, n=2, rgb=(212, 150, 82), tex=12),
    "riceandbeans":   dict(a=0.036, b=0.025, h=0.015, n=2, rgb=(172, 122, 82), tex=12),
    "sandwich":       dict(a=0.042, b=0.026, h=0.028, n=2, rgb=(212, 182, 132), tex=6),
    "spinach":        dict(a=0.030, b=0.020, h=0.008, n=4, rgb=(62, 126, 46), tex=8),
}


def camera_rotation() -> Rotation:
    """world <- camera_color_optical_frame (+z out of the lens, looking down; image top toward the participant)."""
    return Rotation.from_euler("XYZ", [-1.6008, -0.0260, CAMERA_YAW]) * Rotation.from_euler("x", np.pi)


def default_camera() -> Camera:
    # RealSense D415-like colour intrinsics at 640x480.
    return Camera(frame_id="camera_color_optical_frame", width=640, height=480,
                  fx=614.6, fy=614.8, cx=319.6, cy=238.2)


def camera_pose(cam: Camera) -> np.ndarray:
    """world <- camera, placed so the nominal plate centre lands on PLATE_PIXEL at CAMERA_DISTANCE."""
    R = camera_rotation()
    u, v = PLATE_PIXEL
    p_cam = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0]) * CAMERA_DISTANCE
    C = PLATE_CENTRE - R.apply(p_cam)
    return frames.make_transforms(C, R)[0]


@dataclass
class Piece:
    centre: np.ndarray        # world (x, y, z) of the footprint centre on the plate surface
    axis: np.ndarray          # unit world direction of the major axis (horizontal)
    a: float                  # semi-major axis (m)
    b: float                  # semi-minor axis (m)
    h: float                  # thickness (m); top at centre.y + h
    rgb: np.ndarray
    tex: float
    is_target: bool = False
    fit: dict = field(default_factory=dict)   # ellipse fitted to its noise-free silhouette (filled by render)

    @property
    def top_y(self) -> float:
        return float(self.centre[1] + self.h)

    def outline(self, y: float, n: int = 64) -> np.ndarray:
        """(n, 3) world points of the elliptical outline at height y."""
        up = np.array([0.0, 1.0, 0.0])
        minor = np.cross(up, self.axis)
        al = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts = self.centre[None] + self.a * np.cos(al)[:, None] * self.axis[None] + self.b * np.sin(al)[:, None] * minor[None]
        pts[:, 1] = y
        return pts


@dataclass
class Scene:
    cam: Camera
    T_world_cam: np.ndarray
    plate_centre: np.ndarray
    pieces: list
    glare: list               # [(u, v, ru, rv, angle_deg)]
    plate_circle: tuple = None   # (u, v, r) px of the projected plate rim (filled by render)


def project(cam: Camera, T_world_cam: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 3) pixel u, v and camera depth z (the extraction's own projection)."""
    return frames.project_to_pixels(T_world_cam, cam.fx, cam.fy, cam.cx, cam.cy, pts)


def ray_dirs(cam: Camera, T_world_cam: np.ndarray) -> np.ndarray:
    """(H, W, 3) world direction of each pixel's ray, scaled so its camera-z component is 1."""
    u = np.arange(cam.width, dtype=float)
    v = np.arange(cam.height, dtype=float)
    U, V = np.meshgrid(u, v)
    d_cam = np.stack([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, np.ones_like(U)], axis=-1)
    return d_cam @ T_world_cam[:3, :3].T


def _inside(p: "Piece", pts: np.ndarray, grow: float) -> np.ndarray:
    """Which world points (N, 3) fall inside p's footprint grown by `grow` (m)."""
    d = pts[:, [0, 2]] - p.centre[[0, 2]]
    ax = p.axis[[0, 2]]
    x = d @ ax
    y = d @ np.array([-ax[1], ax[0]])
    return (x / (p.a + grow)) ** 2 + (y / (p.b + grow)) ** 2 <= 1.0


def _probe(p: "Piece") -> np.ndarray:
    """Outline plus major-axis points: enough to detect two convex footprints overlapping (even crossed)."""
    s = np.linspace(-1, 1, 9)[:, None]
    axis_pts = p.centre[None] + s * p.a * p.axis[None]
    return np.vstack([p.outline(p.centre[1], 32), axis_pts])


def place_pieces(rng: np.random.Generator, food: str, plate_centre: np.ndarray, target_axis: np.ndarray,
                 max_tries: int = 600, gap: float = 0.012) -> list:
    """Non-overlapping pieces (at least `gap` apart) inside the plate's inner part, the first one the target."""
    spec = FOODS[food]
    n_want = int(spec["n"])
    pieces: list[Piece] = []
    tries = 0
    while len(pieces) < n_want and tries < max_tries:
        tries += 1
        s = rng.uniform(0.85, 1.15) * 0.92 ** (tries // 100)   # a crowded plate gets smaller pieces
        a = spec["a"] * s
        b = min(spec["b"] * s * rng.uniform(0.9, 1.1), a / 1.3)   # aspect >= 1.3: the major axis is well defined
        h = spec["h"] * rng.uniform(0.85, 1.15)
        rad = (PLATE_RADIUS - 0.02) * np.sqrt(rng.uniform(0.0, 1.0)) * (0.6 if not pieces else 1.0)
        ang = rng.uniform(0, 2 * np.pi)
        c = plate_centre + np.array([rad * np.cos(ang), 0.0, rad * np.sin(ang)])
        if pieces:
            yaw = rng.uniform(0, np.pi)
            axis = np.array([np.cos(yaw), 0.0, np.sin(yaw)])
        else:
            axis = target_axis
        rgb = np.clip(np.asarray(spec["rgb"], float) * rng.uniform(0.93, 1.07, 3), 0, 255)
        cand = Piece(centre=c, axis=axis, a=a, b=b, h=h, rgb=rgb, tex=spec["tex"], is_target=not pieces)
        rim = np.hypot(*(cand.outline(c[1], 32) - plate_centre)[:, [0, 2]].T)
        if rim.max() > PLATE_RADIUS - 0.014:
            continue
        if any(_inside(q, _probe(cand), gap).any() or _inside(cand, _probe(q), gap).any() for q in pieces):
            continue
        pieces.append(cand)
    if len(pieces) < min(2, n_want):
        raise RuntimeError("could not place food pieces")
    return pieces


def _piece_polys(scene: Scene, p: Piece):
    top = project(scene.cam, scene.T_world_cam, p.outline(p.top_y))[:, :2]
    bottom = project(scene.cam, scene.T_world_cam, p.outline(p.centre[1]))[:, :2]
    hull = cv2.convexHull(np.round(np.vstack([top, bottom]) * 16).astype(np.int32))
    return np.round(top * 16).astype(np.int32), hull


_RAY_CACHE: dict = {}
_GRID_CACHE: dict = {}


def _grid(W: int, H: int):
    if (W, H) not in _GRID_CACHE:
        xx, yy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        _GRID_CACHE[(W, H)] = (xx, yy)
    return _GRID_CACHE[(W, H)]


def _rays(cam: Camera, T_world_cam: np.ndarray) -> np.ndarray:
    key = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, T_world_cam.tobytes())
    if key not in _RAY_CACHE:
        _RAY_CACHE.clear()
        _RAY_CACHE[key] = ray_dirs(cam, T_world_cam).astype(np.float64)
    return _RAY_CACHE[key]


def render(scene: Scene, rng: np.random.Generator, skip_target: bool = False):
    """Render the colour (BGR uint8; the writer JPEG-encodes it) and depth (uint16 mm) images, plus the noise-free
    depth (float m) and a label image (0 table, 1 plate, 2+k piece k).

    The camera is simulated: 5x5 Gaussian blur (optics) and sensor noise on the colour image, ~0.6 mm noise and
    missing readings (0) on the depth image.
    """
    cam, T = scene.cam, scene.T_world_cam
    H, W = cam.height, cam.width
    dirs = _rays(cam, T)
    C = T[:3, 3]
    dy = dirs[..., 1]
    table_depth = (TABLE_Y - C[1]) / dy
    plate_y = float(scene.plate_centre[1])
    plate_depth = (plate_y - C[1]) / dy

    # The plate rim is a world circle; draw its projection (sub-pixel polygons) rather than testing every ray.
    al = np.linspace(0, 2 * np.pi, 180, endpoint=False)

    def rim_poly(radius):
        pts = np.column_stack([scene.plate_centre[0] + radius * np.cos(al), np.full(al.size, plate_y),
                               scene.plate_centre[2] + radius * np.sin(al)])
        return project(cam, T, pts)[:, :2]

    outer = rim_poly(PLATE_RADIUS)
    u_c, v_c, _ = project(cam, T, scene.plate_centre[None])[0]
    r_px = float(np.mean(np.hypot(outer[:, 0] - u_c, outer[:, 1] - v_c)))
    scene.plate_circle = (float(u_c), float(v_c), r_px)
    outer_i = np.round(outer * 16).astype(np.int32)
    inner_i = np.round(rim_poly(PLATE_RADIUS - 0.012) * 16).astype(np.int32)
    plate_m = np.zeros((H, W), np.uint8)
    cv2.fillPoly(plate_m, [outer_i], 1, lineType=cv2.LINE_8, shift=4)
    plate = plate_m.astype(bool)

    # Colour: table with a gentle gradient and low-frequency blotches, then the plate with a little radial shading.
    low = cv2.resize(rng.standard_normal((12, 16), dtype=np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    grad = ((np.arange(W, dtype=np.float32)[None, :] / W - 0.5) * 10.0)
    img = TABLE_RGB.astype(np.float32)[None, None] + (low * 5.0 + grad)[..., None]
    cv2.fillPoly(img, [outer_i], RIM_RGB.tolist(), lineType=cv2.LINE_8, shift=4)
    cv2.fillPoly(img, [inner_i], PLATE_RGB.tolist(), lineType=cv2.LINE_8, shift=4)
    xx, yy = _grid(W, H)
    shade = cv2.magnitude(xx - np.float32(u_c), yy - np.float32(v_c)) * np.float32(8.0 / r_px) * plate_m.astype(np.float32)
    img -= shade[..., None]
    depth = np.where(plate, plate_depth, table_depth)
    labels = plate_m.copy()

    # Food pieces: silhouette = convex hull of the projected top and bottom outlines (an elliptic cylinder).
    # Work inside each piece's bounding box.
    for k, p in enumerate(scene.pieces):
        top_poly, hull = _piece_polys(scene, p)
        x0, y0, bw, bh = cv2.boundingRect(hull >> 4)
        x0, y0 = max(x0 - 2, 0), max(y0 - 2, 0)
        x1, y1 = min(x0 + bw + 5, W), min(y0 + bh + 5, H)
        off = np.array([x0, y0], np.int32) << 4
        m_all = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(m_all, hull - off, 1, lineType=cv2.LINE_8, shift=4)
        m_top = np.zeros_like(m_all)
        cv2.fillConvexPoly(m_top, top_poly - off, 1, lineType=cv2.LINE_8, shift=4)
        (eu, ev), size, ang = cv2.fitEllipse(max(cv2.findContours(m_all, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0],
                                                 key=cv2.contourArea) + np.array([x0, y0], np.int32))
        rect = cv2.minAreaRect(cv2.findNonZero(m_all) + np.array([x0, y0], np.int32))
        p.fit = {"ellipse": ((eu, ev), size, ang), "rect": rect}
        if skip_target and p.is_target:
            continue
        sil = m_all.astype(bool)
        topm = m_top.astype(bool)
        wall = sil & ~topm
        d_top = (p.top_y - C[1]) / dy[y0:y1, x0:x1]
        dep = depth[y0:y1, x0:x1]
        dep[topm] = d_top[topm]
        dep[wall] = 0.5 * (d_top[wall] + plate_depth[y0:y1, x0:x1][wall])
        tex = cv2.GaussianBlur(rng.standard_normal(sil.shape, dtype=np.float32), (0, 0), 1.5) * (p.tex * 2.5)
        shade = np.where(wall, 0.86, 1.0)[sil]
        img[y0:y1, x0:x1][sil] = p.rgb[None].astype(np.float32) * shade[:, None] + tex[sil][:, None]
        labels[y0:y1, x0:x1][sil] = 2 + k

    # Small specular glare spots on the free plate (the reference inpaints them).
    for (gu, gv, ru, rv, ga) in scene.glare:
        gm = np.zeros((H, W), np.uint8)
        cv2.ellipse(gm, (int(gu), int(gv)), (int(ru), int(rv)), ga, 0, 360, 1, -1)
        gm = gm.astype(bool) & (labels == 1)
        img[gm] = GLARE_RGB

    # Camera: optics blur, sensor noise, 8 bit. OpenCV's generator (seeded from the trial's) is much faster
    # than numpy's for whole frames.
    cv2.setRNGSeed(int(rng.integers(2 ** 31 - 1)))
    img = cv2.GaussianBlur(img, (5, 5), 0)
    noise = np.empty_like(img)
    cv2.randn(noise, 0.0, 2.0)
    rgb = cv2.convertScaleAbs(img + noise)
    bgr = np.ascontiguousarray(rgb[..., ::-1])

    # Depth sensor: mm, small noise, no reading (0) in the left band and in a few holes on the far table.
    dn = np.empty((H, W), np.float32)
    cv2.randn(dn, 0.0, 0.6)
    d16 = np.clip(np.rint(depth * 1000.0 + dn), 1, 65535).astype(np.uint16)
    d16[:, :24] = 0
    u_p, v_p, r_p = scene.plate_circle
    for _ in range(int(rng.integers(3, 8))):
        hu, hv, hr = int(rng.integers(0, W)), int(rng.integers(0, H)), int(rng.integers(2, 7))
        if np.hypot(hu - u_p, hv - v_p) > r_p + 70 + hr:
            cv2.circle(d16, (hu, hv), hr, 0, -1)
    return bgr, d16, depth, labels
