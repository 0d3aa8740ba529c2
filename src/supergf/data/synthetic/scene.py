"""A procedural town: a grid of streets and junctions, blocks lined with textured buildings
(windows, doors, shopfronts), sidewalks, road markings, trees, street lamps, signs and parking
spots. World frame: metres, z up, x east, y north; the ground is z = 0."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from supergf.data.synthetic.geometry import box_faces, quads

ROAD_HALF_WIDTH = 4.5  # asphalt from the centreline
SIDEWALK_EDGE = 7.0  # building line starts here
FLOOR_HEIGHT = 3.0
LANE_PARKING = 3.4  # parked cars' centre from the street centreline

# Mesh kinds, see shaders.py.
PLAIN, FOLIAGE, GROUND, GLASS, LAMP, ROAD = 0, 1, 2, 3, 4, 5
_ROTATIONS = np.array([[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]], np.float64)
SQUARE_SYMMETRIES = np.concatenate([_ROTATIONS, _ROTATIONS @ np.diag([-1.0, 1.0])])  # turns by 90 degrees, and mirrored


@dataclass
class TownLayout:
    """nx x ny blocks of `block` metres between streets of width 2 * SIDEWALK_EDGE."""

    nx: int
    ny: int
    block: float = 36.0

    @property
    def pitch(self) -> float:
        return self.block + 2 * SIDEWALK_EDGE

    def junctions(self) -> np.ndarray:
        """(nx + 1) * (ny + 1) street crossings (J, 2), index i * (ny + 1) + j at (i, j) * pitch."""
        i, j = np.meshgrid(np.arange(self.nx + 1), np.arange(self.ny + 1), indexing="ij")
        return np.stack([i.ravel(), j.ravel()], axis=1) * self.pitch

    def streets(self) -> list[tuple[int, int]]:
        """Street segments as pairs of junction indices."""
        index = lambda i, j: i * (self.ny + 1) + j  # noqa: E731
        along_x = [(index(i, j), index(i + 1, j)) for i in range(self.nx) for j in range(self.ny + 1)]
        along_y = [(index(i, j), index(i, j + 1)) for i in range(self.nx + 1) for j in range(self.ny)]
        return along_x + along_y


@dataclass
class Town:
    """Static geometry grouped by material ("category/index") and what traversals vary."""

    layout: TownLayout
    meshes: dict[str, list[np.ndarray]] = field(default_factory=dict)
    lamps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    parking: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (P, 3) x, y, yaw
    distinct_surfaces: bool = False  # build_town's setting, which parked_cars follows too

    def add(self, material: str, vertices: np.ndarray) -> None:
        if len(vertices):
            self.meshes.setdefault(material, []).append(vertices)

    def vertices(self) -> dict[str, np.ndarray]:
        return {material: np.concatenate(parts) for material, parts in self.meshes.items()}


def build_town(layout: TownLayout, texture_counts: dict[str, int], rng: np.random.Generator, distinct_surfaces: bool = False) -> Town:
    """The static town of `layout`; texture_counts gives how many textures each category has.

    A ring of blocks surrounds the street grid, so that every street has buildings on both sides.
    distinct_surfaces: no surface repeats its texture at a fixed period (docs/synthetic.md): each
    wall shows one crop of its building's photo, each window its own crop, the ground is laid in
    tiles of one texture period turned and shifted at random, and the centre lines are solid (every
    dash end looks alike); parked_cars gives each car its own textures and crops.
    """
    town = Town(layout=layout, distinct_surfaces=distinct_surfaces)
    pick = lambda category: f"{category}/{rng.integers(texture_counts[category])}"  # noqa: E731
    i, j = np.meshgrid(np.arange(-1, layout.nx + 1), np.arange(-1, layout.ny + 1), indexing="ij")
    blocks = np.stack([i.ravel(), j.ravel()], axis=1) * layout.pitch + SIDEWALK_EDGE
    surfaces = rng if distinct_surfaces else None
    _add_ground(town, blocks, pick, surfaces)
    for start, end in layout.streets():
        _add_street_furniture(town, layout.junctions()[[start, end]], rng, pick)
    for corner in blocks:
        _add_block(town, corner, layout.block, rng, pick, surfaces)
    return town


def _tile_maps(count: int, rng: np.random.Generator) -> np.ndarray:
    """uv maps (count, 3, 2) that each show one texture period, turned or mirrored and shifted at random."""
    symmetry = SQUARE_SYMMETRIES[rng.integers(len(SQUARE_SYMMETRIES), size=count)]
    corner = np.einsum("qij,j->qi", symmetry, [-0.5, 0.5]) + 0.5 + rng.random((count, 2))
    return np.stack([corner, symmetry[:, :, 0], -symmetry[:, :, 1]], axis=1)


def _crop_maps(span_u: np.ndarray, span_v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """uv maps (Q, 3, 2) that show a span_u x span_v crop (fractions of the texture) at a random
    place, mirrored left to right for half of the quads; the crop's bottom is the quad's."""
    u0, v0 = rng.uniform(0, 1 - span_u), rng.uniform(0, 1 - span_v)
    mirror = rng.random(len(span_u)) < 0.5
    zero = np.zeros_like(span_u)
    corner = np.stack([u0 + mirror * span_u, v0 + span_v], axis=1)
    return np.stack([corner, np.stack([np.where(mirror, -span_u, span_u), zero], 1), np.stack([zero, -span_v], 1)], axis=1)


def _ground_tiles(corners: np.ndarray, size: np.ndarray, z: float, period: float, kind: int, rng: np.random.Generator) -> np.ndarray:
    """Rectangles of `size` (x, y) metres at (B, 2) south-west corners, laid in tiles of about
    `period` metres that each show one randomly turned and shifted texture period."""
    counts = np.ceil(np.asarray(size, np.float64) / period - 1e-9).astype(int)
    tile = size / counts
    i, j = (g.ravel() for g in np.meshgrid(np.arange(counts[0]), np.arange(counts[1]), indexing="ij"))
    xy = (np.asarray(corners, np.float64)[:, None] + np.stack([i, j], 1) * tile).reshape(-1, 2)
    origin = np.concatenate([xy, np.full((len(xy), 1), z)], axis=1)
    return quads(origin, [[tile[0], 0, 0]], [[0, tile[1], 0]], uv_map=_tile_maps(len(origin), rng), flags=[[0, kind]])


def _horizontal(x0: float, y0: float, x1: float, y1: float, z: float) -> tuple[np.ndarray, ...]:
    return np.array([[x0, y0, z]]), np.array([[x1 - x0, 0, 0]]), np.array([[0, y1 - y0, 0]])


def _add_ground(town: Town, blocks: np.ndarray, pick, surfaces: np.random.Generator | None) -> None:
    """Grass to the horizon, asphalt between the blocks, a sidewalk and a lawn in each block.

    blocks: (B, 2) south-west corners of the blocks' building land. surfaces: lay the asphalt,
    sidewalks and lawns in randomly turned tiles of one texture period (build_town).
    """
    far = 400.0
    lo, hi = blocks.min(axis=0) - SIDEWALK_EDGE, blocks.max(axis=0) + town.layout.block + SIDEWALK_EDGE
    horizon = _horizontal(lo[0] - far, lo[1] - far, hi[0] + far, hi[1] + far, -0.02)
    town.add(pick("grass"), quads(*horizon, uv_period=[[4, 4]], flags=[[0, GROUND]]))
    if surfaces is None:
        road = quads(*_horizontal(lo[0], lo[1], hi[0], hi[1], 0.0), uv_period=[[6, 6]], flags=[[0, ROAD]])
    else:
        road = _ground_tiles(lo[None], hi - lo, 0.0, 6.0, ROAD, surfaces)
    town.add(pick("road"), road)
    sidewalk = SIDEWALK_EDGE - ROAD_HALF_WIDTH
    for corner, margin, z, category in ((blocks - sidewalk, sidewalk, 0.03, "ground"), (blocks, 0.0, 0.05, "grass")):
        size = town.layout.block + 2 * margin
        origin = np.concatenate([corner, np.full((len(corner), 1), z)], axis=1)
        if surfaces is None:
            land = quads(origin, [[size, 0, 0]], [[0, size, 0]], uv_period=[[2.5, 2.5]], flags=[[0, GROUND]])
        else:
            land = _ground_tiles(corner, np.array([size, size]), z, 2.5, GROUND, surfaces)
        town.add(pick(category), land)
    town.add("paint/0", _road_markings(town.layout, solid=surfaces is not None))


def _dashes(length: float, solid: bool) -> tuple[np.ndarray, np.ndarray]:
    """Starts and lengths of the centre line's dashes along a street of `length` metres, clear of the
    junctions: 3 m every 6 m, or one solid line."""
    first, last = SIDEWALK_EDGE + 1.0, length - SIDEWALK_EDGE
    if solid:
        return np.array([first]), np.array([last - first])
    starts = np.arange(first, last - 3.0, 6.0)
    return starts, np.full(len(starts), 3.0)


def _road_markings(layout: TownLayout, solid: bool) -> np.ndarray:
    """Centre lines (see _dashes)."""
    junctions = layout.junctions()
    origins, edges_u, edges_v = [], [], []
    for start, end in layout.streets():
        a, b = junctions[start], junctions[end]
        direction = (b - a) / np.linalg.norm(b - a)
        offsets, lengths = _dashes(float(np.linalg.norm(b - a)), solid)
        side = np.array([-direction[1], direction[0]]) * 0.075
        starts = a + offsets[:, None] * direction - side
        origins.append(np.concatenate([starts, np.full((len(starts), 1), 0.01)], axis=1))
        edges_u.append(np.concatenate([lengths[:, None] * direction, np.zeros((len(starts), 1))], axis=1))
        edges_v.append(np.tile(np.append(side * 2, 0), (len(starts), 1)))
    return quads(np.concatenate(origins), np.concatenate(edges_u), np.concatenate(edges_v), flags=[[0, ROAD]])


def _positions_along(a: np.ndarray, b: np.ndarray, spacing: tuple[float, float], offset: float, rng) -> tuple[np.ndarray, float]:
    """Points at random spacing along the street a -> b, `offset` metres to its left, clear of junctions."""
    length = float(np.linalg.norm(b - a))
    direction = (b - a) / length
    steps = rng.uniform(*spacing, size=int(length / spacing[0]) + 1)
    s = SIDEWALK_EDGE + 2.0 + np.cumsum(steps) - steps[0]
    s = s[s < length - SIDEWALK_EDGE - 2.0]
    left = np.array([-direction[1], direction[0]])
    return a + s[:, None] * direction + offset * left, float(np.arctan2(direction[1], direction[0]))


def _add_street_furniture(town: Town, ends: np.ndarray, rng, pick) -> None:
    a, b = ends
    trees, _ = _positions_along(a, b, (9.0, 16.0), SIDEWALK_EDGE - 1.0, rng)
    _add_trees(town, trees, rng, pick)
    lamps, _ = _positions_along(a, b, (18.0, 24.0), -(SIDEWALK_EDGE - 1.2), rng)
    _add_lamps(town, lamps, pick)
    signs, heading = _positions_along(a, b, (25.0, 60.0), -(SIDEWALK_EDGE - 0.8), rng)
    _add_signs(town, signs, heading, rng, pick)
    spots = [_positions_along(a, b, (5.5, 7.0), side * LANE_PARKING, rng) for side in (1, -1)]
    new = [np.concatenate([xy, np.full((len(xy), 1), yaw)], axis=1) for xy, yaw in spots]
    town.parking = np.concatenate([town.parking, *new])


def _add_boxes(
    town: Town,
    wall_material: str,
    top_material: str | None,
    center: np.ndarray,
    size: np.ndarray,
    *,
    yaw: np.ndarray | float = 0.0,
    tint: np.ndarray | float = 1.0,
    kind: int = PLAIN,
    uv_period: list | None = None,
    uv_map: np.ndarray | None = None,
) -> None:
    """B boxes (see geometry.box_faces): walls in wall_material, tops in top_material (None: open).

    uv_period or uv_map (4B, 3, 2): the walls' texture coordinates (geometry.quads)."""
    center = np.atleast_2d(center)
    count = len(center)
    size = np.broadcast_to(np.asarray(size, np.float64), (count, 3))
    yaw = np.broadcast_to(np.asarray(yaw, np.float64), (count,))
    tint = np.broadcast_to(np.asarray(tint, np.float64), (count, 3))
    walls, tops = box_faces(center, size, yaw)
    wall_tint = np.repeat(np.asarray(tint).reshape(-1, 3), 4, axis=0)
    town.add(wall_material, quads(*walls, uv_period=uv_period, uv_map=uv_map, tint=wall_tint, flags=[[0, kind]]))
    if top_material is not None:
        town.add(top_material, quads(*tops, tint=tint, flags=[[0, kind]]))


def _add_trees(town: Town, xy: np.ndarray, rng, pick) -> None:
    count = len(xy)
    if count == 0:
        return
    trunk_height = rng.uniform(2.0, 3.0, count)
    center = np.concatenate([xy, np.zeros((count, 1))], axis=1)
    trunk_size = np.stack([np.full(count, 0.35), np.full(count, 0.35), trunk_height], 1)
    _add_boxes(town, pick("bark"), None, center, trunk_size, yaw=rng.uniform(0, np.pi, count), uv_period=[[1.0, 2.0]])
    width, height = rng.uniform(3.5, 5.5, count), rng.uniform(4.0, 6.5, count)
    yaw = rng.uniform(0, np.pi, count)
    for extra in (0.0, np.pi / 2):  # two crossed billboards per crown
        direction = np.stack([np.cos(yaw + extra), np.sin(yaw + extra), np.zeros(count)], 1)
        origin = center - direction * width[:, None] / 2
        origin[:, 2] = trunk_height - 0.8
        up = np.zeros((count, 3))
        up[:, 2] = height
        tint = rng.uniform(0.8, 1.1, (count, 3))
        materials = np.array([pick("foliage") for _ in range(count)])
        for material in np.unique(materials):
            chosen = materials == material
            crowns = quads(origin[chosen], direction[chosen] * width[chosen, None], up[chosen], tint=tint[chosen], flags=[[0, FOLIAGE]])
            town.add(str(material), crowns)


def _add_lamps(town: Town, xy: np.ndarray, pick) -> None:
    count = len(xy)
    if count == 0:
        return
    center = np.concatenate([xy, np.zeros((count, 1))], axis=1)
    _add_boxes(town, pick("misc"), None, center, [0.16, 0.16, 5.0], tint=0.45, uv_period=[[1.0, 1.0]])
    _add_boxes(town, "paint/0", "paint/0", center + [0, 0, 5.0], [0.6, 0.35, 0.2], kind=LAMP)
    town.lamps = np.concatenate([town.lamps, center + [0, 0, 4.9]])


def _add_signs(town: Town, xy: np.ndarray, heading: float, rng, pick) -> None:
    count = len(xy)
    if count == 0:
        return
    center = np.concatenate([xy, np.zeros((count, 1))], axis=1)
    _add_boxes(town, pick("misc"), None, center, [0.08, 0.08, 2.4], tint=0.5, uv_period=[[1.0, 1.0]])
    across = np.array([-np.sin(heading), np.cos(heading), 0.0])  # the sign faces along the street
    size = rng.uniform(0.7, 1.1, count)
    origin = center - across * size[:, None] / 2
    origin[:, 2] = 2.4
    up = np.zeros((count, 3))
    up[:, 2] = size
    town.add(pick("sign"), quads(origin, across * size[:, None], up))


def _add_block(town: Town, corner: np.ndarray, block: float, rng, pick, surfaces: np.random.Generator | None) -> None:
    """Buildings along the four sides of the block whose south-west corner is `corner` (2,)."""
    c = np.asarray(corner, dtype=np.float64)
    sides = [  # (start, direction along the side, inward normal): counter-clockwise
        (c, np.array([1.0, 0]), np.array([0, 1.0])),
        (c + [block, 0], np.array([0, 1.0]), np.array([-1.0, 0])),
        (c + [block, block], np.array([-1.0, 0]), np.array([0, -1.0])),
        (c + [0, block], np.array([0, -1.0]), np.array([1.0, 0])),
    ]
    for start, along, inward in sides:
        s = 0.0
        while s < block - 6.0:
            width = min(rng.uniform(8.0, 16.0), block - s)
            if rng.random() > 0.12:  # the rest stay empty lots
                _add_building(town, start + along * s + inward * rng.uniform(0, 1.5), along, inward, width, rng, pick, surfaces)
            s += width + (rng.uniform(0.5, 2.0) if rng.random() < 0.3 else 0.0)


def _add_building(
    town: Town, front_left: np.ndarray, along: np.ndarray, inward: np.ndarray, width: float, rng, pick, surfaces: np.random.Generator | None
) -> None:
    depth = rng.uniform(8.0, 13.0)
    floors = int(rng.integers(2, 7))
    height = floors * FLOOR_HEIGHT + rng.uniform(0.3, 1.0)
    center = np.append(front_left + along * width / 2 + inward * depth / 2, 0.0)
    yaw = np.arctan2(along[1], along[0])
    tint = rng.uniform(0.8, 1.1, 3)
    walls = {"uv_period": [[3.0, 3.0]]} if surfaces is None else {"uv_map": _facade_maps(width, depth, height, surfaces)}
    _add_boxes(town, pick("facade"), pick("roof"), center, [width, depth, height], yaw=yaw, tint=tint, **walls)
    # The front wall looks at the street (-inward); openings sit 4 cm in front of it.
    origin = np.append(front_left - inward * 0.04, 0.0)
    _add_openings(town, origin, np.append(along, 0.0), width, floors, rng, pick, surfaces)


def _facade_maps(width: float, depth: float, height: float, rng: np.random.Generator) -> np.ndarray:
    """uv maps of a building's 4 walls (front, right, back, left): the facade photo spans 1 to 1.25
    times the building's largest side, and each wall shows its own crop of it, once."""
    photo = max(width, depth, height) * rng.uniform(1.0, 1.25)
    lengths = np.array([width, depth, width, depth])
    return _crop_maps(lengths / photo, np.full(4, height / photo), rng)


def _add_openings(
    town: Town, origin: np.ndarray, along: np.ndarray, width: float, floors: int, rng, pick, surfaces: np.random.Generator | None
) -> None:
    """Windows on the upper floors, a door and a shopfront or windows on the ground floor.

    surfaces: each window gets its own texture, crop (70 to 100 % of it) and tint (build_town)."""
    columns = max(1, int(width // 2.5))
    spacing = width / columns
    col, floor = np.meshgrid(np.arange(columns), np.arange(1, floors), indexing="ij")
    col, floor = col.ravel(), floor.ravel()
    window_w, window_h = rng.uniform(1.0, 1.6), rng.uniform(1.3, 1.8)
    up = np.array([0, 0, 1.0])
    starts = origin + along * ((col[:, None] + 0.5) * spacing - window_w / 2) + up * (floor[:, None] * FLOOR_HEIGHT + 0.9)
    lit = rng.random(len(starts))
    flags = np.stack([lit, np.full(len(lit), GLASS)], 1)
    if surfaces is None:
        town.add(pick("window"), quads(starts, along * window_w, up * window_h, flags=flags))
    else:
        _add_distinct_windows(town, starts, along * window_w, up * window_h, flags, surfaces, pick)
    door_at = rng.uniform(0.3, max(0.4, width - 1.5))
    town.add(pick("door"), quads(origin + along * door_at, along * 1.1, up * 2.2))
    if width > 6.0 and rng.random() < 0.45:
        shop_start = door_at + 1.6 if door_at < width / 2 else 0.4
        shop_width = min(width * 0.55, width - shop_start - 0.3)
        if shop_width > 1.5:
            material = pick("shopfront")
            town.add(material, quads(origin + along * shop_start + up * 0.4, along * shop_width, up * 2.3, flags=[[rng.random(), GLASS]]))


def _add_distinct_windows(
    town: Town, starts: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, flags: np.ndarray, rng: np.random.Generator, pick
) -> None:
    count = len(starts)
    span = rng.uniform(0.7, 1.0, count)
    windows = quads(starts, edge_u, edge_v, uv_map=_crop_maps(span, span, rng), tint=rng.uniform(0.85, 1.1, (count, 3)), flags=flags)
    materials = np.array([pick("window") for _ in range(count)])
    for material in np.unique(materials):
        town.add(str(material), windows.reshape(count, 6, -1)[materials == material].reshape(-1, windows.shape[1]))


CAR_BODY, CAR_CABIN = np.array([4.3, 1.8, 0.8]), np.array([2.3, 1.6, 0.6])


def parked_cars(town: Town, rng: np.random.Generator, occupancy: float, texture_counts: dict[str, int]) -> dict[str, np.ndarray]:
    """Car boxes on a random `occupancy` fraction of the parking spots: what moves between traversals.

    All cars share one body and one cabin texture, or with the town's distinct_surfaces each car has
    its own, and its own crop of them."""
    spots = town.parking[rng.random(len(town.parking)) < occupancy]
    count = len(spots)
    if count == 0:
        return {}
    cars = Town(layout=town.layout)
    yaw = spots[:, 2] + np.where(rng.random(count) < 0.5, 0.0, np.pi)
    body_center = np.concatenate([spots[:, :2], np.full((count, 1), 0.3)], axis=1)
    paint = rng.uniform(0.15, 1.0, (count, 3))
    if town.distinct_surfaces:
        body, cabin = rng.integers(texture_counts["misc"], size=count), rng.integers(texture_counts["window"], size=count)
        body_maps, cabin_maps = _car_maps(CAR_BODY, 0.8, count, rng), _car_maps(CAR_CABIN, 1.0, count, rng)
    else:
        body, cabin = np.full(count, rng.integers(texture_counts["misc"])), np.full(count, rng.integers(texture_counts["window"]))
        body_maps = cabin_maps = None
    offset = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(count)], 1) * -0.3
    cabin_center = body_center + offset + [0, 0, 0.8]
    for body_index, cabin_index in np.unique(np.stack([body, cabin], axis=1), axis=0):
        chosen = (body == body_index) & (cabin == cabin_index)
        material = f"misc/{body_index}"
        body_walls, cabin_walls = _car_walls(body_maps, [[4.3, 1.0]], chosen), _car_walls(cabin_maps, [[1.2, 0.6]], chosen)
        _add_boxes(cars, material, material, body_center[chosen], CAR_BODY, yaw=yaw[chosen], tint=paint[chosen], **body_walls)
        cabin_tint = paint[chosen] * 0.6 + 0.2
        _add_boxes(cars, f"window/{cabin_index}", material, cabin_center[chosen], CAR_CABIN, yaw=yaw[chosen], tint=cabin_tint, **cabin_walls)
    return cars.vertices()


def _car_maps(size: np.ndarray, height_span: float, count: int, rng: np.random.Generator) -> np.ndarray:
    """uv maps (count, 4, 3, 2) of the walls of `count` boxes of `size`: each car a crop of 50 to
    100 % of its texture along its length (height_span of it upwards), the shorter walls in proportion."""
    scale = np.repeat(rng.uniform(0.5, 1.0, count), 4)
    lengths = np.tile([size[0], size[1], size[0], size[1]], count) / size[0]
    return _crop_maps(lengths * scale, height_span * scale, rng).reshape(count, 4, 3, 2)


def _car_walls(maps: np.ndarray | None, period: list, chosen: np.ndarray) -> dict:
    """_add_boxes' wall uvs of the chosen cars: their crops, or the shared period."""
    return {"uv_period": period} if maps is None else {"uv_map": maps[chosen].reshape(-1, 3, 2)}
