"""Simulated scenes: rooms built from textured axis-aligned boxes, and a path to walk in them.

A scene is a flat list of boxes in the world frame (metres, z up). A *solid* box (a wall, a
floor slab, a cupboard) is seen from outside; an *inside* box (a whole room in one piece) is
seen from within. The builders below model every wall, floor and ceiling as a thin solid box,
which makes doorways simply gaps between boxes.

Each box face carries a texture (an index into :attr:`Scene.texture_names`) and a scale:
metres per repeat of the texture's width (the height follows the image's aspect ratio).
Faces are ordered ``-x, +x, -y, +y, -z, +z``.

Every builder is deterministic in its seed and draws textures only from the named texture
set (``"test"`` unless asked otherwise), see :mod:`iloco.sim.textures`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.sim.textures import texture_set

#: Face order of the per-face arrays.
FACES = ("-x", "+x", "-y", "+y", "-z", "+z")
#: Camera height (m) of the walking paths.
CAMERA_HEIGHT = 1.4
#: Thickness (m) of walls, floors and ceilings.
WALL = 0.1
#: Default room size (m): x, y, height.
ROOM_SIZE = (6.0, 5.0, 2.7)
#: Doorways: width and height (m).
DOOR_WIDTH, DOOR_HEIGHT = 1.0, 2.1
#: Distance (m) of the walking path from the walls.
PATH_MARGIN = 1.0


@dataclass(frozen=True, eq=False)
class Scene:
    """Axis-aligned textured boxes, lights, and a walking path through the free space.

    ``lo``/``hi`` (N, 3): box corners. ``inside`` (N,): seen from within. ``face_texture``
    (N, 6): texture index per face. ``face_scale`` (N, 6): metres per texture repeat.
    ``lights`` (L, 4): point lights ``x, y, z, intensity``; ``ambient`` the light everywhere.
    ``regions``: free floor rectangles ``(x0, y0, x1, y1)`` (rooms, corridors; furniture not
    cut out). ``waypoints`` (M, 3): a collision-free path at camera height, ~1 m from walls,
    that returns to its start when ``closed``.
    """

    name: str
    seed: int
    texture_set: str
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    inside: NDArray[np.bool_]
    face_texture: NDArray[np.int64]
    face_scale: NDArray[np.float64]
    texture_names: tuple[str, ...]
    lights: NDArray[np.float64]
    ambient: float
    regions: tuple[tuple[float, float, float, float], ...]
    waypoints: NDArray[np.float64]
    closed: bool

    def __post_init__(self) -> None:
        n = self.lo.shape[0]
        if self.lo.shape != (n, 3) or self.hi.shape != (n, 3) or np.any(self.hi <= self.lo):
            raise ValueError("boxes need lo < hi, both (N, 3)")
        if self.face_texture.shape != (n, 6) or self.face_scale.shape != (n, 6):
            raise ValueError("face arrays must be (N, 6)")
        if np.any(self.face_scale <= 0):
            raise ValueError("texture scales must be positive")
        if n and not (
            0 <= self.face_texture.min() and self.face_texture.max() < len(self.texture_names)
        ):
            raise ValueError("face texture index out of range")
        if self.lights.ndim != 2 or self.lights.shape[1] != 4:
            raise ValueError("lights must be (L, 4): x, y, z, intensity")

    def surface_distance(self, points: ArrayLike, chunk: int = 65536) -> NDArray[np.float64]:
        """Distance (m) from points (N, 3) to the nearest box face, on either side of it (what
        a reconstructed surface is checked against; :meth:`clearance` is 0 inside solids)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.full(len(p), np.inf)
        if not self.n_boxes:
            return out
        lo, hi = self.lo[None], self.hi[None]
        for start in range(0, len(p), chunk):
            q = p[start : start + chunk, None, :]
            outside = np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0.0), axis=2)
            within = np.minimum(q - lo, hi - q).min(axis=2)
            out[start : start + chunk] = np.where(within > 0, within, outside).min(axis=1)
        return out

    @property
    def n_boxes(self) -> int:
        return int(self.lo.shape[0])

    @property
    def used_textures(self) -> set[str]:
        """Names of the textures that some face shows."""
        return {self.texture_names[i] for i in np.unique(self.face_texture)}

    def clearance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Distance (m) from points (..., 3) to the nearest surface; 0 inside a solid box.

        A motion generator uses it to keep the camera out of walls and furniture.
        """
        p = np.asarray(points, dtype=float)
        flat = p.reshape(-1, 3)[:, None, :]
        lo, hi = self.lo[None], self.hi[None]
        outside = np.linalg.norm(np.maximum(np.maximum(lo - flat, flat - hi), 0.0), axis=2)
        within = np.minimum(flat - lo, hi - flat).min(axis=2)
        dist = np.where(self.inside[None], np.where(within >= 0, within, 0.0), outside)
        return (
            dist.min(axis=1).reshape(p.shape[:-1])
            if self.n_boxes
            else np.full(p.shape[:-1], np.inf)
        )


# --- building ----------------------------------------------------------------------------


class _Builder:
    """Collects boxes with texture names; turns them into a :class:`Scene`."""

    def __init__(self, set_name: str) -> None:
        #: Texture of faces nobody sees (backs of walls), from the scene's own set.
        self.hidden = _Pools.of(set_name).plain[0]
        self.boxes: list[tuple[NDArray, NDArray, bool, list[str], list[float]]] = []
        self.lights: list[tuple[float, float, float, float]] = []

    def box(
        self,
        lo: Sequence[float],
        hi: Sequence[float],
        texture: str | dict[int, str],
        scale: float | dict[int, float] = 1.0,
        default: str | None = None,
        inside: bool = False,
    ) -> None:
        """Add a box; ``texture``/``scale`` are one value or per-face dicts (face -> value)."""
        default = default or self.hidden
        if isinstance(texture, str):
            names = [texture] * 6
        else:
            names = [texture.get(f, default) for f in range(6)]
        scales = (
            [scale] * 6 if not isinstance(scale, dict) else [scale.get(f, 1.0) for f in range(6)]
        )
        self.boxes.append((np.asarray(lo, float), np.asarray(hi, float), inside, names, scales))

    def build(
        self,
        name: str,
        seed: int,
        set_name: str,
        regions,
        waypoints,
        closed: bool,
        ambient: float = 0.35,
    ) -> Scene:
        names = sorted({n for b in self.boxes for n in b[3]})
        index = {n: i for i, n in enumerate(names)}
        allowed = set(texture_set(set_name))
        stray = set(names) - allowed
        if stray:
            raise ValueError(f"scene {name} uses textures outside set {set_name}: {stray}")
        return Scene(
            name=name,
            seed=seed,
            texture_set=set_name,
            lo=np.array([b[0] for b in self.boxes]).reshape(-1, 3),
            hi=np.array([b[1] for b in self.boxes]).reshape(-1, 3),
            inside=np.array([b[2] for b in self.boxes], dtype=bool),
            face_texture=np.array([[index[n] for n in b[3]] for b in self.boxes], np.int64),
            face_scale=np.array([b[4] for b in self.boxes], float).reshape(-1, 6),
            texture_names=tuple(names),
            lights=np.array(self.lights, float).reshape(-1, 4),
            ambient=ambient,
            regions=tuple(tuple(float(v) for v in r) for r in regions),
            waypoints=np.asarray(waypoints, float).reshape(-1, 3),
            closed=closed,
        )


@dataclass
class _Pools:
    """A texture set split by what each texture suits."""

    rich: list[str]  # walls and furniture
    floor: list[str]
    plain: list[str]
    photos: list[str]

    @classmethod
    def of(cls, set_name: str) -> _Pools:
        names = texture_set(set_name)
        return cls(
            rich=[n for n in names if n.split(":")[0] in ("photo", "noise", "bricks", "tiles")],
            floor=[n for n in names if n.split(":")[0] in ("wood", "tiles")],
            plain=[n for n in names if n.startswith("plain:")],
            photos=[n for n in names if n.startswith("photo:")],
        )


def _pick(rng: np.random.Generator, pool: Sequence[str], k: int) -> list[str]:
    """k names from the pool, distinct as far as the pool allows."""
    out: list[str] = []
    while len(out) < k:
        perm = rng.permutation(len(pool))
        out.extend(pool[i] for i in perm[: k - len(out)])
    return out


@dataclass
class _RoomLook:
    """Textures and furniture of one room, relative to the room's corner."""

    walls: dict[str, tuple[str, float]]  # "west"/"east"/"south"/"north" -> (texture, scale)
    floor: tuple[str, float]
    ceiling: tuple[str, float]
    furniture: list[tuple[tuple[float, ...], tuple[float, ...], dict[int, str], float]]


def _random_look(rng: np.random.Generator, pools: _Pools, size=ROOM_SIZE) -> _RoomLook:
    sx, sy, sz = size
    wall_tex = _pick(rng, pools.rich, 4)
    walls = {
        side: (tex, float(rng.uniform(1.2, 2.5)))
        for side, tex in zip(("west", "east", "south", "north"), wall_tex, strict=True)
    }
    floor = (_pick(rng, pools.floor, 1)[0], float(rng.uniform(1.0, 2.0)))
    ceiling = (pools.plain[0], 1.0)
    furniture = []
    # A table in the middle, clear of the path 1 m from the walls.
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.9), rng.uniform(0.7, 0.8)
    cx, cy = sx / 2 + rng.uniform(-0.3, 0.3), sy / 2 + rng.uniform(-0.2, 0.2)
    furniture.append(((cx - w / 2, cy - d / 2, 0.0), (cx + w / 2, cy + d / 2, h)))
    # Cupboards and shelves against the long walls, at most 0.5 m deep.
    for y_side in (0, 1):
        for _ in range(int(rng.integers(1, 3))):
            w, d, h = rng.uniform(0.6, 1.4), rng.uniform(0.3, 0.5), rng.uniform(0.8, 2.0)
            x0 = rng.uniform(0.3, sx - 0.3 - w)
            y0 = 0.0 if y_side == 0 else sy - d
            furniture.append(((x0, y0, 0.0), (x0 + w, y0 + d, h)))
    dressed = []
    for lo, hi in furniture:
        faces = dict(enumerate(_pick(rng, pools.rich, 6)))
        dressed.append((lo, hi, faces, float(rng.uniform(0.5, 1.2))))
    return _RoomLook(walls=walls, floor=floor, ceiling=ceiling, furniture=dressed)


def _wall(
    b: _Builder,
    axis: int,
    at: float,
    span: tuple[float, float],
    height: float,
    textures: tuple[tuple[str, float], tuple[str, float]],
    door: tuple[float, float] | None = None,
    default: str | None = None,
) -> None:
    """A vertical wall slab ``at <= axis <= at + WALL`` over ``span`` of the other axis.

    ``textures`` are (texture, scale) of its low and high faces along ``axis``; ``door`` is the
    (start, end) of a doorway along ``span`` (height :data:`DOOR_HEIGHT`).
    """
    other = 1 - axis
    (tex_lo, s_lo), (tex_hi, s_hi) = textures
    faces = {2 * axis: tex_lo, 2 * axis + 1: tex_hi}
    scales = {2 * axis: s_lo, 2 * axis + 1: s_hi}
    pieces = [(span[0], span[1], 0.0, height)]
    if door is not None:
        pieces = [
            (span[0], door[0], 0.0, height),
            (door[1], span[1], 0.0, height),
            (door[0], door[1], DOOR_HEIGHT, height),
        ]
    for a0, a1, z0, z1 in pieces:
        lo = [0.0, 0.0, z0]
        hi = [0.0, 0.0, z1]
        lo[axis], hi[axis] = at, at + WALL
        lo[other], hi[other] = a0, a1
        b.box(lo, hi, faces, scales, default=default)


def _row_of_rooms(b: _Builder, looks: Sequence[_RoomLook], size=ROOM_SIZE) -> tuple[list, list]:
    """Rooms side by side along x, joined by doorways; returns (regions, closed path)."""
    sx, sy, sz = size
    default = b.hidden
    n = len(looks)
    x0s = [i * (sx + WALL) for i in range(n)]
    door_c = sy / 2
    door = (door_c - DOOR_WIDTH / 2, door_c + DOOR_WIDTH / 2)
    regions = []
    for i, (x0, look) in enumerate(zip(x0s, looks, strict=True)):
        left = x0 - (WALL if i == 0 else WALL / 2)
        right = x0 + sx + (WALL if i == n - 1 else WALL / 2)
        _wall(b, 1, -WALL, (left, right), sz, ((default, 1.0), look.walls["south"]))
        _wall(b, 1, sy, (left, right), sz, (look.walls["north"], (default, 1.0)))
        if i == 0:
            _wall(b, 0, x0 - WALL, (0.0, sy), sz, ((default, 1.0), look.walls["west"]))
        if i == n - 1:
            _wall(b, 0, x0 + sx, (0.0, sy), sz, (look.walls["east"], (default, 1.0)))
        else:
            _wall(
                b,
                0,
                x0 + sx,
                (0.0, sy),
                sz,
                (look.walls["east"], looks[i + 1].walls["west"]),
                door=door,
            )
        b.box((left, -WALL, -WALL), (right, sy + WALL, 0.0), {5: look.floor[0]}, {5: look.floor[1]})
        b.box(
            (left, -WALL, sz),
            (right, sy + WALL, sz + WALL),
            {4: look.ceiling[0]},
            {4: look.ceiling[1]},
        )
        for lo, hi, faces, scale in look.furniture:
            b.box(np.add(lo, (x0, 0, 0)), np.add(hi, (x0, 0, 0)), faces, scale)
        b.lights.append((x0 + sx / 2, sy / 2, sz - 0.3, 0.8))
        regions.append((x0, 0.0, x0 + sx, sy))
    m = PATH_MARGIN
    near, far = m, sy - m
    path: list[tuple[float, float]] = []
    # Out along the near (south) side, through each doorway, back along the far side.
    for i, x0 in enumerate(x0s):
        if i > 0:
            path += [(x0 + m, door_c)]
        path += [(x0 + m, near), (x0 + sx - m, near)]
        if i < n - 1:
            path += [(x0 + sx - m, door_c)]
    for i in reversed(range(n)):
        x0 = x0s[i]
        if i < n - 1:
            path += [(x0 + sx - m, door_c)]
        path += [(x0 + sx - m, far), (x0 + m, far)]
        if i > 0:
            path += [(x0 + m, door_c)]
    return regions, [(x, y, CAMERA_HEIGHT) for x, y in path]


# --- the named scenes --------------------------------------------------------------------


def room(seed: int = 0, texture_set: str = "test") -> Scene:
    """One furnished 6 x 5 x 2.7 m room; the path is a loop 1 m from the walls."""
    rng = np.random.default_rng([1, seed])
    b = _Builder(texture_set)
    regions, path = _row_of_rooms(b, [_random_look(rng, _Pools.of(texture_set))])
    return b.build("room", seed, texture_set, regions, path, closed=True)


def textureless(seed: int = 0, texture_set: str = "test") -> Scene:
    """A room of plain walls, floor and ceiling, with texture only near the corners.

    One long wall is entirely plain; posters and a cupboard sit near the corners, so that
    visual odometry has little to hold on to for much of the loop.
    """
    rng = np.random.default_rng([2, seed])
    pools = _Pools.of(texture_set)
    sx, sy, sz = ROOM_SIZE
    plain = pools.plain
    look = _RoomLook(
        walls={
            s: (plain[i % len(plain)], 1.0)
            for i, s in enumerate(("west", "east", "south", "north"))
        },
        floor=(plain[1 % len(plain)], 1.0),
        ceiling=(plain[0], 1.0),
        furniture=[],
    )
    b = _Builder(texture_set)
    regions, path = _row_of_rooms(b, [look])
    posters = _pick(rng, pools.photos, 6)
    t = 0.01  # posters stand 1 cm off the wall
    pw, ph, pz = 0.9, 0.7, 1.1
    # Two posters near each corner on the short walls, one near a corner of the south wall.
    spots = [
        ((0.0, 0.25), (t, 0.25 + pw)),
        ((0.0, sy - 0.25 - pw), (t, sy - 0.25)),
        ((sx - t, 0.25), (sx, 0.25 + pw)),
        ((sx - t, sy - 0.25 - pw), (sx, sy - 0.25)),
        ((0.3, -0.0), (0.3 + pw, t)),
    ]
    for (lo, hi), tex in zip(spots, posters, strict=False):
        b.box((lo[0], lo[1], pz), (hi[0], hi[1], pz + ph), tex, pw)
    # A textured cupboard in the south-east corner.
    faces = dict(enumerate(_pick(rng, pools.rich, 6)))
    b.box((sx - 1.0, 0.0, 0.0), (sx, 0.45, 1.6), faces, 0.8)
    return b.build("textureless", seed, texture_set, regions, path, closed=True)


def two_rooms(seed: int = 0, texture_set: str = "test") -> Scene:
    """Two identical rooms side by side, joined by a doorway: a trap for loop closure."""
    rng = np.random.default_rng([3, seed])
    look = _random_look(rng, _Pools.of(texture_set))
    b = _Builder(texture_set)
    regions, path = _row_of_rooms(b, [look, look])
    return b.build("two_rooms", seed, texture_set, regions, path, closed=True)


def long_walk(seed: int = 0, texture_set: str = "test", n_rooms: int = 4) -> Scene:
    """Several different rooms in a row; the path goes out along one side and back."""
    rng = np.random.default_rng([4, seed])
    pools = _Pools.of(texture_set)
    looks = [_random_look(rng, pools) for _ in range(n_rooms)]
    b = _Builder(texture_set)
    regions, path = _row_of_rooms(b, looks)
    return b.build("long_walk", seed, texture_set, regions, path, closed=True)


def corridor(seed: int = 0, texture_set: str = "test", length: float = 20.0) -> Scene:
    """A 2.4 m wide corridor; the path is a thin loop down it and back."""
    rng = np.random.default_rng([5, seed])
    pools = _Pools.of(texture_set)
    width, sz, seg = 2.4, ROOM_SIZE[2], 4.0
    b = _Builder(texture_set)
    n_seg = int(np.ceil(length / seg))
    edges = np.linspace(0.0, length, n_seg + 1)
    for side, at in (("south", -WALL), ("north", width)):
        texes = _pick(rng, pools.rich + pools.plain[:1], n_seg)
        for k in range(n_seg):
            lo_x = edges[k] - (WALL if k == 0 else 0.0)
            hi_x = edges[k + 1] + (WALL if k == n_seg - 1 else 0.0)
            face = (texes[k], float(rng.uniform(1.2, 2.5)))
            back = (b.hidden, 1.0)
            pair = (back, face) if side == "south" else (face, back)
            _wall(b, 1, at, (lo_x, hi_x), sz, pair)
    for at, which in ((-WALL, 1), (length, 0)):
        face = (_pick(rng, pools.photos, 1)[0], 1.6)
        plain = (pools.plain[0], 1.0)
        _wall(b, 0, at, (0.0, width), sz, (plain, face) if which == 1 else (face, plain))
    floor = _pick(rng, pools.floor, 1)[0]
    b.box((-WALL, -WALL, -WALL), (length + WALL, width + WALL, 0.0), {5: floor}, {5: 1.2})
    b.box((-WALL, -WALL, sz), (length + WALL, width + WALL, sz + WALL), pools.plain[0], 1.0)
    # A few cupboards against the walls, 0.4 m deep.
    for k in range(1, n_seg - 1, 2):
        x0 = edges[k] + rng.uniform(0.5, 2.0)
        y0, y1 = (0.0, 0.4) if k % 4 == 1 else (width - 0.4, width)
        faces = dict(enumerate(_pick(rng, pools.rich, 6)))
        b.box((x0, y0, 0.0), (x0 + 1.0, y1, 1.2), faces, 0.8)
    for xc in (edges[:-1] + edges[1:]) / 2:
        b.lights.append((float(xc), width / 2, sz - 0.3, 0.8))
    path = [(1.0, 0.8), (length - 1.0, 0.8), (length - 1.0, 1.6), (1.0, 1.6)]
    return b.build(
        "corridor",
        seed,
        texture_set,
        [(0.0, 0.0, length, width)],
        [(x, y, CAMERA_HEIGHT) for x, y in path],
        closed=True,
    )


SCENES: dict[str, Callable[..., Scene]] = {
    "room": room,
    "textureless": textureless,
    "two_rooms": two_rooms,
    "corridor": corridor,
    "long_walk": long_walk,
}


def build_scene(name: str, seed: int = 0, texture_set: str = "test") -> Scene:
    """The scene ``name`` (one of :data:`SCENES`), the same for the same seed."""
    try:
        builder = SCENES[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; known: {sorted(SCENES)}") from None
    return builder(seed=seed, texture_set=texture_set)
