"""Procedural bitmaps for the racer: roadside sprites, cars and the three background layers.

Nothing is loaded from image files: every bitmap is drawn here with PIL's ImageDraw at twice its
size and box-filtered down (cheap anti-aliasing of colour edges), then its alpha is made binary
(0 or 255) so the renderer can composite sprites with "nearest opaque pixel wins". Shapes are
bold and high-contrast so they stay recognisable when the agent sees them a few pixels wide.

sprite(name) -> (h, w, 4) uint8 RGBA at the source size of original_game.md A10
(sim.track.SPRITE_SIZES).
background(layer) -> (480, 1280, 4) uint8 RGBA strip, seamless left to right (x = 0 follows
    x = 1279); layer is "sky" (opaque), "hills" or "trees" (transparent above their outline).
Both are built once and cached.
"""
import functools
import math

import numpy as np
from PIL import Image, ImageDraw

from sim.track import SPRITE_SIZES

SUPERSAMPLE = 2
BACKGROUND_SIZE = (1280, 480)  # (w, h) of each layer, as in the game's background sheet
BACKGROUND_LAYERS = ("sky", "hills", "trees")

# Each billboard: (panel colour, design colour, accent colour, design)
BILLBOARD_STYLES = {
    "BILLBOARD01": ((250, 210, 40), (200, 30, 30), (255, 255, 255), "circle"),
    "BILLBOARD02": ((40, 90, 200), (255, 255, 255), (250, 210, 40), "stripes"),
    "BILLBOARD03": ((220, 40, 40), (255, 255, 255), (30, 30, 30), "triangle"),
    "BILLBOARD04": ((255, 255, 255), (20, 140, 60), (220, 40, 40), "bars"),
    "BILLBOARD05": ((30, 30, 40), (250, 140, 20), (255, 255, 255), "circle"),
    "BILLBOARD06": ((250, 140, 20), (30, 30, 120), (255, 255, 255), "stripes"),
    "BILLBOARD07": ((140, 40, 170), (250, 210, 40), (255, 255, 255), "triangle"),
    "BILLBOARD08": ((20, 160, 170), (255, 255, 255), (220, 40, 40), "bars"),
    "BILLBOARD09": ((255, 255, 255), (40, 90, 200), (250, 140, 20), "circle"),
}
CAR_COLOURS = {
    "CAR01": (40, 90, 210), "CAR02": (240, 200, 30), "CAR03": (30, 160, 70),
    "CAR04": (235, 235, 235),
}
PLAYER_RED = (215, 20, 25)


def _canvas(w, h):
    """An RGBA image SUPERSAMPLE times the final size and a drawer in final-size units."""
    image = Image.new("RGBA", (w * SUPERSAMPLE, h * SUPERSAMPLE), (0, 0, 0, 0))
    return image, _Pen(ImageDraw.Draw(image))


class _Pen:
    """ImageDraw wrapper taking coordinates in final (not supersampled) pixels."""

    def __init__(self, draw):
        self.draw = draw

    def _xy(self, points):
        return [(x * SUPERSAMPLE, y * SUPERSAMPLE) for x, y in points]

    def rect(self, x0, y0, x1, y1, fill):
        self.draw.rectangle(self._xy([(x0, y0), (x1, y1)]), fill=fill)

    def ellipse(self, x0, y0, x1, y1, fill):
        self.draw.ellipse(self._xy([(x0, y0), (x1, y1)]), fill=fill)

    def poly(self, points, fill):
        self.draw.polygon(self._xy(points), fill=fill)

    def line(self, points, fill, width):
        self.draw.line(self._xy(points), fill=fill, width=max(1, round(width * SUPERSAMPLE)),
                       joint="curve")


def box_reduce(bitmap, factor):
    """(h, w, 4) uint8 RGBA -> ceil(h/factor) x ceil(w/factor): each output pixel is the
    alpha-weighted mean colour of its factor x factor block and opaque when at least half of
    the block is covered (alpha stays binary; missing edge pixels count as transparent)."""
    image = bitmap.astype(np.float64)
    h, w = image.shape[:2]
    image = np.pad(image, ((0, -h % factor), (0, -w % factor), (0, 0)))
    blocks = image.reshape(image.shape[0] // factor, factor, image.shape[1] // factor, factor, 4)
    alpha = blocks[..., 3:] / 255
    coverage = alpha.mean(axis=(1, 3))
    rgb = (blocks[..., :3] * alpha).mean(axis=(1, 3)) / np.maximum(coverage, 1e-9)
    out = np.zeros(coverage.shape[:2] + (4,), dtype=np.uint8)
    opaque = coverage[..., 0] >= 0.5
    out[opaque, :3] = np.clip(np.floor(rgb[opaque] + 0.5), 0, 255)
    out[opaque, 3] = 255
    return out


def _finish(image):
    """The supersampled drawing reduced to its final size."""
    return box_reduce(np.asarray(image), SUPERSAMPLE)


def _shade(colour, factor):
    return tuple(int(min(255, max(0, c * factor))) for c in colour)


# --- vegetation and rocks ---
def _round_tree(w, h, leaf, trunk_height):
    image, pen = _canvas(w, h)
    pen.rect(w * 0.44, h * (1 - trunk_height), w * 0.56, h, (95, 60, 30))
    pen.rect(w * 0.44, h * (1 - trunk_height), w * 0.48, h, (70, 42, 20))
    crown_bottom = h * (1 - trunk_height) + h * 0.08
    blobs = [(0.5, 0.28, 0.30), (0.27, 0.45, 0.25), (0.73, 0.45, 0.25), (0.5, 0.55, 0.28),
             (0.33, 0.25, 0.2), (0.67, 0.25, 0.2)]
    for shade, dy in ((0.6, 0.03), (1.0, 0.0)):
        for cx, cy, r in blobs:
            y = cy * crown_bottom + dy * h
            pen.ellipse(w * (cx - r), y - r * h, w * (cx + r), min(crown_bottom, y + r * h),
                        _shade(leaf, shade))
    for cx, cy, r in blobs[:3]:  # highlights on the upper left of the crown
        y = cy * crown_bottom
        pen.ellipse(w * (cx - r * 0.6), y - r * h * 0.8, w * (cx - r * 0.05),
                    y - r * h * 0.2, _shade(leaf, 1.35))
    return _finish(image)


def _palm(w, h):
    image, pen = _canvas(w, h)
    top = (w * 0.5, h * 0.2)
    trunk = [(w * (0.5 + 0.1 * math.sin(t * 3.0)), h * (0.2 + 0.8 * t))
             for t in np.linspace(0, 1, 12)]
    pen.line(trunk, (120, 80, 40), w * 0.11)
    for x, y in trunk[1:-1]:  # the trunk's rings
        pen.line([(x - w * 0.05, y), (x + w * 0.05, y - h * 0.01)], (80, 50, 25), w * 0.02)
    for angle in (-170, -140, -105, -75, -40, -10, 200, 160):
        a = math.radians(angle)
        length = w * 0.46
        tip = (top[0] + math.cos(a) * length, top[1] + math.sin(a) * length * 0.45 + h * 0.07)
        mid = (top[0] + math.cos(a) * length * 0.5, top[1] + math.sin(a) * length * 0.35 - h * 0.01)
        pen.line([top, mid, tip], (25, 120, 35), w * 0.09)
        pen.line([top, mid, tip], (60, 170, 60), w * 0.035)
    pen.ellipse(top[0] - w * 0.07, top[1] - w * 0.05, top[0] + w * 0.07, top[1] + w * 0.08,
                (90, 60, 30))
    return _finish(image)


def _dead_tree(w, h, seed):
    image, pen = _canvas(w, h)
    rng = np.random.default_rng(seed)
    bark = (110, 95, 80)

    def branch(x, y, angle, length, width, depth):
        x2, y2 = x + math.cos(angle) * length, y - math.sin(angle) * length
        pen.line([(x, y), (x2, y2)], bark, width)
        if depth:
            for turn in (-0.5, 0.45):
                branch(x2, y2, angle + turn + rng.uniform(-0.15, 0.15), length * 0.7,
                       width * 0.65, depth - 1)

    branch(w * 0.5, h, math.pi / 2, h * 0.38, w * 0.16, 4)
    return _finish(image)


def _bush(w, h, leaf):
    image, pen = _canvas(w, h)
    for shade, lift in ((0.65, 0.0), (1.0, 0.06)):
        for cx, cy, r in ((0.25, 0.6, 0.25), (0.5, 0.45, 0.32), (0.75, 0.6, 0.25),
                          (0.5, 0.7, 0.3)):
            pen.ellipse(w * (cx - r), h * (cy - r * 1.2 - lift), w * (cx + r),
                        min(h, h * (cy + r * 1.2 - lift)), _shade(leaf, shade))
    for cx, cy in ((0.4, 0.35), (0.62, 0.3), (0.3, 0.55)):
        pen.ellipse(w * (cx - 0.07), h * (cy - 0.08), w * (cx + 0.07), h * (cy + 0.08),
                    _shade(leaf, 1.4))
    return _finish(image)


def _cactus(w, h):
    image, pen = _canvas(w, h)
    green, dark = (50, 150, 60), (25, 95, 35)
    for cx, height, arm in ((0.3, 0.95, 1), (0.7, 0.75, -1)):
        width = w * 0.1
        x = w * cx
        pen.rect(x - width / 2, h * (1 - height), x + width / 2, h, green)
        pen.ellipse(x - width / 2, h * (1 - height) - width / 2, x + width / 2,
                    h * (1 - height) + width / 2, green)
        ax = x + arm * w * 0.12
        pen.rect(min(x, ax), h * 0.55, max(x, ax), h * 0.55 + width * 0.7, green)
        pen.rect(ax - width * 0.35, h * (1 - height * 0.75), ax + width * 0.35, h * 0.6, green)
        pen.rect(x - width * 0.1, h * (1 - height), x + width * 0.1, h, dark)
    return _finish(image)


def _stump(w, h):
    image, pen = _canvas(w, h)
    pen.rect(w * 0.15, h * 0.3, w * 0.85, h, (110, 70, 35))
    pen.poly([(0, h), (w * 0.15, h * 0.7), (w * 0.85, h * 0.7), (w, h)], (95, 60, 30))
    pen.ellipse(w * 0.15, h * 0.12, w * 0.85, h * 0.48, (200, 160, 100))
    pen.ellipse(w * 0.3, h * 0.2, w * 0.7, h * 0.4, (170, 125, 70))
    pen.ellipse(w * 0.43, h * 0.26, w * 0.57, h * 0.34, (140, 95, 50))
    return _finish(image)


def _boulder(w, h, seed):
    image, pen = _canvas(w, h)
    rng = np.random.default_rng(seed)
    angles = np.linspace(math.pi, 2 * math.pi, 9)
    radius = 0.85 + 0.15 * rng.random(9)
    outline = [(w / 2 + math.cos(a) * r * w / 2, h + math.sin(a) * r * h) for a, r in
               zip(angles, radius)]
    pen.poly(outline, (120, 115, 110))
    lit = [(w / 2 + (x - w / 2) * 0.75 - w * 0.08, h - (h - y) * 0.8) for x, y in outline[3:8]]
    pen.poly(lit + [(w * 0.45, h * 0.85)], (165, 160, 150))
    pen.poly([(w * 0.55, h), (w * 0.95, h), (w * 0.8, h * 0.4)], (90, 85, 80))
    return _finish(image)


def _column(w, h):
    image, pen = _canvas(w, h)
    stone, shadow = (235, 230, 215), (175, 170, 155)
    pen.rect(w * 0.05, h * 0.9, w * 0.95, h, stone)
    pen.rect(w * 0.2, h * 0.12, w * 0.8, h * 0.9, stone)
    for k in range(5):  # flutes
        x = w * (0.26 + 0.12 * k)
        pen.rect(x, h * 0.16, x + w * 0.035, h * 0.86, shadow)
    pen.rect(w * 0.05, 0, w * 0.95, h * 0.07, stone)
    pen.rect(w * 0.12, h * 0.07, w * 0.88, h * 0.12, shadow)
    pen.rect(w * 0.05, h * 0.9, w * 0.95, h * 0.92, shadow)
    return _finish(image)


def _billboard(w, h, style):
    panel, design, accent, kind = style
    image, pen = _canvas(w, h)
    post = (90, 70, 50)
    pen.rect(w * 0.2, h * 0.6, w * 0.27, h, post)
    pen.rect(w * 0.73, h * 0.6, w * 0.8, h, post)
    pen.rect(0, 0, w, h * 0.72, (60, 60, 60))  # frame
    x0, y0, x1, y1 = w * 0.05, h * 0.06, w * 0.95, h * 0.66
    pen.rect(x0, y0, x1, y1, panel)
    pw, ph = x1 - x0, y1 - y0
    if kind == "circle":
        r = ph * 0.38
        pen.ellipse(x0 + pw * 0.3 - r, y0 + ph / 2 - r, x0 + pw * 0.3 + r, y0 + ph / 2 + r, design)
        for k in range(3):
            y = y0 + ph * (0.25 + 0.2 * k)
            pen.rect(x0 + pw * 0.55, y, x0 + pw * 0.9, y + ph * 0.1, accent if k else design)
    elif kind == "stripes":
        for k in range(4):
            x = x0 + pw * (0.1 + 0.22 * k)
            pen.poly([(x, y1), (x + pw * 0.1, y1), (x + pw * 0.25, y0), (x + pw * 0.15, y0)],
                     design)
        pen.rect(x0 + pw * 0.3, y0 + ph * 0.38, x0 + pw * 0.7, y0 + ph * 0.62, accent)
    elif kind == "triangle":
        pen.poly([(x0 + pw * 0.1, y1 - ph * 0.1), (x0 + pw * 0.35, y0 + ph * 0.1),
                  (x0 + pw * 0.6, y1 - ph * 0.1)], design)
        pen.rect(x0 + pw * 0.65, y0 + ph * 0.3, x0 + pw * 0.9, y0 + ph * 0.7, accent)
    else:  # bars
        for k, height in enumerate((0.4, 0.65, 0.5, 0.85)):
            x = x0 + pw * (0.1 + 0.2 * k)
            pen.rect(x, y1 - ph * 0.08 - ph * height * 0.8, x + pw * 0.13, y1 - ph * 0.08,
                     accent if k == 3 else design)
    return _finish(image)


# --- vehicles, all seen from behind ---
def _car(w, h, body, turn=0.0, uphill=False):
    """A car from behind. turn -1/+1 (left/right) swings the tail to show the opposite flank;
    uphill tilts the car toward the camera: more roof and rear window, no under-body."""
    image, pen = _canvas(w, h)
    dark, light = _shade(body, 0.6), _shade(body, 1.25)
    roof_top, deck, bottom = (0.0, 0.5, 0.86) if uphill else (0.12, 0.45, 0.84)
    # the rear face shrinks toward the turn and the flank shows on the other side
    x0, x1 = (0.02, 0.98) if not turn else ((0.0, 0.74) if turn < 0 else (0.26, 1.0))
    face = lambda t: w * (x0 + (x1 - x0) * t)
    if turn:
        outer, inner = (w, face(1)) if turn < 0 else (0, face(0))
        pen.poly([(inner, h * (deck - 0.05)), (outer, h * (deck + 0.08)), (outer, h * bottom),
                  (inner, h * bottom)], dark)
        pen.poly([(inner, h * (roof_top + 0.04)), (inner + (outer - inner) * 0.6, h * deck),
                  (inner, h * deck)], (30, 40, 60))  # side window
        wheel = (outer + inner) / 2
        pen.ellipse(wheel - w * 0.07, h * 0.6, wheel + w * 0.07, h, (20, 20, 20))
    pen.rect(face(0.03), h * 0.62, face(0.2), h, (25, 25, 25))  # tyres
    pen.rect(face(0.8), h * 0.62, face(0.97), h, (25, 25, 25))
    pen.poly([(face(0.2), h * roof_top), (face(0.8), h * roof_top), (face(0.92), h * deck),
              (face(0.08), h * deck)], body)
    pen.poly([(face(0.25), h * (roof_top + 0.06)), (face(0.75), h * (roof_top + 0.06)),
              (face(0.85), h * (deck - 0.04)), (face(0.15), h * (deck - 0.04))], (40, 55, 80))
    pen.rect(face(0.3), h * (roof_top + 0.09), face(0.45), h * (roof_top + 0.12), (120, 150, 190))
    pen.rect(face(0), h * deck, face(1), h * bottom, body)
    pen.rect(face(0), h * deck, face(1), h * (deck + 0.05), light)
    light_y0, light_y1 = h * (deck + 0.1), h * (deck + 0.24)
    for a, b in ((0.04, 0.27), (0.73, 0.96)):  # tail lights with a bright core
        pen.rect(face(a), light_y0, face(b), light_y1, (255, 40, 30))
        pen.rect(face(a + 0.03), light_y0 + h * 0.03, face(b - 0.1), light_y1 - h * 0.03,
                 (255, 200, 120))
    pen.rect(face(0.4), h * (deck + 0.12), face(0.6), h * (deck + 0.22), (240, 240, 240))  # plate
    pen.rect(face(0), h * (bottom - 0.06), face(1), h * bottom, dark)
    if not uphill:  # the under-body between the tyres shows on the flat
        pen.rect(face(0.2), h * bottom, face(0.8), h * 0.92, (35, 35, 35))
    pen.rect(face(0.3), h * bottom, face(0.36), h * 0.95, (90, 90, 90))  # exhaust
    return _finish(image)


def _truck(w, h, cab, cargo, box_top):
    image, pen = _canvas(w, h)
    pen.rect(w * 0.04, h * 0.8, w * 0.21, h, (25, 25, 25))  # tyres
    pen.rect(w * 0.79, h * 0.8, w * 0.96, h, (25, 25, 25))
    pen.rect(w * 0.02, h * box_top, w * 0.98, h * 0.88, cargo)
    pen.rect(w * 0.02, h * box_top, w * 0.98, h * (box_top + 0.04), _shade(cargo, 0.7))
    pen.rect(w * 0.49, h * (box_top + 0.06), w * 0.51, h * 0.84, _shade(cargo, 0.6))  # doors
    for x in (0.25, 0.75):  # door handles
        pen.rect(w * (x - 0.02), h * 0.55, w * (x + 0.02), h * 0.7, _shade(cargo, 0.5))
    pen.rect(0, h * 0.84, w, h * 0.9, (50, 50, 50))  # bumper
    pen.rect(w * 0.05, h * 0.78, w * 0.17, h * 0.84, (255, 40, 30))
    pen.rect(w * 0.83, h * 0.78, w * 0.95, h * 0.84, (255, 40, 30))
    if box_top > 0.1:  # the cab's roof peeks over a low box
        pen.rect(w * 0.2, 0, w * 0.8, h * box_top, cab)
        pen.rect(w * 0.28, h * 0.03, w * 0.72, h * box_top, (40, 55, 80))
    return _finish(image)


def _sprite_image(name, w, h):
    if name == "TREE1":
        return _round_tree(w, h, (30, 140, 40), 0.25)
    if name == "TREE2":
        return _round_tree(w, h, (70, 150, 30), 0.3)
    if name == "PALM_TREE":
        return _palm(w, h)
    if name.startswith("DEAD_TREE"):
        return _dead_tree(w, h, seed=int(name[-1]))
    if name == "BUSH1":
        return _bush(w, h, (35, 130, 45))
    if name == "BUSH2":
        return _bush(w, h, (90, 140, 40))
    if name == "CACTUS":
        return _cactus(w, h)
    if name == "STUMP":
        return _stump(w, h)
    if name.startswith("BOULDER"):
        return _boulder(w, h, seed=int(name[-1]))
    if name == "COLUMN":
        return _column(w, h)
    if name in BILLBOARD_STYLES:
        return _billboard(w, h, BILLBOARD_STYLES[name])
    if name in CAR_COLOURS:
        return _car(w, h, CAR_COLOURS[name])
    if name == "SEMI":
        return _truck(w, h, (200, 40, 40), (225, 225, 220), 0.05)
    if name == "TRUCK":
        return _truck(w, h, (40, 80, 200), (230, 150, 40), 0.3)
    if name.startswith("PLAYER_"):
        turn = {"LEFT": -1.0, "RIGHT": 1.0, "STRAIGHT": 0.0}[name.rsplit("_", 1)[1]]
        return _car(w, h, PLAYER_RED, turn=turn, uphill="UPHILL" in name)
    raise ValueError(f"no drawing for sprite {name!r}")


@functools.cache
def sprite(name):
    """The (h, w, 4) uint8 RGBA bitmap of sprite `name` at its source size
    (original_game.md A10)."""
    if name not in SPRITE_SIZES:
        raise ValueError(f"unknown sprite {name!r}; expected one of {tuple(SPRITE_SIZES)}")
    w, h = SPRITE_SIZES[name]
    bitmap = _sprite_image(name, w, h)
    bitmap.flags.writeable = False
    return bitmap


# --- background layers ---
def _periodic_noise(x, width, harmonics, seed):
    """A smooth function of x that repeats every `width` (integer harmonics only)."""
    rng = np.random.default_rng(seed)
    total = np.zeros_like(x, dtype=np.float64)
    for k, amplitude in harmonics:
        total += amplitude * np.sin(2 * np.pi * k * x / width + rng.uniform(0, 2 * np.pi))
    return total


def _sky(w, h):
    rows = np.linspace(0, 1, h)[:, None, None]
    top, horizon = np.array([40, 120, 215.0]), np.array([170, 225, 245.0])
    rgb = np.broadcast_to(top + (horizon - top) * rows ** 1.4, (h, w, 3)).copy()
    image = Image.fromarray(np.floor(rgb + 0.5).astype(np.uint8)).convert("RGBA")
    draw = ImageDraw.Draw(image)
    rng = np.random.default_rng(7)
    for _ in range(9):
        cx, cy = rng.uniform(0, w), rng.uniform(h * 0.08, h * 0.4)
        size = rng.uniform(40, 90)
        for dx, dy, r in ((0, 0, 1.0), (-0.9, 0.25, 0.7), (0.9, 0.25, 0.75), (0.4, -0.3, 0.7)):
            for shift in (-w, 0, w):  # draw across the seam so the strip tiles
                x, y, rr = cx + dx * size + shift, cy + dy * size * 0.5, r * size
                draw.ellipse([x - rr, y - rr * 0.5, x + rr, y + rr * 0.5], fill=(255, 255, 255))
    return np.asarray(image).copy()


def _hills(w, h):
    x = np.arange(w)
    far = h * 0.42 + _periodic_noise(x, w, ((2, 30), (5, 14), (11, 5)), seed=1)
    near = h * 0.5 + _periodic_noise(x, w, ((3, 22), (7, 10), (13, 4)), seed=2)
    rows = np.arange(h)[:, None]
    out = np.zeros((h, w, 4), dtype=np.uint8)
    shade = np.clip((rows - far) / (h * 0.25), 0, 1)[..., None]
    far_colour = np.array([110, 160, 150]) * (1 - 0.3 * shade)
    out[..., :3] = far_colour
    near_mask = rows >= near
    near_shade = np.clip((rows - near) / (h * 0.2), 0, 1)
    out[near_mask, :3] = (np.array([60, 150, 60]) * (1 - 0.35 * near_shade[..., None]))[near_mask]
    out[..., 3] = np.where(rows >= far, 255, 0)
    out[out[..., 3] == 0, :3] = 0
    return out


def _trees(w, h):
    image = Image.new("RGBA", (w, h), (0, 0, 0, 0))
    draw = ImageDraw.Draw(image)
    base = h * 0.5
    draw.rectangle([0, base, w, h], fill=(0, 81, 8))
    rng = np.random.default_rng(3)
    for x in np.arange(0, w, 22):
        r = rng.uniform(14, 26)
        cx, cy = x + rng.uniform(-6, 6), base - rng.uniform(0, 18)
        for shift in (-w, 0, w):
            draw.ellipse([cx + shift - r, cy - r * 1.3, cx + shift + r, cy + r * 1.3 + 30],
                         fill=(10, 100, 20))
            draw.ellipse([cx + shift - r * 0.5, cy - r * 1.1, cx + shift + r * 0.2, cy],
                         fill=(40, 130, 40))
    out = np.asarray(image).copy()
    out[..., 3] = np.where(out[..., 3] >= 128, 255, 0)
    out[out[..., 3] == 0, :3] = 0
    return out


@functools.cache
def background(layer):
    """The (480, 1280, 4) uint8 RGBA strip of background `layer` ("sky", "hills", "trees")."""
    painters = {"sky": _sky, "hills": _hills, "trees": _trees}
    if layer not in painters:
        raise ValueError(f"unknown background layer {layer!r}; expected one of {BACKGROUND_LAYERS}")
    strip = painters[layer](*BACKGROUND_SIZE)
    strip.flags.writeable = False
    return strip
