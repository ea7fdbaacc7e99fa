"""Static scenes of textured planar quads: a back wall, a ground plane, boxes and free planes.

A quad is ``origin + a * edge_a + b * edge_b`` for ``a, b`` in [0, 1); its texture maps (a, b) to
texture pixels. Textures are photographs shipped with scikit-image mixed with procedural ones,
kept as mip-map pyramids so that minified textures are prefiltered (no moire, no spurious events).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

_PHOTOS = (
    "camera",
    "astronaut",
    "coffee",
    "chelsea",
    "brick",
    "grass",
    "gravel",
    "rocket",
    "coins",
    "moon",
    "clock",
    "immunohistochemistry",
    "hubble_deep_field",
    "cell",
    "page",
    "text",
)


@dataclass
class Texture:
    """Mip-map pyramid of a grayscale texture; level 0 is (H, W) float32 in [0, 1]."""

    levels: list[np.ndarray]

    @classmethod
    def from_image(cls, image: np.ndarray, prefilter_sigma: float = 0.7) -> Texture:
        img = image.astype(np.float32)
        if prefilter_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), prefilter_sigma)
        levels = [img]
        while min(levels[-1].shape) > 8:
            levels.append(cv2.pyrDown(levels[-1]))
        return cls(levels)

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape


@dataclass
class Quad:
    origin: np.ndarray  # (3,) world, m
    edge_a: np.ndarray  # (3,) m, texture columns
    edge_b: np.ndarray  # (3,) m, texture rows
    texture: Texture

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.edge_a, self.edge_b)
        return n / np.linalg.norm(n)

    @property
    def corners(self) -> np.ndarray:
        o, a, b = self.origin, self.edge_a, self.edge_b
        return np.array([o, o + a, o + a + b, o + b])


@dataclass
class Scene:
    quads: list[Quad]


def _photo(rng: np.random.Generator) -> np.ndarray:
    import skimage.data

    name = _PHOTOS[int(rng.integers(len(_PHOTOS)))]
    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    img = img.astype(np.float32) / 255.0
    if rng.random() < 0.5:
        img = img[:, ::-1]
    return np.ascontiguousarray(img)


def _procedural(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    kind = int(rng.integers(4))
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    if kind == 0:  # checkerboard
        cell = int(rng.integers(12, 40))
        img = (((xx // cell) + (yy // cell)) % 2).astype(np.float32)
    elif kind == 1:  # multi-scale noise
        img = np.zeros((size, size), np.float32)
        for octave in (4, 8, 16, 32):
            small = rng.random((octave, octave)).astype(np.float32)
            img += cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC) / octave**0.5
    elif kind == 2:  # stripes at a random angle
        angle = rng.uniform(0, np.pi)
        period = rng.uniform(10, 40)
        img = 0.5 + 0.5 * np.sign(np.sin((xx * np.cos(angle) + yy * np.sin(angle)) / period * 6.28))
    else:  # blobs
        img = np.full((size, size), 0.5, np.float32)
        for _ in range(int(rng.integers(10, 30))):
            c = tuple(int(v) for v in rng.integers(0, size, 2))
            cv2.circle(img, c, int(rng.integers(5, 30)), float(rng.random()), -1, cv2.LINE_AA)
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6)
    return img.astype(np.float32)


def random_texture(rng: np.random.Generator, contrast: float = 0.8) -> Texture:
    img = _photo(rng) if rng.random() < 0.6 else _procedural(rng)
    lo = rng.uniform(0.05, 0.3)
    img = lo + img * contrast * (0.95 - lo)
    return Texture.from_image(img)


def _plane(
    center: np.ndarray, rotation: np.ndarray, size_m: tuple[float, float], texture: Texture
) -> Quad:
    a = rotation[:, 0] * size_m[0]
    b = rotation[:, 1] * size_m[1]
    return Quad(center - a / 2 - b / 2, a, b, texture)


def _box(
    rng: np.random.Generator, center: np.ndarray, size_m: np.ndarray, yaw_rad: float
) -> list[Quad]:
    """The five faces of a box that the camera can see (not the bottom)."""
    R = Rotation.from_euler("y", yaw_rad).as_matrix()
    hx, hy, hz = size_m / 2
    faces = [  # (center offset in box frame, rotation columns a, b as box-frame axes, size)
        ((0, 0, -hz), (1, 0, 0), (0, 1, 0), (2 * hx, 2 * hy)),  # front (towards the camera)
        ((0, 0, hz), (-1, 0, 0), (0, 1, 0), (2 * hx, 2 * hy)),  # back
        ((-hx, 0, 0), (0, 0, 1), (0, 1, 0), (2 * hz, 2 * hy)),  # left
        ((hx, 0, 0), (0, 0, -1), (0, 1, 0), (2 * hz, 2 * hy)),  # right
        ((0, -hy, 0), (1, 0, 0), (0, 0, 1), (2 * hx, 2 * hz)),  # top (y is down)
    ]
    quads = []
    for offset, axis_a, axis_b, size in faces:
        rot = R @ np.column_stack([axis_a, axis_b, np.cross(axis_a, axis_b)])
        quads.append(_plane(center + R @ np.array(offset), rot, size, random_texture(rng)))
    return quads


# near objects' centres, depth in the first view: 33-72 px of disparity on the m3ed rig (their
# nearest faces and corners up to 0.3 m nearer)
NEAR_DEPTH_M = (1.0, 2.2)


def random_scene(rng: np.random.Generator, num_objects: int, near_objects: int = 0) -> Scene:
    """A wall 7-10 m ahead, a ground plane 1.2-1.6 m below, boxes and tilted planes in between;
    then ``near_objects`` small boxes and planes floating ``NEAR_DEPTH_M`` ahead, inside the first
    view (drawn after the others, so a scene without them is the one of earlier versions)."""
    quads = []
    wall_z = rng.uniform(7.0, 10.0)
    quads.append(
        _plane(np.array([0.0, -1.0, wall_z]), np.eye(3), (24.0, 14.0), random_texture(rng))
    )
    ground_y = rng.uniform(1.2, 1.6)
    ground_rot = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    quads.append(
        _plane(
            np.array([0.0, ground_y, wall_z / 2]),
            ground_rot,
            (24.0, wall_z + 1),
            random_texture(rng),
        )
    )
    for i in range(num_objects):
        z = rng.uniform(1.8, wall_z - 1.5)
        x = rng.uniform(-0.5, 0.5) * z
        if i % 2 == 0:
            size = rng.uniform(0.4, 1.0, 3)
            center = np.array([x, ground_y - size[1] / 2 - rng.uniform(0, 0.6), z])
            quads.extend(_box(rng, center, size, rng.uniform(-0.6, 0.6)))
        else:
            y = rng.uniform(-0.3, 0.3) * z
            rot = Rotation.from_euler("xyz", rng.uniform(-0.5, 0.5, 3)).as_matrix()
            size = tuple(rng.uniform(0.5, 1.5, 2))
            quads.append(_plane(np.array([x, y, z]), rot, size, random_texture(rng)))
    for i in range(near_objects):
        quads.extend(_near_object(rng, box=i % 2 == 0))
    return Scene(quads)


def _near_object(rng: np.random.Generator, box: bool) -> list[Quad]:
    """A box of 0.15-0.4 m or a tilted plane of 0.2-0.6 m centred ``NEAR_DEPTH_M`` ahead,
    within +-0.35 z sideways and +-0.2 z up or down (inside the first view of the ``demo`` and
    ``m3ed`` lenses); nothing keeps the camera from coming nearer later."""
    z = rng.uniform(*NEAR_DEPTH_M)
    centre = np.array([rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.2, 0.2) * z, z])
    if box:
        return _box(rng, centre, rng.uniform(0.15, 0.4, 3), rng.uniform(-0.6, 0.6))
    rot = Rotation.from_euler("xyz", rng.uniform(-0.5, 0.5, 3)).as_matrix()
    size = tuple(rng.uniform(0.2, 0.6, 2))
    return [_plane(centre, rot, size, random_texture(rng))]
