"""The pseudo-3D renderer: original_game.md A8 (javascript-racer v4 `render()`) in numpy.

The game draws the road front to back, one canvas polygon per segment, then sprites back to front.
Here one frame is a handful of array operations instead:
1. `project` projects the near (p1) and far (p2) edge of all DRAW_DISTANCE segments at once.
2. `visible_segments` applies the game's hill test (back-face cull, then "far edge above maxy",
   maxy = p1.screen.y of the last drawn segment) and assigns every screen row to the segment
   the canvas would have painted last on it.
3. Each road row is cut into runs (grass, rumble, road, lane marker, ...) where |column - road
   centre| crosses multiples of the row's interpolated half-width, and filled with one
   np.repeat; fog is baked into per-distance colours (sprites are never fogged).
4. Sprites, cars and the player become one batch of nearest-neighbour sampled pixels; where
   several cover a pixel, the one the game draws last (nearest) wins. Sprite alpha is binary,
   so this equals back-to-front painting.
Screen rows/columns are covered when their pixel centre (i + 0.5) lies inside a shape, as on a
canvas. A frame costs per numpy call, not per pixel, so hot paths call array methods and ufuncs
(a.repeat, m.nonzero()[0], np.add.accumulate) instead of np.repeat, np.flatnonzero, np.cumsum,
whose Python wrappers add 1.5-3 us a call. The renderer draws straight at the requested size, 84x84 included.

Deviations from the game, on purpose:
- Sprite heights scale with the screen height (H * 2/3) where the game uses W/2: identical on
  4:3 screens, and on other shapes (84x84) the frame stays a squashed 480x360 frame, as the
  paper's agent saw it, instead of flattening every sprite against the road.
- Sprite alpha is binary and sprites are sampled nearest-neighbour from mip levels (the canvas
  filters); the player's top row is rounded to a whole pixel (its sprite is cached per pose).
- The player bounce comes from PlayerState.bounce (the env draws it), so frames are
  deterministic.
"""
import functools
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from sim import sprites
from sim.track import (CAMERA_DEPTH, CAMERA_HEIGHT, COLOR_DARK, COLOR_FINISH, COLOR_LIGHT,
                       COLOR_START, DRAW_DISTANCE, FOG_DENSITY, HILL_SPEED, KIND, LANES, PLAYER_Z,
                       ROAD_WIDTH, SEGMENT_LENGTH, SKY_SPEED, SPRITE_NAMES, SPRITE_SCALE,
                       SPRITE_SIZES, TREE_SPEED)


def _hex(colour):
    return tuple(int(colour[i:i + 2], 16) for i in (1, 3, 5))


# Spec A9. Rows: COLOR_* of a segment; columns: grass, rumble, road, lane.
GRASS, RUMBLE, ROAD, LANE = 0, 1, 2, 3
PALETTE = np.zeros((4, 4, 3), dtype=np.float64)
PALETTE[COLOR_LIGHT] = [_hex("#10AA10"), _hex("#555555"), _hex("#6B6B6B"), _hex("#CCCCCC")]
PALETTE[COLOR_DARK] = [_hex("#009A00"), _hex("#BBBBBB"), _hex("#696969"), _hex("#696969")]
PALETTE[COLOR_START] = [(255, 255, 255)] * 4
PALETTE[COLOR_FINISH] = [(0, 0, 0)] * 4
SKY = _hex("#72D7EE")  # the canvas behind the background
FOG = np.array(_hex("#005108"), dtype=np.float64)
RUMBLE_WIDTH = 1 / max(6, 2 * LANES)  # of the half-width
LANE_WIDTH = 1 / max(32, 8 * LANES)   # of the half-width
# A road row is 9 runs: grass, rumble, road, lane, road, lane, road, rumble, grass, split at
# these multiples of the half-width from the centre (3 lanes: markers at -1/3 and +1/3).
LANE_CENTRES = [-1 + k * 2 / LANES for k in range(1, LANES)]
EDGES = np.array([-1 - RUMBLE_WIDTH, -1]
                 + [c + s * LANE_WIDTH / 2 for c in LANE_CENTRES for s in (-1, 1)]
                 + [1, 1 + RUMBLE_WIDTH])
RUNS = [GRASS, RUMBLE, ROAD] + [LANE, ROAD] * (LANES - 1) + [RUMBLE, GRASS]
N_AHEAD = np.arange(DRAW_DISTANCE)
FOG_FACTOR = np.exp(-FOG_DENSITY * (N_AHEAD / DRAW_DISTANCE) ** 2)  # exponentialFog(n/D)
LUMA = np.array([0.2126, 0.7152, 0.0722])
PLAYER_SCALE = CAMERA_DEPTH / PLAYER_Z
# the player's sprite by [uphill][turning left, straight, right]
PLAYER_KINDS = tuple(tuple(KIND[f"PLAYER_{'UPHILL_' if uphill else ''}{turn}"]
                           for turn in ("LEFT", "STRAIGHT", "RIGHT")) for uphill in (False, True))
# draw-order slots inside one segment: cars, then roadside sprites, then the player
# (original_game.md A8.6)
CAR_SLOT, SPRITE_SLOT, PLAYER_SLOT = 0, 1 << 20, 1 << 21
SEGMENT_SLOTS = 1 << 22
# Rows of an instance table (sprites and cars, one column each; float64 holds every value
# exactly): unwrapped segment, place in it (0 at p1), box per unit of scale (left x, top y
# relative to the projected point, width, height), source width, atlas kind * depth, and the
# drawing order key (ascending = drawn later: farther segments first, then the slot).
SEGMENT, PERCENT, BOX, SOURCE_W, KIND_BASE, ORDER = 0, 1, slice(2, 6), 6, 7, 8
SOURCE_MASK = (1 << 32) - 1  # the atlas index in a packed sample key


def pack(rgb):
    """uint8 RGB (..., 3) -> uint32 pixels whose bytes in memory are R, G, B, 255."""
    rgb = np.asarray(rgb, dtype=np.uint32)
    return rgb[..., 0] | rgb[..., 1] << 8 | rgb[..., 2] << 16 | np.uint32(255) << 24


def _run_colours():
    """(D, 4, 9) packed colour of each run of a road row, per distance n (fog) and COLOR_*;
    only LIGHT has lane markers, elsewhere they are road."""
    fog = FOG_FACTOR[:, None, None]
    fogged = np.floor(PALETTE[None] * fog[..., None] + FOG * (1 - fog[..., None]) + 0.5)
    runs = np.array([RUNS if band == COLOR_LIGHT else [ROAD if r == LANE else r for r in RUNS]
                     for band in range(4)])
    return pack(fogged[:, np.arange(4)[:, None], runs])


RUN_COLOURS = _run_colours()
RUN_COLOURS_FLAT = RUN_COLOURS.reshape(-1, len(RUNS))
SKY_PIXEL = pack(SKY)


def to_gray(rgb):
    """(H, W, 3) uint8 -> (H, W, 1) uint8 luminance floor(0.2126R + 0.7152G + 0.0722B + 0.5)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"to_gray expects an (H, W, 3) image, got shape {rgb.shape}")
    return np.floor(rgb @ LUMA + 0.5).astype(np.uint8)[..., None]


class RoadArrays:
    """Per-track arrays laid out so the DRAW_DISTANCE segments ahead of any base segment are
    plain slices [base:base+D] (the first D segments are appended after the last one)."""

    def __init__(self, track):
        n = track.n_segments
        if n <= DRAW_DISTANCE:
            raise ValueError(f"track {track.name!r} has {n} segments; the renderer needs more "
                             f"than DRAW_DISTANCE = {DRAW_DISTANCE}")
        wrap = np.arange(n + DRAW_DISTANCE) % n
        self.n_segments, self.length = n, track.length
        self.y1, self.y2 = track.y1, track.y2
        self.curve = track.curve[wrap]
        self.segment = wrap
        self.world_y = np.stack((track.y1[wrap], track.y2[wrap]))
        self.world_z = np.stack((wrap * float(SEGMENT_LENGTH), (wrap + 1) * float(SEGMENT_LENGTH)))
        self.color = track.color[wrap].astype(np.int64)
        self.uphill = (track.y2 > track.y1)[wrap].tolist()  # read once a frame: a plain list


@dataclass
class Projection:
    """The screen geometry of the DRAW_DISTANCE segments ahead of the camera (n = 0 is the
    camera's own segment). Row 0 of each (2, D) array is the near edge p1, row 1 the far edge
    p2; screen values are rounded like the game's JS Math.round, floor(v + 0.5)."""
    base: int              # track index of segment n = 0
    camera_z: np.ndarray   # (2, D) p.camera.z
    camera_y: np.ndarray   # (2, D) p.camera.y
    screen: np.ndarray     # (4, 2, D) scale, x, y, w below, in one array for one-call gathers
    player_n: int          # n of the player's segment
    player_percent: float  # how far the player is through its segment
    player_y: float        # world height of the road under the player

    @property
    def scale(self):  # (2, D) p.screen.scale = CAMERA_DEPTH / p.camera.z
        return self.screen[0]

    @property
    def x(self):  # (2, D) screen x of the road centre
        return self.screen[1]

    @property
    def y(self):  # (2, D) screen y
        return self.screen[2]

    @property
    def w(self):  # (2, D) screen half-width of the road
        return self.screen[3]


@functools.cache
def _screen_transform(width, height):
    """(3, 1, 1) factors and centres taking scale * (camera x, camera y, ROAD_WIDTH) to screen
    x, y and half-width."""
    return (np.array([width / 2, -height / 2, width / 2])[:, None, None],
            np.array([width / 2, height / 2, 0.0])[:, None, None])


def project(road, position, player_x, width, height):
    """Project segments base..base+D-1 like original_game.md A8 steps 1-5, all n at once
    (road: RoadArrays)."""
    base = int(position // SEGMENT_LENGTH) % road.n_segments
    base_percent = (position % SEGMENT_LENGTH) / SEGMENT_LENGTH
    player_z = position + PLAYER_Z
    player_segment = int(player_z // SEGMENT_LENGTH) % road.n_segments
    player_percent = (player_z % SEGMENT_LENGTH) / SEGMENT_LENGTH
    y1, y2 = float(road.y1[player_segment]), float(road.y2[player_segment])
    player_y = y1 + (y2 - y1) * player_percent
    ahead = slice(base, base + DRAW_DISTANCE)

    # x += dx; dx += curve, in the game's order (accumulate adds sequentially)
    dx = np.empty(DRAW_DISTANCE)
    dx[0] = -road.curve[base] * base_percent
    dx[1:] = road.curve[base:base + DRAW_DISTANCE - 1]
    np.add.accumulate(dx, out=dx)
    # camera x, camera y and a row of ROAD_WIDTH: x, y and w are then one chain of array ops
    camera = np.empty((3, 2, DRAW_DISTANCE))
    # camera x: x - player_x ROAD_WIDTH at p1, that + dx at p2 (exactly the game's -camX and
    # dx - camX: negating a difference only swaps its operands)
    near_x = camera[0, 0]
    near_x[0] = 0.0
    np.add.accumulate(dx[:-1], out=near_x[1:])
    near_x -= player_x * ROAD_WIDTH
    np.add(dx, near_x, out=camera[0, 1])
    camera_y = camera[1]
    np.subtract(road.world_y[:, ahead], player_y + CAMERA_HEIGHT, out=camera_y)
    camera[2] = ROAD_WIDTH
    if base + DRAW_DISTANCE > road.n_segments:  # looped segments: camZ = position - length
        camera_z = road.world_z[:, ahead] - (position - road.length
                                             * (road.segment[ahead] < base))
    else:
        camera_z = road.world_z[:, ahead] - position
    screen = np.empty((4, 2, DRAW_DISTANCE))
    scale, xyw = screen[0], screen[1:]
    if base_percent == 0:  # p1 of n = 0 sits exactly at the camera (the game divides by
        camera_z[0, 0] = np.inf  # zero there); it is never drawn, so give it scale 0
        np.divide(CAMERA_DEPTH, camera_z, out=scale)
        camera_z[0, 0] = 0.0
    else:
        np.divide(CAMERA_DEPTH, camera_z, out=scale)
    # round(W/2 + s cx W/2), round(H/2 - s cy H/2), round(s ROAD_WIDTH W/2), the same float
    # results as the game's expressions (halving is exact, a + -b is a - b)
    factor, centre = _screen_transform(width, height)
    np.multiply(scale, camera, out=xyw)
    xyw *= factor
    xyw += centre
    xyw += 0.5
    np.floor(xyw, out=xyw)
    return Projection(base, camera_z, camera_y, screen,
                      int((player_segment - base) % road.n_segments), player_percent, player_y)


def visible_segments(proj, height):
    """The game's hill test and the canvas's painting order.

    Returns (drawn, maxy, row_owner): drawn, the n of the segments whose road polygon is drawn
    (ascending); maxy, the game's maxy after each of them (their p1.screen.y, v4); row_owner
    (height,) the n of the segment painted last on each row, -1 where only background shows.
    """
    top, bottom = proj.y[1], proj.y[0]
    candidates = ((proj.camera_z[0] > CAMERA_DEPTH) & (top < bottom)).nonzero()[0]
    # maxy only changes at a drawn segment and becomes its p1.screen.y (v4), which can rise
    # again past a crest, so this is a scan over the (few dozen) candidates, not a cummin.
    drawn, drawn_maxy = [], []
    row_owner = [-1] * height
    maxy = height
    for n, t, b in zip(candidates.tolist(), top[candidates].astype(np.int64).tolist(),
                       bottom[candidates].astype(np.int64).tolist()):
        if t < maxy:
            drawn.append(n)
            drawn_maxy.append(b)
            maxy = b
            if t < 0:
                t = 0
            if b > height:
                b = height
            if t < b:  # a farther segment paints over whatever was there
                row_owner[t:b] = [n] * (b - t)
    return drawn, drawn_maxy, np.array(row_owner, dtype=np.int64)


def segment_clip(drawn, drawn_maxy, height, n):
    """The game's segment.clip of segments n: maxy when the road pass came to them."""
    # height before the first drawn segment, then the maxy of the last drawn one nearer than n
    return np.array([height] + drawn_maxy, dtype=np.float64).take(
        np.array(drawn, dtype=np.int64).searchsorted(n))


def road_rows(proj, row_owner):
    """Per road row: (rows, n, centre, half_width) interpolated at the row's pixel centre."""
    rows = (row_owner >= 0).nonzero()[0]
    n = row_owner[rows]
    x1, x2, y1, y2, w1, w2 = proj.screen[1:].reshape(6, -1).take(n, axis=1)
    t = (y1 - (rows + 0.5)) / (y1 - y2)  # 0 at the near edge, 1 at the far edge
    centre = x1 + (x2 - x1) * t
    half_width = w1 + (w2 - w1) * t
    return rows, n, centre, half_width


def road_runs(centre, half_width, width):
    """(R, 9) pixel counts of the runs grass, rumble, road, lane, road, lane, road, rumble,
    grass across each row: a column is inside a shape when its centre (c + 0.5) is."""
    edges = centre[:, None] + half_width[:, None] * EDGES
    edges -= 0.5
    np.ceil(edges, out=edges)
    bounds = np.empty((len(centre), len(EDGES) + 2), dtype=np.int64)
    bounds[:, 0], bounds[:, -1] = 0, width
    np.minimum(np.maximum(edges, 0, out=edges), width, out=edges)
    bounds[:, 1:-1] = edges
    return bounds[:, 1:] - bounds[:, :-1]


def _mip_levels(bitmap):
    """The bitmap and its successive 2x2 reductions, down to one pixel wide or high."""
    levels = [bitmap]
    while min(levels[-1].shape[:2]) > 1:
        levels.append(sprites.box_reduce(levels[-1], 2))
    return levels


class SpriteAtlas:
    """All sprite bitmaps and their mip levels flattened into one pixel array, so a batch of
    sprites of different kinds and sizes is sampled with a single gather. Per (kind, level)
    tables are indexed by kind * depth + level (kinds with fewer levels repeat their last)."""

    def __init__(self):
        chunks, base, widths, heights, counts = [], [], [], [], []
        offset = 0
        for name in SPRITE_NAMES:
            levels = _mip_levels(sprites.sprite(name))
            base.append([]), widths.append([]), heights.append([])
            for level in levels:
                base[-1].append(offset)
                heights[-1].append(level.shape[0])
                widths[-1].append(level.shape[1])
                chunks.append(level.reshape(-1, 4))
                offset += level.shape[0] * level.shape[1]
            counts.append(len(levels))
        pixels = np.concatenate(chunks)
        self.colour = pack(pixels[:, :3])
        self.opaque = pixels[:, 3] > 0
        self.depth = depth = max(counts)
        pad = lambda rows: np.array([r + [r[-1]] * (depth - len(r)) for r in rows],
                                    dtype=np.int64).ravel()
        self.base = pad(base)
        self.size = np.stack((pad(widths), pad(heights)))  # (2, kinds * depth)
        self.source_w = np.array([SPRITE_SIZES[name][0] for name in SPRITE_NAMES], dtype=np.float64)
        self.source_h = np.array([SPRITE_SIZES[name][1] for name in SPRITE_NAMES], dtype=np.float64)


@functools.cache
def sprite_atlas():
    return SpriteAtlas()


@functools.cache
def background_layer(name, width, height):
    """Background strip `name` resampled to (height, 2*width), packed, and tiled to 3*width so
    any rotation of its visible half is a plain slice: (pixels, opaque)."""
    image = Image.fromarray(sprites.background(name)).resize((2 * width, height),
                                                             Image.Resampling.BOX)
    rgba = np.asarray(image)
    rgba = np.concatenate([rgba, rgba[:, :width]], axis=1)
    return pack(rgba[..., :3]), rgba[..., 3] >= 128


def format_lap_time(seconds):
    """The HUD's time format: m.ss.t, or s.t under a minute (original_game.md A2)."""
    tenths = int(seconds * 10) % 10
    whole = int(seconds)
    if whole >= 60:
        return f"{whole // 60}.{whole % 60:02d}.{tenths}"
    return f"{whole}.{tenths}"


class Renderer:
    """Draws the track from a PlayerState (+ Traffic) straight at any screen size.

    Everything that does not change between frames (per-track slices, sprite sizes in screen
    units, resampled background strips, the sprite atlas) is prepared here once.
    """

    def __init__(self, track, width, height, *, human=False):
        for name, value in (("width", width), ("height", height)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        width, height = int(width), int(height)
        self.road = RoadArrays(track)
        self.track, self.width, self.height, self.human = track, width, height, human
        self.resolution = height / 480
        self.layers = [background_layer(name, width, height) for name in ("sky", "hills", "trees")]
        self.atlas = sprite_atlas()
        # sprite pixels per unit of projected scale. The game uses W/2 for both sizes; heights
        # here use H * 2/3 instead, which is the same on 4:3 screens (480x360 ...) and keeps
        # an 84x84 frame equal to a 480x360 one squashed (the paper's input), sprites included.
        self.kind_size = np.stack((self.atlas.source_w * (width / 2 * SPRITE_SCALE * ROAD_WIDTH),
                                   self.atlas.source_h * (height * 2 / 3 * SPRITE_SCALE
                                                          * ROAD_WIDTH)))
        # cars: an instance table by kind, the box centred on the car (the offset is added
        # per frame)
        self.car_table = self._instance_table(np.arange(len(SPRITE_NAMES)), CAR_SLOT)
        self.car_table[BOX] = (-self.kind_size[0] / 2, -self.kind_size[1], *self.kind_size)
        self._prepare_roadside(track)
        self.screen_limit = np.array([[width], [height]])  # (2, 1) columns, rows
        self.player_cache = {}  # sprite kind -> its opaque pixels at the top of the screen
        self._allocate_frame()

    def _allocate_frame(self):
        """The frame buffers: packed pixels, their bytes (a view) and the kept background
        composite."""
        self.frame_pixels = np.empty((self.height, self.width), dtype=np.uint32)
        self.frame_bytes = self.frame_pixels.view(np.uint8).reshape(self.height, self.width, 4)
        self.background = np.empty((self.height, self.width), dtype=np.uint32)
        self.background_placement = None  # of the layers composited in self.background
        self.font = ImageFont.load_default() if self.human else None

    def __getstate__(self):  # a pickled view would come back as a copy, and fonts do not pickle
        state = self.__dict__.copy()
        for buffer in ("frame_pixels", "frame_bytes", "background", "font"):
            del state[buffer]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._allocate_frame()

    def set_sprites(self, track):
        """Draw `track`'s roadside sprites from now on: the same road with a new sprite layout
        (a with_sprites copy), so the per-track road arrays and caches are kept."""
        same_road = track.n_segments == self.road.n_segments and all(
            a is b or np.array_equal(a, b)  # a with_sprites copy shares the very arrays
            for a, b in ((track.curve, self.track.curve), (track.y1, self.track.y1),
                         (track.color, self.track.color)))
        if not same_road:
            raise ValueError(f"set_sprites needs the renderer's road; track {track.name!r} "
                             f"differs from {self.track.name!r}")
        self.track = track
        self._prepare_roadside(track)

    def _prepare_roadside(self, track):
        """The roadside sprites of unwrapped segments 0..N+D-1 (the first D segments' sprites
        are repeated after the last) as an instance table in drawing order (segment descending,
        placement order within one), so those of segments base+1..base+D-1 are one slice that
        is already in drawing order: columns nearer_from[base + D]:nearer_from[base + 1]."""
        n, m = track.n_segments, len(track.sprite_kind)
        start = np.concatenate([track.sprite_start, track.sprite_start[1:DRAW_DISTANCE + 1] + m])
        self.nearer_from = start[-1] - start  # how many sprites are on segments >= s
        segment = np.arange(n + DRAW_DISTANCE).repeat(np.diff(start))
        rank = np.arange(len(segment)) - start.take(segment)
        # where each sprite goes in drawing order: after the sprites of farther segments
        draw = np.empty_like(segment)
        draw[self.nearer_from.take(segment + 1) + rank] = np.arange(len(segment))
        segment, rank = segment.take(draw), rank.take(draw)
        draw -= (draw >= m) * m  # the repeated sprites are the first ones again
        kind = track.sprite_kind.astype(np.int64).take(draw)
        offset = track.sprite_offset.take(draw)
        width, height = self.kind_size.take(kind, axis=1)
        # a sprite extends left of its point when its offset is negative
        table = self._instance_table(kind, SPRITE_SLOT + rank)
        table[SEGMENT], table[PERCENT] = segment, 0.0
        table[BOX] = (offset * ROAD_WIDTH * self.width / 2 - width * (offset < 0), -height,
                      width, height)
        table[ORDER] -= segment * SEGMENT_SLOTS
        self.sprite_table = table

    def _instance_table(self, kind, slot):
        """An instance table for sprites of `kind` with their kind's columns and order slot
        filled in (segment, percent and box still to fill; ORDER still lacks the segment)."""
        table = np.zeros((ORDER + 1, len(kind)))
        table[SOURCE_W] = self.atlas.source_w.take(kind)
        table[KIND_BASE] = kind * self.atlas.depth
        table[ORDER] = slot
        return table

    # --- passes ---
    def _background(self, player, player_y, out):
        """Sky, hills and trees (original_game.md A8 "Background") on all of `out`. The layers
        move only on curves and hills, so the last composite is kept and reused."""
        strip, lift = 2 * self.width, self.resolution
        placement = (math.floor(lift * SKY_SPEED * player_y + 0.5),
                     math.floor(strip * player.sky_offset) % strip,
                     math.floor(lift * HILL_SPEED * player_y + 0.5),
                     math.floor(strip * player.hill_offset) % strip,
                     math.floor(lift * TREE_SPEED * player_y + 0.5),
                     math.floor(strip * player.tree_offset) % strip)
        if placement != self.background_placement:
            self._composite_background(placement, self.background)
            self.background_placement = placement
        out[:] = self.background

    def _composite_background(self, placement, out):
        """The three layers at their vertical shift and first column (placement: both of each
        layer in turn) on all of `out`."""
        rows = self.height
        for layer, (pixels, opaque) in enumerate(self.layers):
            shift, start = placement[2 * layer:2 * layer + 2]
            lo, hi = min(max(shift, 0), rows), min(max(self.height + shift, 0), rows)
            window = (slice(lo - shift, hi - shift), slice(start, start + self.width))
            if layer == 0:  # the opaque sky; the canvas colour shows where it does not reach
                out[:lo] = SKY_PIXEL
                out[hi:rows] = SKY_PIXEL
                out[lo:hi] = pixels[window]
            elif lo < hi:
                np.copyto(out[lo:hi], pixels[window], where=opaque[window])

    def _road(self, proj, row_owner, out):
        rows, n, centre, half_width = road_rows(proj, row_owner)
        if not len(rows):
            return
        runs = road_runs(centre, half_width, self.width)
        # (n, band) -> row n * 4 + band of the flat table: one take beats 2-D fancy indexing
        band = self.road.color.take(n + proj.base)
        band += n * 4
        colours = RUN_COLOURS_FLAT.take(band, axis=0)
        first, last = rows[0], rows[-1]
        if last - first + 1 == len(rows):  # the usual case: one block of rows (a plain slice)
            rows = slice(first, last + 1)
        out[rows] = colours.ravel().repeat(runs.ravel()).reshape(-1, self.width)

    def _instances(self, proj, traffic):
        """The instance table of every roadside sprite and car on segments n = 1..D-1, in
        drawing order; None if there are none. n = 0 never gets its sprites or cars drawn
        (original_game.md A12.5)."""
        table = self.sprite_table[:, self.nearer_from[proj.base + DRAW_DISTANCE]:
                                  self.nearer_from[proj.base + 1]]
        if traffic is None or not len(traffic.z):
            return table if table.shape[1] else None
        # z of segments base+1..base+D-1 (mod N): comparisons with whole segments' z are
        # exactly the floored segment index's, and cheaper
        z, length = traffic.z, self.road.length
        near_z = (proj.base + 1) * SEGMENT_LENGTH
        far_z = (proj.base + DRAW_DISTANCE) * SEGMENT_LENGTH
        if far_z <= length:
            ahead = (z >= near_z) & (z < far_z)
        else:
            ahead = (z >= near_z) | (z < far_z - length)
        cars = ahead.nonzero()[0]
        if not len(cars):
            return table if table.shape[1] else None
        car_z = z.take(cars)
        kind = traffic.kind.take(cars)
        car_table = self.car_table.take(kind, axis=1)
        segment = car_table[SEGMENT]
        np.floor_divide(car_z, SEGMENT_LENGTH, out=segment)
        if far_z > length:  # cars past the lap end belong to the repeated segments
            segment += (segment <= proj.base) * self.road.n_segments
        np.remainder(car_z, SEGMENT_LENGTH, out=car_table[PERCENT])
        car_table[PERCENT] /= SEGMENT_LENGTH
        car_table[BOX.start] += traffic.offset.take(cars) * (ROAD_WIDTH * self.width / 2)
        car_table[ORDER] += cars - segment * SEGMENT_SLOTS
        table = np.concatenate((table, car_table), axis=1)
        # the keys are unique, so any sort gives this order; timsort merges the roadside run
        return table.take(table[ORDER].argsort(kind="stable"), axis=1)

    def _player_pose(self, proj, player):
        """The player's sprite kind: turning while moving, uphill when its segment climbs."""
        steer = player.steer * player.speed
        turn = 0 if steer < 0 else 2 if steer > 0 else 1
        return PLAYER_KINDS[self.road.uphill[proj.base + proj.player_n]][turn]

    def _player_pixels(self, proj, player):
        """Spec A8.7: the player's sprite centred at W/2, standing on the road height under the
        player (always the bottom row: the camera rides CAMERA_HEIGHT above it), bounced.
        Returns (priority, pixel, source) of its opaque pixels, from a per-pose cache: the
        size never changes, so only the (rounded) row it starts on moves."""
        kind = self._player_pose(proj, player)
        n, p = proj.player_n, proj.player_percent
        near, far = proj.camera_y[:, n].tolist()
        camera_y = near + (far - near) * p
        bottom = self.height / 2 - PLAYER_SCALE * camera_y * self.height / 2
        bottom += player.bounce * self.resolution
        if kind not in self.player_cache:
            w, h = self.kind_size[:, kind] * PLAYER_SCALE
            rows = math.ceil(h - 0.5)
            _, key = self._sample(np.array([[(self.width - w) / 2], [0.0], [w], [h]]),
                                  np.array([np.inf]), self.atlas.source_w[[kind]],
                                  np.array([kind * self.atlas.depth]), rows)
            key.sort()  # row by row again (the pixel index is the key's high half)
            pixel, source = key >> 32, key & SOURCE_MASK
            opaque = self.atlas.opaque[source]
            row_start = np.searchsorted(pixel[opaque] // self.width, np.arange(rows + 1))
            self.player_cache[kind] = (pixel[opaque], source[opaque], row_start.tolist(), rows)
        pixel, source, row_start, rows = self.player_cache[kind]
        top = math.floor(bottom - rows + 0.5)
        first = row_start[min(max(-top, 0), rows)]  # only the rows on screen
        last = row_start[min(max(self.height - top, 0), rows)]
        order = PLAYER_SLOT - (proj.base + n) * SEGMENT_SLOTS  # an instance table ORDER
        return order, pixel[first:last] + top * self.width, source[first:last]

    def _sample(self, box, clip, source_w, kind_base, screen_rows):
        """Nearest-neighbour sampling of instances: box (4, I) left x, top y, width and height
        on screen, clip (I,) bottom clip row, source_w and kind_base (I,) their kind's source
        width and atlas kind * depth, on the first `screen_rows` rows of the screen; a pixel
        is covered when its centre is inside. Returns (pixels per instance, key) with key =
        pixel index << 32 | atlas index for every covered pixel, grouped by instance in order
        (one packed array halves the gathers of the pixel expansion), column by column within
        an instance (its pixels are distinct, so their order does not matter)."""
        atlas = self.atlas
        origin, size = box[:2], box[2:]
        first = np.ceil(origin - 0.5)
        np.maximum(first, 0, out=first)
        end = origin + size
        np.minimum(end[1], clip, out=end[1])
        end -= 0.5
        np.ceil(end, out=end)
        np.minimum(end, self.screen_limit if screen_rows == self.height else
                   np.array([[self.width], [screen_rows]]), out=end)
        end -= first  # covered columns, covered rows (whole numbers)
        np.maximum(end, 0, out=end)
        count = end.astype(np.int64)
        count[1] *= count[0] > 0  # no rows for an instance with no column (off to the side)
        first = first.astype(np.int64)
        # mip level: the smallest reduction still at least as wide as the drawn sprite
        # (a kind's levels past its last repeat the last one in the atlas tables)
        level = np.log2(np.maximum(source_w / size[0], 1.0)).astype(np.int64)
        np.minimum(level, atlas.depth - 1, out=level)
        level += kind_base
        level_size = atlas.size.take(level, axis=1)  # (2, I) width, height of the sampled bitmap
        # every covered column then every covered row, with its source column / source row;
        # the scale is separable, so a pixel's source is its source row start + source column.
        # Per-instance values reach their columns and rows by repeat (cheaper than a gather).
        flat_count = count.ravel()
        run_start = np.add.accumulate(flat_count) - flat_count
        value = np.arange(int(np.add.reduce(flat_count)))
        value -= (run_start - first.ravel()).repeat(flat_count)
        sampled = value + 0.5
        sampled -= origin.ravel().repeat(flat_count)
        sampled *= (level_size / size).ravel().repeat(flat_count)
        sampled = sampled.astype(np.int64)
        np.minimum(sampled, (level_size.ravel() - 1).repeat(flat_count), out=sampled)
        columns, rows = count
        n_columns = int(np.add.reduce(columns))
        column_key = value[:n_columns] << 32
        column_key += sampled[:n_columns]
        row_key = value[n_columns:] * (self.width << 32)
        row_key += atlas.base.take(level).repeat(rows)
        row_key += sampled[n_columns:] * level_size[0].repeat(rows)
        # pixels: each covered column of an instance times that instance's covered rows
        # (sprites are taller than wide: fewer, longer runs to repeat than row by row)
        per_column = rows.repeat(columns)
        pixels = columns * rows
        column_start = np.add.accumulate(per_column) - per_column
        # a pixel's row in row_key: its place in its column's run + its instance's first row
        # (run_start counts from value[0], row_key from value[n_columns])
        shift = column_start - run_start[len(clip):].repeat(columns)
        shift += n_columns
        row = np.arange(int(np.add.reduce(pixels)))
        row -= shift.repeat(per_column)
        key = column_key.repeat(per_column)
        key += row_key.take(row)
        return pixels, key

    def _sprites(self, proj, drawn, drawn_maxy, table, player_pixels, out):
        """Draw the instance table (in drawing order) and the player back to front (the
        game's order) with one assignment; alpha is binary, so this is exactly its painting."""
        flat = out.reshape(-1)
        colour = self.atlas.colour
        player_order, player_pixel, player_source = player_pixels
        if table is None:
            flat[player_pixel] = colour.take(player_source)
            return
        n = (table[SEGMENT] - proj.base).astype(np.int64)
        # scale, x and y at p1 and p2 of each instance's segment, interpolated at its percent
        # (roadside sprites stand at p1: percent 0 gives p1's values exactly)
        ends = proj.screen[:3].reshape(6, -1).take(n, axis=1)
        near, point = ends[0::2], ends[1::2]
        point -= near
        point *= table[PERCENT]
        point += near
        box = table[BOX] * point[0]
        box[0] += point[1]
        box[1] += point[2]
        count, key = self._sample(box, segment_clip(drawn, drawn_maxy, self.height, n),
                                  table[SOURCE_W], table[KIND_BASE].astype(np.int64),
                                  self.height)
        # the player goes between the instances drawn before and after it
        first_after = np.add.reduce(count[:table[ORDER].searchsorted(player_order)])
        player_last = first_after == len(key)  # the usual case: nothing nearer covers a pixel
        if not player_last:
            key = np.concatenate([key[:first_after], player_pixel << 32 | player_source,
                                  key[first_after:]])
        key = key.take(self.atlas.opaque.take(key & SOURCE_MASK).nonzero()[0])
        # keys are in drawing order and numpy's 1-D integer assignment writes repeated
        # indices in order, so the last (nearest) write wins (tests/test_render.py checks it)
        flat[key >> 32] = colour.take(key & SOURCE_MASK)
        if player_last:
            flat[player_pixel] = colour.take(player_source)

    def _hud(self, player, out):
        image = Image.fromarray(out)
        draw = ImageDraw.Draw(image)
        mph = 5 * math.floor(player.speed / 500 + 0.5)
        progress = 100 * player.position / self.track.length
        text = (f"{mph:3d} mph   lap {player.lap + 1}   {progress:4.1f}%   "
                f"time {format_lap_time(player.lap_time)}")
        bottom = draw.textbbox((4, 3), text, font=self.font)[3]
        draw.rectangle((0, 0, self.width, bottom + 3), fill=(0, 0, 0))
        draw.text((4, 3), text, font=self.font, fill=(255, 255, 255))
        out[:] = np.asarray(image)

    def render(self, player, traffic=None):
        """The (height, width, 3) uint8 frame, a new array each call (the caller may keep it)."""
        proj = project(self.road, player.position, player.x, self.width, self.height)
        drawn, drawn_maxy, row_owner = visible_segments(proj, self.height)
        pixels = self.frame_pixels
        self._background(player, proj.player_y, pixels)  # road rows are painted over whole
        self._road(proj, row_owner, pixels)
        self._sprites(proj, drawn, drawn_maxy, self._instances(proj, traffic),
                      self._player_pixels(proj, player), pixels)
        frame = np.empty((self.height, self.width, 3), dtype=np.uint8)
        for channel in range(3):  # three plain copies beat one strided copyto by 3x
            frame[..., channel] = self.frame_bytes[..., channel]
        if self.human:
            self._hud(player, frame)
        return frame
