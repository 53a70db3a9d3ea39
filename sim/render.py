"""The pseudo-3D renderer: spec A8 (javascript-racer v4 `render()`) vectorised with numpy.

The game draws the road front to back, one canvas polygon per segment, then sprites back to front.
Here one frame is a handful of array operations instead:
1. `project` projects the near (p1) and far (p2) edge of all DRAW_DISTANCE segments at once.
2. `visible_segments` applies the game's hill test (back-face cull, then "far edge above maxy",
   maxy = p1.screen.y of the last drawn segment) and assigns every screen row to the segment
   the canvas would have painted last on it.
3. Each road row is classified per column (grass, rumble, road, lane marker) by comparing
   |column - road centre| with the row's interpolated half-width; fog is one blend per row.
4. Sprites, cars and the player become one batch of nearest-neighbour sampled pixels; where
   several cover a pixel, the one the game draws last (nearest) wins. Sprite alpha is binary,
   so this equals back-to-front painting.
Screen rows/columns are covered when their pixel centre (i + 0.5) lies inside a shape, as on a
canvas. The renderer draws straight at the requested size, 84x84 included.
"""
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from sim import sprites
from sim.track import (CAMERA_DEPTH, CAMERA_HEIGHT, COLOR_DARK, COLOR_FINISH, COLOR_LIGHT,
                       COLOR_START, DRAW_DISTANCE, FOG_DENSITY, HILL_SPEED, LANES, PLAYER_Z,
                       ROAD_WIDTH, SEGMENT_LENGTH, SKY_SPEED, SPRITE_NAMES, SPRITE_SCALE,
                       SPRITE_SIZES, TREE_SPEED)


def _hex(colour):
    return tuple(int(colour[i:i + 2], 16) for i in (1, 3, 5))


# Spec A9. Rows: COLOR_* of a segment; columns: grass, rumble, road, lane (DARK/START/FINISH
# have no lane markers: their lane entry repeats the road colour).
GRASS, RUMBLE, ROAD, LANE = 0, 1, 2, 3
PALETTE = np.zeros((4, 4, 3), dtype=np.float64)
PALETTE[COLOR_LIGHT] = [_hex("#10AA10"), _hex("#555555"), _hex("#6B6B6B"), _hex("#CCCCCC")]
PALETTE[COLOR_DARK] = [_hex("#009A00"), _hex("#BBBBBB"), _hex("#696969"), _hex("#696969")]
PALETTE[COLOR_START] = [(255, 255, 255)] * 4
PALETTE[COLOR_FINISH] = [(0, 0, 0)] * 4
SKY = np.array(_hex("#72D7EE"), dtype=np.uint8)
FOG = np.array(_hex("#005108"), dtype=np.float64)
RUMBLE_WIDTH = 1 / max(6, 2 * LANES)   # of the half-width
LANE_WIDTH = 1 / max(32, 8 * LANES)   # of the half-width
LUMA = np.array([0.2126, 0.7152, 0.0722])
PLAYER_SCALE = CAMERA_DEPTH / PLAYER_Z
KIND = {name: i for i, name in enumerate(SPRITE_NAMES)}
# draw-order slots inside one segment: cars, then roadside sprites, then the player (spec A8.6)
CAR_SLOT, SPRITE_SLOT, PLAYER_SLOT = 0, 1 << 20, 1 << 21
SEGMENT_SLOTS = 1 << 22


def js_round(x):
    """JavaScript's Math.round: floor(x + 0.5), not round-half-even."""
    return np.floor(np.asarray(x, dtype=np.float64) + 0.5)


def to_gray(rgb):
    """(H, W, 3) uint8 -> (H, W, 1) uint8 luminance floor(0.2126R + 0.7152G + 0.0722B + 0.5)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"to_gray expects an (H, W, 3) image, got shape {rgb.shape}")
    return np.floor(rgb @ LUMA + 0.5).astype(np.uint8)[..., None]


@dataclass
class Projection:
    """The screen geometry of the DRAW_DISTANCE segments ahead of the camera (n = 0 is the
    camera's own segment). Edge 1 is a segment's near edge p1, edge 2 its far edge p2."""
    segment: np.ndarray    # int64 (D,) track index of segment n
    camera_z1: np.ndarray  # p1.camera.z
    camera_y1: np.ndarray  # p1.camera.y
    camera_y2: np.ndarray
    scale1: np.ndarray     # p1.screen.scale = CAMERA_DEPTH / p1.camera.z
    scale2: np.ndarray
    x1: np.ndarray         # screen x of the road centre (rounded like the game)
    y1: np.ndarray         # screen y
    w1: np.ndarray         # screen half-width of the road
    x2: np.ndarray
    y2: np.ndarray
    w2: np.ndarray
    fog: np.ndarray        # exponentialFog(n / DRAW_DISTANCE)
    player_n: int          # n of the player's segment
    player_percent: float  # how far the player is through its segment
    player_y: float        # world height of the road under the player


def project(track, position, player_x, width, height):
    """Project segments base..base+D-1 like spec A8 steps 1-5 (all n at once)."""
    n_segments = track.n_segments
    base = int(position // SEGMENT_LENGTH) % n_segments
    base_percent = (position % SEGMENT_LENGTH) / SEGMENT_LENGTH
    player_z = position + PLAYER_Z
    player_segment = int(player_z // SEGMENT_LENGTH) % n_segments
    player_percent = (player_z % SEGMENT_LENGTH) / SEGMENT_LENGTH
    y1, y2 = track.y1[player_segment], track.y2[player_segment]
    player_y = y1 + (y2 - y1) * player_percent

    n = np.arange(DRAW_DISTANCE)
    segment = (base + n) % n_segments
    # x += dx; dx += curve, summed in the game's order (cumsum adds sequentially)
    dx = np.cumsum(np.concatenate(([-track.curve[base] * base_percent], track.curve[segment[:-1]])))
    x = np.cumsum(np.concatenate(([0.0], dx[:-1])))
    camera_x = player_x * ROAD_WIDTH - x
    camera_z = position - np.where(segment < base, track.length, 0)
    camera_y = player_y + CAMERA_HEIGHT

    def edge(world_x_minus_cam, world_y, world_z):
        camera_y_edge = world_y - camera_y
        cz = world_z - camera_z
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = CAMERA_DEPTH / cz
            sx = js_round(width / 2 + scale * world_x_minus_cam * width / 2)
            sy = js_round(height / 2 - scale * camera_y_edge * height / 2)
            sw = js_round(scale * ROAD_WIDTH * width / 2)
        return cz, camera_y_edge, scale, sx, sy, sw

    cz1, cy1, s1, x1, sy1, w1 = edge(0.0 - camera_x, track.y1[segment],
                                     segment * float(SEGMENT_LENGTH))
    _, cy2, s2, x2, sy2, w2 = edge(0.0 - (camera_x - dx), track.y2[segment],
                                   (segment + 1) * float(SEGMENT_LENGTH))
    fog = np.exp(-FOG_DENSITY * (n / DRAW_DISTANCE) ** 2)
    return Projection(segment, cz1, cy1, cy2, s1, s2, x1, sy1, w1, x2, sy2, w2, fog,
                      int((player_segment - base) % n_segments), player_percent, player_y)


def visible_segments(proj, height):
    """The game's hill test and the canvas's painting order, as arrays.

    Returns (drawn, clip, row_owner): drawn (D,) bool, segments whose road polygon is drawn;
    clip (D,) the game's segment.clip (maxy when segment n came up); row_owner (height,) the n
    of the segment painted last on each row, -1 where only the background shows.
    """
    candidate = (proj.camera_z1 > CAMERA_DEPTH) & (proj.y2 < proj.y1)
    candidates = np.flatnonzero(candidate)
    tops = proj.y2[candidates].astype(np.int64).tolist()
    bottoms = proj.y1[candidates].astype(np.int64).tolist()
    # maxy only ever changes at a drawn segment and is set to its p1.screen.y (v4), which may
    # rise again after a crest, so this is a short scan over the candidates, not a cummin.
    drawn_n, drawn_bottom = [], []
    row_owner = [-1] * height
    maxy = height
    for n, top, bottom in zip(candidates.tolist(), tops, bottoms):
        if top < maxy:
            drawn_n.append(n)
            drawn_bottom.append(bottom)
            maxy = bottom
            lo, hi = max(top, 0), min(bottom, height)
            if lo < hi:  # a farther segment paints over whatever was there
                row_owner[lo:hi] = [n] * (hi - lo)
    drawn = np.zeros(DRAW_DISTANCE, dtype=bool)
    drawn[drawn_n] = True
    last_drawn_before = np.searchsorted(np.array(drawn_n, dtype=np.int64),
                                        np.arange(DRAW_DISTANCE), side="left") - 1
    clip = np.where(last_drawn_before >= 0,
                    np.array(drawn_bottom + [0], dtype=np.float64)[last_drawn_before], height)
    return drawn, clip, np.array(row_owner, dtype=np.int64)


def road_rows(proj, row_owner):
    """Per road row: (rows, n, centre, half_width) interpolated at the row's pixel centre."""
    rows = np.flatnonzero(row_owner >= 0)
    n = row_owner[rows]
    top, bottom = proj.y2[n], proj.y1[n]
    t = (bottom - (rows + 0.5)) / (bottom - top)  # 0 at the near edge, 1 at the far edge
    centre = proj.x1[n] + (proj.x2[n] - proj.x1[n]) * t
    half_width = proj.w1[n] + (proj.w2[n] - proj.w1[n]) * t
    return rows, n, centre, half_width


def classify_road(columns, centre, half_width, light):
    """(R, W) GRASS/RUMBLE/ROAD/LANE of pixel centres `columns` in rows with the given road
    centre and half-width; lane markers only where `light` (the LIGHT colour band)."""
    offset = columns[None, :] - centre[:, None]
    distance = np.abs(offset)
    half = half_width[:, None]
    cls = np.where(distance < half, ROAD, np.where(distance < half * (1 + RUMBLE_WIDTH),
                                                   RUMBLE, GRASS))
    lane = np.zeros_like(distance, dtype=bool)
    for k in range(1, LANES):
        marker = offset + half - k * (2 * half / LANES)
        lane |= np.abs(marker) < half * LANE_WIDTH / 2
    cls[lane & light[:, None]] = LANE
    return cls


def _mip_levels(bitmap):
    """The bitmap and its successive 2x2 reductions (alpha-weighted colour, coverage >= 1/2)."""
    levels = [bitmap]
    while min(levels[-1].shape[:2]) > 1:
        image = levels[-1].astype(np.float64)
        h, w = image.shape[:2]
        image = np.pad(image, ((0, h % 2), (0, w % 2), (0, 0)))
        blocks = image.reshape((h + 1) // 2, 2, (w + 1) // 2, 2, 4)
        alpha = blocks[..., 3:] / 255
        coverage = alpha.mean(axis=(1, 3))
        rgb = (blocks[..., :3] * alpha).mean(axis=(1, 3)) / np.maximum(coverage, 1e-9)
        level = np.zeros(coverage.shape[:2] + (4,), dtype=np.uint8)
        level[..., :3] = np.clip(np.floor(rgb + 0.5), 0, 255)
        level[..., 3] = np.where(coverage[..., 0] >= 0.5, 255, 0)
        levels.append(level)
    return levels


class SpriteAtlas:
    """All sprite bitmaps and their mip levels flattened into one pixel array, so a batch of
    sprites of different kinds and sizes is sampled with a single gather."""

    def __init__(self):
        chunks, self.levels = [], []
        offset = 0
        self.base, self.width, self.height = [], [], []
        for name in SPRITE_NAMES:
            levels = _mip_levels(sprites.sprite(name))
            self.base.append([]), self.width.append([]), self.height.append([])
            for level in levels:
                self.base[-1].append(offset)
                self.height[-1].append(level.shape[0])
                self.width[-1].append(level.shape[1])
                chunks.append(level.reshape(-1, 4))
                offset += level.shape[0] * level.shape[1]
            self.levels.append(len(levels))
        pixels = np.concatenate(chunks)
        self.rgb = np.ascontiguousarray(pixels[:, :3])
        self.opaque = pixels[:, 3] > 0
        depth = max(self.levels)
        pad = lambda rows: np.array([r + [r[-1]] * (depth - len(r)) for r in rows], dtype=np.int64)
        self.base, self.width, self.height = pad(self.base), pad(self.width), pad(self.height)
        self.max_level = np.array(self.levels, dtype=np.int64) - 1
        self.source_w = np.array([SPRITE_SIZES[name][0] for name in SPRITE_NAMES], dtype=np.float64)
        self.source_h = np.array([SPRITE_SIZES[name][1] for name in SPRITE_NAMES], dtype=np.float64)


_ATLAS = None


def sprite_atlas():
    global _ATLAS
    if _ATLAS is None:
        _ATLAS = SpriteAtlas()
    return _ATLAS


def _resize_layer(strip, width, height):
    """A background strip resampled to (height, 2*width) and tiled to 3*width so any rotation
    of the visible half-width is a plain slice."""
    image = Image.fromarray(strip).resize((2 * width, height), Image.Resampling.BOX)
    rgba = np.asarray(image)
    tiled = np.concatenate([rgba, rgba[:, :width]], axis=1)
    return np.ascontiguousarray(tiled[..., :3]), tiled[..., 3] >= 128


def format_lap_time(seconds):
    """The HUD's time format: m.ss.t, or s.t under a minute (spec A2)."""
    tenths = int(seconds * 10) % 10
    whole = int(seconds)
    if whole >= 60:
        return f"{whole // 60}.{whole % 60:02d}.{tenths}"
    return f"{whole}.{tenths}"


class Renderer:
    """Draws the track from a PlayerState (+ Traffic) at any screen size."""

    def __init__(self, track, width, height, *, human=False):
        for name, value in (("width", width), ("height", height)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if track.n_segments <= DRAW_DISTANCE:
            raise ValueError(f"track {track.name!r} has {track.n_segments} segments; the "
                             f"renderer needs more than DRAW_DISTANCE = {DRAW_DISTANCE}")
        self.track, self.width, self.height, self.human = track, int(width), int(height), human
        self.resolution = self.height / 480
        self.columns = np.arange(self.width) + 0.5
        self.layers = [(_resize_layer(sprites.background(name), self.width, self.height), speed)
                       for name, speed in (("sky", SKY_SPEED), ("hills", HILL_SPEED),
                                           ("trees", TREE_SPEED))]
        self.atlas = sprite_atlas()
        segments = np.arange(track.n_segments)
        self.sprite_segment = np.repeat(segments, np.diff(track.sprite_start))
        self.sprite_rank = np.arange(len(track.sprite_kind)) - track.sprite_start[self.sprite_segment]
        self.sprite_kind = track.sprite_kind.astype(np.int64)
        self.frame = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self.font = ImageFont.load_default() if human else None

    # --- passes ---
    def _background(self, player, player_y, out):
        out[:] = SKY  # the canvas behind the layers
        for (rgb, opaque), speed, rotation in zip(
                (layer for layer, _ in self.layers), (speed for _, speed in self.layers),
                (player.sky_offset, player.hill_offset, player.tree_offset)):
            shift = int(js_round(self.resolution * speed * player_y))
            start = int(math.floor(2 * self.width * rotation)) % (2 * self.width)
            dst = slice(max(shift, 0), min(self.height + shift, self.height))
            src = slice(dst.start - shift, dst.stop - shift)
            if dst.start >= dst.stop:
                continue
            window = (src, slice(start, start + self.width))
            np.copyto(out[dst], rgb[window], where=opaque[window][..., None])

    def _road(self, proj, row_owner, out):
        rows, n, centre, half_width = road_rows(proj, row_owner)
        if not len(rows):
            return
        band = self.track.color[proj.segment[n]].astype(np.int64)
        cls = classify_road(self.columns, centre, half_width, band == COLOR_LIGHT)
        fog = proj.fog[n][:, None, None]
        colours = np.floor(PALETTE[band] * fog + FOG * (1 - fog) + 0.5).astype(np.uint8)
        out[rows] = colours[np.arange(len(rows))[:, None], cls]

    def _instances(self, proj, clip, player, traffic):
        """Every sprite, car and the player as arrays: kind, left x, top y, width, height,
        clip row and draw priority (higher = drawn later)."""
        half_screen = self.width / 2
        world_to_screen = half_screen * SPRITE_SCALE * ROAD_WIDTH
        parts = []
        # roadside sprites on segments n = 1..D-1 (n = 0 is never drawn, spec A12.5)
        first = proj.segment[1]
        last = first + DRAW_DISTANCE - 2
        start = self.track.sprite_start
        n_seg = self.track.n_segments
        rows = np.arange(start[first], start[min(last, n_seg - 1) + 1])
        if last >= n_seg:
            rows = np.concatenate([rows, np.arange(start[0], start[last - n_seg + 1])])
        if len(rows):
            n = (self.sprite_segment[rows] - proj.segment[0]) % n_seg
            kind = self.sprite_kind[rows]
            offset = self.track.sprite_offset[rows]
            scale = proj.scale1[n]
            w = self.atlas.source_w[kind] * scale * world_to_screen
            h = self.atlas.source_h[kind] * scale * world_to_screen
            x = proj.x1[n] + scale * offset * ROAD_WIDTH * half_screen
            x = x + w * np.where(offset < 0, -1.0, 0.0)
            parts.append((kind, x, proj.y1[n] - h, w, h, clip[n],
                          (DRAW_DISTANCE - n) * SEGMENT_SLOTS + SPRITE_SLOT + self.sprite_rank[rows]))
        if traffic is not None and len(traffic.z):
            segment = (traffic.z // SEGMENT_LENGTH).astype(np.int64) % n_seg
            n = (segment - proj.segment[0]) % n_seg
            near = np.flatnonzero((n >= 1) & (n < DRAW_DISTANCE))
            if len(near):
                n = n[near]
                percent = (traffic.z[near] % SEGMENT_LENGTH) / SEGMENT_LENGTH
                kind = traffic.kind[near].astype(np.int64)
                lerp = lambda a, b: a[n] + (b[n] - a[n]) * percent
                scale = lerp(proj.scale1, proj.scale2)
                w = self.atlas.source_w[kind] * scale * world_to_screen
                h = self.atlas.source_h[kind] * scale * world_to_screen
                x = lerp(proj.x1, proj.x2) + scale * traffic.offset[near] * ROAD_WIDTH * half_screen
                parts.append((kind, x - w / 2, lerp(proj.y1, proj.y2) - h, w, h, clip[n],
                              (DRAW_DISTANCE - n) * SEGMENT_SLOTS + CAR_SLOT + near))
        kind = KIND[self._player_pose(proj, player)]
        w = self.atlas.source_w[kind] * PLAYER_SCALE * world_to_screen
        h = self.atlas.source_h[kind] * PLAYER_SCALE * world_to_screen
        n = proj.player_n
        camera_y = proj.camera_y1[n] + (proj.camera_y2[n] - proj.camera_y1[n]) * proj.player_percent
        y = self.height / 2 - PLAYER_SCALE * camera_y * self.height / 2
        y += player.bounce * self.resolution
        parts.append((np.array([kind]), np.array([half_screen - w / 2]), np.array([y - h]),
                      np.array([w]), np.array([h]), np.array([np.inf]),
                      np.array([(DRAW_DISTANCE - n) * SEGMENT_SLOTS + PLAYER_SLOT])))
        return [np.concatenate(column) for column in zip(*parts)]

    def _player_pose(self, proj, player):
        steer = player.steer * player.speed
        segment = proj.segment[proj.player_n]
        uphill = self.track.y2[segment] - self.track.y1[segment] > 0
        turn = "LEFT" if steer < 0 else "RIGHT" if steer > 0 else "STRAIGHT"
        return f"PLAYER_UPHILL_{turn}" if uphill else f"PLAYER_{turn}"

    def _sprites(self, instances, out):
        kind, x, y, w, h, clip, priority = instances
        # covered pixels: centres inside [x, x+w) x [y, min(y+h, clip))
        c0 = np.clip(np.ceil(x - 0.5), 0, self.width).astype(np.int64)
        c1 = np.clip(np.ceil(x + w - 0.5), 0, self.width).astype(np.int64)
        r0 = np.clip(np.ceil(y - 0.5), 0, self.height).astype(np.int64)
        r1 = np.clip(np.ceil(np.minimum(y + h, clip) - 0.5), 0, self.height).astype(np.int64)
        keep = np.flatnonzero((c1 > c0) & (r1 > r0))
        if not len(keep):
            return
        keep = keep[np.argsort(priority[keep], kind="stable")]
        kind, x, y, w, h = kind[keep], x[keep], y[keep], w[keep], h[keep]
        nc, nr = (c1 - c0)[keep], (r1 - r0)[keep]
        c0, r0 = c0[keep], r0[keep]
        count = nc * nr
        # mip level: the largest reduction still at least as big as the drawn sprite
        atlas = self.atlas
        level = np.floor(np.log2(np.maximum(atlas.source_w[kind] / w, 1.0))).astype(np.int64)
        level = np.minimum(level, atlas.max_level[kind])
        base = atlas.base[kind, level]
        lw, lh = atlas.width[kind, level], atlas.height[kind, level]
        # one entry per covered pixel, instances in drawing order
        instance = np.repeat(np.arange(len(keep)), count)
        local = np.arange(len(instance)) - np.repeat(np.cumsum(count) - count, count)
        ncol = nc[instance]
        row = local // ncol
        col = local - row * ncol + c0[instance]
        row += r0[instance]
        u = ((col + 0.5 - x[instance]) * (lw / w)[instance]).astype(np.int64)
        v = ((row + 0.5 - y[instance]) * (lh / h)[instance]).astype(np.int64)
        source = base[instance] + np.minimum(v, lh[instance] - 1) * lw[instance] \
            + np.minimum(u, lw[instance] - 1)
        opaque = np.flatnonzero(atlas.opaque[source])
        pixel = row[opaque] * self.width + col[opaque]
        # the last-drawn opaque entry of each pixel wins (= painting back to front)
        winner = np.full(self.height * self.width, -1, dtype=np.int64)
        np.maximum.at(winner, pixel, np.arange(len(opaque)))
        won = winner[winner >= 0]
        out.reshape(-1, 3)[pixel[won]] = atlas.rgb[source[opaque[won]]]

    def _hud(self, player, out):
        image = Image.fromarray(out)
        draw = ImageDraw.Draw(image)
        mph = 5 * int(js_round(player.speed / 500))
        progress = 100 * player.position / self.track.length
        text = (f"{mph:3d} mph   lap {player.lap + 1}   {progress:4.1f}%   "
                f"time {format_lap_time(player.lap_time)}")
        left, top, right, bottom = draw.textbbox((4, 3), text, font=self.font)
        draw.rectangle((0, 0, self.width, bottom + 3), fill=(0, 0, 0))
        draw.text((4, 3), text, font=self.font, fill=(255, 255, 255))
        out[:] = np.asarray(image)

    def render(self, player, traffic=None):
        """The (height, width, 3) uint8 frame. Reuses one buffer: copy it to keep it."""
        proj = project(self.track, player.position, player.x, self.width, self.height)
        drawn, clip, row_owner = visible_segments(proj, self.height)
        out = self.frame
        self._background(player, proj.player_y, out)
        self._road(proj, row_owner, out)
        self._sprites(self._instances(proj, clip, player, traffic), out)
        if self.human:
            self._hud(player, out)
        return out
