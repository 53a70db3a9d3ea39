"""The road: constants of JavaScript Racer, the segment builder, the track layouts and sprites.

A track is a list of segments of length SEGMENT_LENGTH laid end to end along z. Each segment has
a `curve` (the lateral shift the renderer accumulates, never integrated into world x), the world
heights of its near and far edges (y1, y2; continuous, y1[n] == y2[n-1]), a colour band and a list
of roadside sprites (stored CSR-style as flat arrays). All of it follows original_game.md Part A
(A2, A6, A7, A10) of javascript-racer v4-final; the layouts "v2", "v4" and "straight"
reproduce the game's v2, v4 and v1 tracks segment for segment.

Deviations from JavaScript Racer:
- Random draws (sprite placement; cars in sim.physics) come from a numpy Generator, drawn in
  vectorised blocks rather than in the game's Math.random order, so the same seed gives the same
  world. randomInt/randomChoice keep the game's rounding, floor(lo + (hi-lo)U + 0.5), so their
  endpoints keep half the weight of interior values (original_game.md A3) on purpose: TREE1 and
  BOULDER3 are half as common as the other plants, BILLBOARD01/09 and CAR01/TRUCK likewise.
- Every layout gets the START band (segments 6 and 7) and the FINISH band (last 3 segments);
  v1, v2 and v4 all do this in the game.
- Sprites can be placed on any layout with the v4 rules; rules that would put a sprite past the
  last segment of a short track are skipped (the game only ever places them on v4).
- "easy" and random tracks (`random_track`) are new, built from the same section builders.
"""
import copy
from dataclasses import dataclass, field
import functools
import math

import numpy as np

# --- constants (original_game.md A2) ---
FPS = 60
STEP = 1 / FPS
SEGMENT_LENGTH = 200
ROAD_WIDTH = 2000  # half the road width: the road spans -ROAD_WIDTH..+ROAD_WIDTH
RUMBLE_LENGTH = 3
LANES = 3
FIELD_OF_VIEW = 100
CAMERA_HEIGHT = 1000
CAMERA_DEPTH = 1 / math.tan(math.radians(FIELD_OF_VIEW / 2))
PLAYER_Z = CAMERA_HEIGHT * CAMERA_DEPTH
DRAW_DISTANCE = 300
FOG_DENSITY = 5
MAX_SPEED = SEGMENT_LENGTH / STEP  # 12000: at most one segment per physics step
ACCEL = MAX_SPEED / 5
BRAKING = -MAX_SPEED
DECEL = -MAX_SPEED / 5
OFF_ROAD_DECEL = -MAX_SPEED / 2  # the game's second declaration wins (original_game.md A12.1)
OFF_ROAD_LIMIT = MAX_SPEED / 4
CENTRIFUGAL = 0.3
SKY_SPEED = 0.001
HILL_SPEED = 0.002
TREE_SPEED = 0.003
TOTAL_CARS = 200

# --- sprites (original_game.md A10): source size in pixels, in the sheet's order ---
SPRITE_SIZES = {
    "PALM_TREE": (215, 540),
    "BILLBOARD08": (385, 265),
    "TREE1": (360, 360),
    "DEAD_TREE1": (135, 332),
    "BILLBOARD09": (328, 282),
    "BOULDER3": (320, 220),
    "COLUMN": (200, 315),
    "BILLBOARD01": (300, 170),
    "BILLBOARD06": (298, 190),
    "BILLBOARD05": (298, 190),
    "BILLBOARD07": (298, 190),
    "BOULDER2": (298, 140),
    "TREE2": (282, 295),
    "BILLBOARD04": (268, 170),
    "DEAD_TREE2": (150, 260),
    "BOULDER1": (168, 248),
    "BUSH1": (240, 155),
    "CACTUS": (235, 118),
    "BUSH2": (232, 152),
    "BILLBOARD03": (230, 220),
    "BILLBOARD02": (215, 220),
    "STUMP": (195, 140),
    "SEMI": (122, 144),
    "TRUCK": (100, 78),
    "CAR03": (88, 55),
    "CAR02": (80, 59),
    "CAR04": (80, 57),
    "CAR01": (80, 56),
    "PLAYER_UPHILL_LEFT": (80, 45),
    "PLAYER_UPHILL_STRAIGHT": (80, 45),
    "PLAYER_UPHILL_RIGHT": (80, 45),
    "PLAYER_LEFT": (80, 41),
    "PLAYER_STRAIGHT": (80, 41),
    "PLAYER_RIGHT": (80, 41),
}
SPRITE_NAMES = tuple(SPRITE_SIZES)
KIND = {name: i for i, name in enumerate(SPRITE_NAMES)}
SPRITE_SCALE = 0.3 / SPRITE_SIZES["PLAYER_STRAIGHT"][0]
# world width of each kind in playerX units (road half-width = 1)
SPRITE_WIDTHS = np.array([w * SPRITE_SCALE for w, _ in SPRITE_SIZES.values()])
PLAYER_W = SPRITE_SIZES["PLAYER_STRAIGHT"][0] * SPRITE_SCALE  # 0.3

BILLBOARDS = tuple(KIND[f"BILLBOARD0{i}"] for i in range(1, 10))
PLANTS = tuple(KIND[name] for name in (
    "TREE1", "TREE2", "DEAD_TREE1", "DEAD_TREE2", "PALM_TREE", "BUSH1", "BUSH2", "CACTUS",
    "STUMP", "BOULDER1", "BOULDER2", "BOULDER3"))
CARS = tuple(KIND[name] for name in ("CAR01", "CAR02", "CAR03", "CAR04", "SEMI", "TRUCK"))

COLOR_LIGHT, COLOR_DARK, COLOR_START, COLOR_FINISH = 0, 1, 2, 3


# The game's named section sizes (its ROAD.LENGTH, ROAD.HILL, ROAD.CURVE; original_game.md A6).
class SectionLength:
    """Segments in each of a section's enter, hold and leave parts."""
    NONE, SHORT, MEDIUM, LONG = 0, 25, 50, 100


class HillHeight:
    """How far a section rises, in segment lengths."""
    NONE, LOW, MEDIUM, HIGH = 0, 20, 40, 60


class CurveStrength:
    """A section's curve: the lateral shift per segment that the renderer accumulates."""
    NONE, EASY, MEDIUM, HARD = 0, 2, 4, 6


@dataclass
class Track:
    name: str
    curve: np.ndarray         # float64 (N,)
    y1: np.ndarray            # float64 (N,) world height of each segment's near edge
    y2: np.ndarray            # float64 (N,) world height of each segment's far edge
    color: np.ndarray         # int8 (N,) COLOR_*
    sprite_start: np.ndarray  # int64 (N+1,) CSR row pointers into the sprite arrays
    sprite_kind: np.ndarray   # int16 (M,) index into SPRITE_NAMES
    sprite_offset: np.ndarray  # float64 (M,) lateral offset, |offset| > 1 is off road
    sections: list            # (first_segment, num_segments, curve) of every curve section
    curve_list: list = field(init=False, repr=False, compare=False)  # plain floats: numpy
    # scalar indexing would dominate the scalar physics loop
    # N and N * SEGMENT_LENGTH, read every physics update, so stored rather than computed
    n_segments: int = field(init=False, repr=False, compare=False)
    length: int = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        self.curve_list = self.curve.tolist()
        self.n_segments = len(self.curve)
        self.length = self.n_segments * SEGMENT_LENGTH


# --- easing (original_game.md A3) ---
def ease_in(a, b, p):
    return a + (b - a) * p * p


def ease_in_out(a, b, p):
    return a + (b - a) * (0.5 - math.cos(p * math.pi) / 2)


def js_count(count):
    """Iterations of the game's `for (n = 0; n < count; n++)`: 6.25 gives 7."""
    return max(0, math.ceil(count))


class RoadBuilder:
    """Collects segments like the game's addRoad. hills=False drops every height (the v2 family)."""

    def __init__(self, hills=True):
        self.hills = hills
        self.curve = []
        self.y = []  # far-edge height of each segment; the near edge is the previous one's
        self.sections = []

    def last_y(self):
        return self.y[-1] if self.y else 0.0

    def add_road(self, enter, hold, leave, curve, y=0):
        start_y = self.last_y()
        end_y = start_y + int(y if self.hills else 0) * SEGMENT_LENGTH  # toInt truncates
        total = enter + hold + leave
        first = len(self.curve)
        for n in range(js_count(enter)):
            self.curve.append(ease_in(0, curve, n / enter))
            self.y.append(ease_in_out(start_y, end_y, n / total))
        for n in range(js_count(hold)):
            self.curve.append(curve)
            self.y.append(ease_in_out(start_y, end_y, (enter + n) / total))
        for n in range(js_count(leave)):
            self.curve.append(ease_in_out(curve, 0, n / leave))
            self.y.append(ease_in_out(start_y, end_y, (enter + hold + n) / total))
        if curve != 0:
            self.sections.append((first, len(self.curve) - first, float(curve)))

    # The v4 helpers; defaults go through JS `||`, so 0 also falls back to the default.
    def add_straight(self, num=0):
        num = num or SectionLength.MEDIUM
        self.add_road(num, num, num, 0, 0)

    def add_hill(self, num=0, height=0):
        num = num or SectionLength.MEDIUM
        height = height or HillHeight.MEDIUM
        self.add_road(num, num, num, 0, height)

    def add_curve(self, num=0, curve=0, height=0):
        num = num or SectionLength.MEDIUM
        curve = curve or CurveStrength.MEDIUM
        self.add_road(num, num, num, curve, height)

    def add_low_rolling_hills(self, num=0, height=0):
        num = num or SectionLength.SHORT
        height = height or HillHeight.LOW
        easy = CurveStrength.EASY
        for curve, hill in ((0, height / 2), (0, -height), (easy, height), (0, 0),
                            (-easy, height / 2), (0, 0)):
            self.add_road(num, num, num, curve, hill)

    def add_s_curves(self):
        m, easy, medium = SectionLength.MEDIUM, CurveStrength.EASY, CurveStrength.MEDIUM
        low, rise = HillHeight.LOW, HillHeight.MEDIUM
        for curve, hill in ((-easy, 0), (medium, rise), (easy, -low), (-easy, rise),
                            (-medium, -rise)):
            self.add_road(m, m, m, curve, hill)

    def add_bumps(self):
        for hill in (5, -2, -5, 8, 5, -7, 5, -2):
            self.add_road(10, 10, 10, 0, hill)

    def add_downhill_to_end(self, num=0):
        num = num or 200
        self.add_road(num, num, num, -CurveStrength.EASY, -self.last_y() / SEGMENT_LENGTH)

    def build(self, name):
        """The finished Track, without sprites (see with_sprites)."""
        n = len(self.curve)
        y2 = np.array(self.y, dtype=np.float64)
        y1 = np.concatenate(([0.0], y2[:-1]))
        color = np.where((np.arange(n) // RUMBLE_LENGTH) % 2 == 1, COLOR_DARK, COLOR_LIGHT)
        color = color.astype(np.int8)
        start = int(PLAYER_Z // SEGMENT_LENGTH)
        color[start + 2:start + 4] = COLOR_START
        color[n - RUMBLE_LENGTH:] = COLOR_FINISH
        return Track(
            name=name,
            curve=np.array(self.curve, dtype=np.float64),
            y1=y1,
            y2=y2,
            color=color,
            sprite_start=np.zeros(n + 1, dtype=np.int64),
            sprite_kind=np.zeros(0, dtype=np.int16),
            sprite_offset=np.zeros(0, dtype=np.float64),
            sections=list(self.sections),
        )


# --- layouts ---
def _layout_straight(road):
    """v1: 500 flat straight segments."""
    for _ in range(500):
        road.curve.append(0.0)
        road.y.append(0.0)


def _layout_v2(road):
    """v2.curves: curves only (original_game.md A6 table), 4,221 segments."""
    road.add_straight(SectionLength.SHORT / 4)
    road.add_s_curves()
    road.add_straight(SectionLength.LONG)
    road.add_curve(SectionLength.MEDIUM, CurveStrength.MEDIUM)
    road.add_curve(SectionLength.LONG, CurveStrength.MEDIUM)
    road.add_straight()
    road.add_s_curves()
    road.add_curve(SectionLength.LONG, -CurveStrength.MEDIUM)
    road.add_curve(SectionLength.LONG, CurveStrength.MEDIUM)
    road.add_straight()
    road.add_s_curves()
    road.add_curve(SectionLength.LONG, -CurveStrength.EASY)


def _layout_v4(road):
    """v4.final resetRoad (original_game.md A6 table), 6,705 segments."""
    L, H, C = SectionLength, HillHeight, CurveStrength
    road.add_straight(L.SHORT)
    road.add_low_rolling_hills()
    road.add_s_curves()
    road.add_curve(L.MEDIUM, C.MEDIUM, H.LOW)
    road.add_bumps()
    road.add_low_rolling_hills()
    road.add_curve(L.LONG * 2, C.MEDIUM, H.MEDIUM)
    road.add_straight()
    road.add_hill(L.MEDIUM, H.HIGH)
    road.add_s_curves()
    road.add_curve(L.LONG, -C.MEDIUM, H.NONE)
    road.add_hill(L.LONG, H.HIGH)
    road.add_curve(L.LONG, C.MEDIUM, -H.LOW)
    road.add_bumps()
    road.add_hill(L.LONG, -H.MEDIUM)
    road.add_straight()
    road.add_s_curves()
    road.add_downhill_to_end()


def _layout_easy(road):
    """A short learning track: a straight, then gentle EASY bends both ways (375 segments)."""
    S, E = SectionLength.SHORT, CurveStrength.EASY
    road.add_straight(S)
    road.add_curve(S, E)
    road.add_straight(S)
    road.add_curve(S, -E)
    road.add_straight(S)


LAYOUTS = {"v2": (_layout_v2, False), "v4": (_layout_v4, True),
           "straight": (_layout_straight, False), "easy": (_layout_easy, False)}
TRACK_NAMES = tuple(LAYOUTS) + ("random",)


def build_road(name):
    """The RoadBuilder of a named layout, before sprites."""
    if name not in LAYOUTS:
        raise ValueError(f"unknown track {name!r}; expected one of {TRACK_NAMES}")
    layout, hills = LAYOUTS[name]
    road = RoadBuilder(hills=hills)
    layout(road)
    return road


def make_track(name):
    """A named layout ("v2", "v4", "straight", "easy"), without sprites."""
    return build_road(name).build(name)


def with_sprites(track, rng):
    """A copy of `track` with roadside sprites freshly placed by v4's rules from `rng`."""
    segs, kinds, offsets = place_sprites(track.n_segments, rng)
    order = np.argsort(segs, kind="stable")  # keep placement order within a segment
    sprite_start = np.zeros(track.n_segments + 1, dtype=np.int64)
    np.cumsum(np.bincount(segs, minlength=track.n_segments), out=sprite_start[1:])
    placed = copy.copy(track)  # shares the road arrays (and curve_list: no re-conversion)
    placed.sprite_start, placed.sprite_kind, placed.sprite_offset = (sprite_start, kinds[order],
                                                                     offsets[order])
    return placed


def random_track(seed, hills=False, min_segments=3000):
    """A seeded random layout made of the game's sections.

    It starts with a straight (room to reach speed), then mixes curves of +-2 and +-4 of random
    length, S-curves and straights until it has at least `min_segments` segments. With hills=True
    sections also rise or fall and the track ends with the game's downhill-to-end section.
    """
    layout_rng = np.random.default_rng(seed)
    road = RoadBuilder(hills=hills)
    road.add_straight(SectionLength.SHORT)
    lengths = (SectionLength.SHORT, SectionLength.MEDIUM, SectionLength.LONG)
    heights = (-HillHeight.LOW, 0, 0, HillHeight.LOW, HillHeight.MEDIUM)
    while len(road.curve) < min_segments:
        kind = layout_rng.choice(("curve", "curve", "s_curves", "straight"))
        num = int(layout_rng.choice(lengths))
        height = int(layout_rng.choice(heights))
        if kind == "curve":
            curve = int(layout_rng.choice((-CurveStrength.MEDIUM, -CurveStrength.EASY,
                                           CurveStrength.EASY, CurveStrength.MEDIUM)))
            road.add_road(num, num, num, curve, height)
        elif kind == "s_curves":
            road.add_s_curves()
        else:
            road.add_road(num, num, num, 0, height)
    if hills:
        road.add_downhill_to_end()
    else:
        road.add_straight(SectionLength.SHORT)
    return road.build(f"random-{seed}")


# --- sprites (original_game.md A7) ---
def js_random_int(lo, hi, u):
    """The game's randomInt for uniforms u: Math.round(lo + (hi-lo)u), so the two endpoints get
    half the weight of the interior values (original_game.md A3). Works on arrays."""
    return np.floor(lo + (hi - lo) * u + 0.5).astype(np.int64)


def js_random_choice(options, u):
    """The game's randomChoice(options) for uniforms u (endpoint items half as likely)."""
    return np.asarray(options)[js_random_int(0, len(options) - 1, u)]


@functools.cache
def _sprite_rules(n_segments):
    """What v4's resetSprites places before any draw: the sprites' (segment, kind, offset)
    arrays with the drawn entries still to fill, and where each drawn block starts."""
    n = n_segments
    palms = [10]
    while palms[-1] + 4 + palms[-1] // 100 < 200:
        palms.append(palms[-1] + 4 + palms[-1] // 100)
    palms = np.array(palms)
    columns = np.arange(250, 1000, 5)
    plants = np.arange(200, n, 3)
    groups = np.arange(1000, n - 50, 100)
    billboards = [KIND["BILLBOARD" + name] for name in ("07", "06", "08", "09", "01", "02", "03",
                                                        "04", "05")]
    blocks = (  # (segment, kind, offset) in placement order; drawn entries filled per call
        (np.arange(20, 181, 20), billboards, -1.0),
        ([240, 240, n - 25, n - 25], [KIND["BILLBOARD07"], KIND["BILLBOARD06"]] * 2,
         [-1.2, 1.2, -1.2, 1.2]),
        (np.repeat(palms, 2), KIND["PALM_TREE"], 0.0),
        (np.repeat(columns, 3), np.tile([KIND["COLUMN"], KIND["TREE1"], KIND["TREE2"]],
                                        len(columns)), np.tile([1.1, 0.0, 0.0], len(columns))),
        (plants, 0, 0.0),
        (np.repeat(groups, 21), 0, 0.0),
    )
    segment, kind, offset = ([np.broadcast_to(np.asarray(block[i], dtype), np.shape(block[0]))
                              for block in blocks]
                             for i, dtype in ((0, np.int64), (1, np.int16), (2, np.float64)))
    starts = np.cumsum([0] + [len(s) for s in segment]).tolist()
    segment, kind, offset = (np.concatenate(a) for a in (segment, kind, offset))
    for array in (segment, kind, offset):
        array.flags.writeable = False
    return segment, kind, offset, starts[2:], (palms, columns, plants, groups)


def place_sprites(n_segments, rng):
    """v4's resetSprites as (segment, kind, offset) arrays, in the game's placement order.

    The uniforms come from `rng` in vectorised blocks (not in the game's draw order, which only
    matters for Math.random). Placements past the last segment (short tracks only) are dropped.
    The placements that need no draw are built once per track length (_sprite_rules).
    """
    fixed_segment, fixed_kind, fixed_offset, starts, (palms, columns, plants, groups) = \
        _sprite_rules(n_segments)
    segs, kinds, offsets = fixed_segment.copy(), fixed_kind.copy(), fixed_offset.copy()
    palm, column, plant, group, end = starts

    u = rng.random((len(palms), 2))
    offsets[palm:column:2] = 0.5 + 0.5 * u[:, 0]
    offsets[palm + 1:column:2] = 1 + 2 * u[:, 1]

    u = rng.random((len(columns), 4))
    segs[column + 1:plant:3] += js_random_int(0, 5, u[:, 0])
    segs[column + 2:plant:3] += js_random_int(0, 5, u[:, 2])
    offsets[column + 1:plant:3] = -1 - 2 * u[:, 1]
    offsets[column + 2:plant:3] = -1 - 2 * u[:, 3]

    u = rng.random((len(plants), 3))
    kinds[plant:group] = js_random_choice(PLANTS, u[:, 0])
    offsets[plant:group] = js_random_choice((1, -1), u[:, 1]) * (2 + 5 * u[:, 2])

    u = rng.random((len(groups), 21, 3))  # per group: one billboard, then 20 plants
    side = js_random_choice((1, -1), u[:, 0, 0])[:, None]
    kind = js_random_choice(PLANTS, u[:, :, 0])
    kind[:, 0] = js_random_choice(BILLBOARDS, u[:, 0, 1])
    offset = side * (1.5 + u[:, :, 1])
    offset[:, 0] = -side[:, 0]
    segs[group:end] += js_random_int(0, 50, u[:, :, 2]).ravel()
    kinds[group:end] = kind.ravel()
    offsets[group:end] = offset.ravel()

    if segs.max() < n_segments:  # the v4 track: every rule fits
        return segs, kinds, offsets
    keep = segs < n_segments
    return segs[keep], kinds[keep], offsets[keep]
