"""The renderer (sim/render.py) against original_game.md A8: geometry invariants, hills and
clipping, sizes, determinism, and slow references: the game's projection and road pass one
segment at a time, its sprite pass one sprite and one pixel at a time."""
import math
import pickle

import numpy as np
import pytest

import sim
from sim import render
from sim.physics import PlayerState, Traffic
from sim.render import Renderer, RoadArrays, project, road_rows, to_gray, visible_segments
from sim.track import (CAMERA_DEPTH, CAMERA_HEIGHT, COLOR_DARK, COLOR_LIGHT, DRAW_DISTANCE,
                       KIND, PLAYER_Z, ROAD_WIDTH, RUMBLE_LENGTH, SEGMENT_LENGTH, SPRITE_NAMES,
                       SPRITE_SIZES, Track, make_track, with_sprites)


def hand_track(heights, sprites=(), curve=0.0):
    """A track built from the data contract by hand: `heights` are the world y of the segment
    edges (N+1 values), `sprites` (segment, kind name, offset) triples."""
    heights = np.asarray(heights, dtype=np.float64)
    n = len(heights) - 1
    color = np.where((np.arange(n) // RUMBLE_LENGTH) % 2, COLOR_DARK, COLOR_LIGHT).astype(np.int8)
    sprites = sorted(sprites, key=lambda s: s[0])
    counts = np.bincount([s for s, _, _ in sprites], minlength=n)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return Track("hand", np.full(n, float(curve)), heights[:-1].copy(), heights[1:].copy(),
                 color, start, np.array([KIND[k] for _, k, _ in sprites], dtype=np.int16),
                 np.array([o for _, _, o in sprites], dtype=np.float64), [(0, n, curve)])


def flat(n=1000):
    return np.zeros(n + 1)


def crest(n=1000, top=30, rise=150.0):
    """Up `rise` per segment for `top` segments, then down at the same rate."""
    k = np.arange(n + 1)
    return np.where(k <= top, k * rise, np.maximum(2 * top - k, -20) * rise)


def player(position=0.0, x=0.0, **kw):
    return PlayerState(position=float(position), x=float(x), speed=kw.pop("speed", 6000.0), **kw)


def road_centres(track, position, width, height, x=0.0):
    proj = project(RoadArrays(track), position, x, width, height)
    _, _, owner = visible_segments(proj, height)
    return road_rows(proj, owner), proj, owner


# --- a slow, obvious reference: original_game.md A8 steps 1-5 one segment at a time -----
def reference_road_pass(track, position, player_x, width, height):
    """Pure-Python original_game.md A8 projection and road pass. Returns per n: (x1, y1, w1,
    x2, y2, w2) rounded like JS, the list of drawn n and the clip (maxy) each segment saw."""
    n_seg = track.n_segments
    js_round = lambda v: math.floor(v + 0.5)
    base = int(position // SEGMENT_LENGTH) % n_seg
    base_percent = (position % SEGMENT_LENGTH) / SEGMENT_LENGTH
    player_segment = int((position + PLAYER_Z) // SEGMENT_LENGTH) % n_seg
    player_percent = ((position + PLAYER_Z) % SEGMENT_LENGTH) / SEGMENT_LENGTH
    y1, y2 = track.y1[player_segment], track.y2[player_segment]
    player_y = y1 + (y2 - y1) * player_percent
    maxy, x, dx = height, 0.0, -track.curve[base] * base_percent
    screens, drawn, clips = [], [], []
    for n in range(DRAW_DISTANCE):
        i = (base + n) % n_seg
        looped = i < base
        clips.append(maxy)
        cam_x, cam_y = player_x * ROAD_WIDTH - x, player_y + CAMERA_HEIGHT
        cam_z = position - (track.length if looped else 0)
        edges = []
        for world_y, world_z, cx in ((track.y1[i], i * SEGMENT_LENGTH, cam_x),
                                     (track.y2[i], (i + 1) * SEGMENT_LENGTH, cam_x - dx)):
            camera_x, camera_y, camera_z = 0 - cx, world_y - cam_y, world_z - cam_z
            if camera_z == 0:
                edges.append((None, None, None, camera_z))
                continue
            scale = CAMERA_DEPTH / camera_z
            edges.append((js_round(width / 2 + scale * camera_x * width / 2),
                          js_round(height / 2 - scale * camera_y * height / 2),
                          js_round(scale * ROAD_WIDTH * width / 2), camera_z))
        x += dx
        dx += track.curve[i]
        (sx1, sy1, sw1, cz1), (sx2, sy2, sw2, _) = edges
        screens.append((sx1, sy1, sw1, sx2, sy2, sw2))
        if cz1 <= CAMERA_DEPTH or sy2 >= sy1 or sy2 >= maxy:
            continue
        drawn.append(n)
        maxy = sy1
    return screens, drawn, clips


@pytest.mark.parametrize("track_name,position,player_x,size", [
    ("v2", 0.0, 0.0, (84, 84)),
    ("v2", 1121 * SEGMENT_LENGTH + 57.3, 0.4, (84, 84)),   # inside the +4 curve
    ("v4", 2900 * SEGMENT_LENGTH + 13.0, -0.3, (480, 360)),  # climbing a HIGH hill
    ("v4", 4300 * SEGMENT_LENGTH + 101.5, 0.9, (84, 84)),    # over the top of a long hill
    ("v4", 6600 * SEGMENT_LENGTH + 0.0, 0.0, (160, 120)),    # looped segments past the lap end
])
def test_projection_and_road_pass_match_slow_reference(track_name, position, player_x, size):
    track = make_track(track_name)
    width, height = size
    screens, drawn, clips = reference_road_pass(track, position, player_x, width, height)
    proj = project(RoadArrays(track), position, player_x, width, height)
    for n, (x1, y1, w1, x2, y2, w2) in enumerate(screens):
        assert (proj.x[1, n], proj.y[1, n], proj.w[1, n]) == (x2, y2, w2), n
        if x1 is not None:
            assert (proj.x[0, n], proj.y[0, n], proj.w[0, n]) == (x1, y1, w1), n
    got_drawn, got_maxy, _ = visible_segments(proj, height)
    assert got_drawn == drawn
    np.testing.assert_array_equal(
        render.segment_clip(got_drawn, got_maxy, height, np.arange(DRAW_DISTANCE)), clips)


# --- road geometry ---------------------------------------------------------------------------
@pytest.mark.parametrize("width,height", [(84, 84), (480, 360), (100, 60)])
def test_straight_road_is_centred_and_mirror_symmetric(width, height):
    track = make_track("straight")
    (rows, _, centre, half), _, _ = road_centres(track, 3000.0, width, height)
    assert len(rows) > height // 3
    np.testing.assert_array_equal(centre, width / 2)
    runs = render.road_runs(centre, half, width)
    # away from exact pixel-centre ties the runs read the same from either side
    tie = np.any(np.isclose((half[:, None] * render.EDGES[None, :] + width / 2 - 0.5) % 1, 0),
                 axis=1)
    assert (~tie).sum() > len(rows) // 2
    np.testing.assert_array_equal(runs[~tie], runs[~tie, ::-1])


def test_road_bends_toward_the_curve():
    track = make_track("v2")
    width = height = 84
    right = next(first for first, count, curve in track.sections if curve > 0)
    left = next(first for first, count, curve in track.sections if curve < 0)
    for first, sign in ((right, 1), (left, -1)):
        (rows, _, centre, _), _, _ = road_centres(track, first * SEGMENT_LENGTH + 40 * 200,
                                                  width, height)
        far = centre[rows < rows.min() + 5]  # the rows nearest the horizon
        assert sign * (far.mean() - width / 2) > 5
        # on a curve the shift grows toward the horizon (x accumulates dx, dx the curve)
        near = centre[rows > height - 5]
        assert abs(near.mean() - width / 2) < abs(far.mean() - width / 2)


def test_hills_move_the_horizon_and_a_crest_hides_the_road_behind_it():
    width = height = 120
    rise = np.concatenate([np.zeros(10), np.arange(991) * 150.0])  # climbing from segment 10
    fall = np.concatenate([np.zeros(10), -np.arange(991) * 150.0])  # dropping from segment 10
    horizon = {}
    for name, heights in (("flat", flat()), ("up", rise), ("down", fall)):
        (rows, _, _, _), _, _ = road_centres(hand_track(heights), 0.0, width, height)
        horizon[name] = rows.min()
    assert horizon["up"] < horizon["flat"] - 10 < horizon["down"] - 20
    assert abs(horizon["flat"] - height / 2) <= 2

    (rows, n, _, _), proj, owner = road_centres(hand_track(crest()), 0.0, width, height)
    drawn, _, _ = visible_segments(proj, height)
    assert max(drawn) <= 32  # nothing of the far side's way down is drawn
    assert n.max() <= 32
    # the rows above the crest show the background, not road
    assert (owner[:rows.min()] == -1).all() and rows.min() > horizon["up"]


def test_sprite_beyond_a_crest_is_clipped_at_the_crest():
    width = height = 160
    heights = crest(top=30)
    # a tall column in the hidden dip past the crest, and a low boulder farther in that dip
    with_column = hand_track(heights, [(40, "COLUMN", 0.2)])
    with_boulder = hand_track(heights, [(36, "BOULDER2", 0.2)])
    bare = hand_track(heights)
    state = player(0.0)
    frame = Renderer(bare, width, height).render(state, None).copy()
    column = Renderer(with_column, width, height).render(state, None).copy()
    boulder = Renderer(with_boulder, width, height).render(state, None).copy()
    changed_rows = np.flatnonzero((column != frame).any(axis=(1, 2)))
    assert len(changed_rows) > 0  # the top of the column shows over the crest
    proj = project(RoadArrays(with_column), 0.0, 0.0, width, height)
    drawn, maxy, _ = visible_segments(proj, height)
    clip = render.segment_clip(drawn, maxy, height, np.array([40]))[0]
    assert changed_rows.max() < clip  # its bottom is cut at the segment's clip row
    assert proj.y[0, 40] > clip  # where it stands is hidden behind the crest
    np.testing.assert_array_equal(boulder, frame)  # wholly below the crest: not drawn at all


def test_small_and_large_screens_agree_on_the_road():
    track = make_track("v2")
    for position in (500.0, 1121 * SEGMENT_LENGTH + 57.3, 2500 * SEGMENT_LENGTH):
        (rows_s, _, centre_s, half_s), _, _ = road_centres(track, position, 84, 84, x=0.3)
        (rows_l, _, centre_l, half_l), _, _ = road_centres(track, position, 480, 360, x=0.3)
        large = dict(zip(rows_l.tolist(), zip(centre_l, half_l)))
        compared = 0
        for row, c, h in zip(rows_s, centre_s, half_s):
            # the large row whose centre is at the same relative height, and its neighbours
            match = int((row + 0.5) / 84 * 360)
            if row < rows_s.min() + 3 or not all(m in large for m in (match - 2, match + 2)):
                continue
            c_l, h_l = large[match]
            assert abs(c - c_l * 84 / 480) < 2 and abs(h - h_l * 84 / 480) < 2, (position, row)
            compared += 1
        assert compared > 20


# --- frames ------------------------------------------------------------------------------------
def test_player_car_sits_at_the_bottom_centre_and_turns():
    track = make_track("v2")
    for width, height in ((84, 84), (480, 360)):
        renderer = Renderer(track, width, height)
        straight = renderer.render(player(5000.0, steer=0), None).copy()
        red = (straight[..., 0] > 150) & (straight[..., 1] < 80) & (straight[..., 2] < 80)
        rows, cols = np.nonzero(red)
        assert red.sum() > 0.01 * width * height
        assert rows.min() > height * 0.7
        assert abs((cols.min() + cols.max()) / 2 - width / 2) < width * 0.03
        left = renderer.render(player(5000.0, steer=-1), None).copy()
        right = renderer.render(player(5000.0, steer=1), None).copy()
        assert (left != straight).any() and (right != straight).any() and (left != right).any()
        still = renderer.render(player(5000.0, steer=-1, speed=0.0), None)
        np.testing.assert_array_equal(still, straight)  # steer counts only while moving


def test_same_state_gives_the_same_frame():
    rng = np.random.default_rng(3)
    track = with_sprites(make_track("v4"), rng)
    traffic = Traffic(z=rng.uniform(0, track.length, 200), offset=rng.uniform(-0.8, 0.8, 200),
                      speed=np.full(200, 5000.0),
                      kind=rng.choice([KIND["CAR01"], KIND["SEMI"], KIND["TRUCK"]], 200)
                      .astype(np.int16))
    state = player(1234 * SEGMENT_LENGTH + 77.0, x=0.2, steer=1, bounce=0.7, sky_offset=0.3,
                   hill_offset=0.6, tree_offset=0.9)
    a = Renderer(track, 84, 84).render(state, traffic).copy()
    renderer = Renderer(track, 84, 84)
    renderer.render(player(99.0), None)
    b = renderer.render(state, traffic)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (84, 84, 3) and a.dtype == np.uint8
    human = Renderer(track, 480, 360, human=True).render(state, traffic)
    assert human.shape == (360, 480, 3)
    # traffic and sprites are drawn
    assert (Renderer(track, 84, 84).render(state, None) != a).any()


# --- a slow, obvious reference: original_game.md A8.6 one sprite and one pixel at a time --
def reference_sprite_pass(renderer, track, traffic, state, proj, drawn, drawn_maxy, out):
    """Paint the roadside sprites, cars and player on `out` ((H, W) packed pixels) the way the
    game does: segments from far (n = D-1) to near (n = 1), in each the cars (creation order),
    its roadside sprites (placement order), then the player if it is there; every sprite is
    projected at its place in its segment, clipped at the segment's maxy and sampled pixel by
    pixel from its mip level, its opaque pixels painted over what is there."""
    atlas, screen = renderer.atlas, proj.screen
    height, width = out.shape
    flat = out.reshape(-1)
    half_road = ROAD_WIDTH * width / 2
    _, player_pixel, player_source = renderer._player_pixels(proj, state)  # its cached pixels
    n_segments = track.n_segments
    segment_of_car = (traffic.z // SEGMENT_LENGTH).astype(int)

    def paint(n, kind, left, top, percent):
        """A sprite of `kind` whose box, per unit of scale, is (left, top) and the kind's size,
        at `percent` through segment n."""
        scale, x, y = (screen[k, 0, n] + (screen[k, 1, n] - screen[k, 0, n]) * percent
                       for k in range(3))
        box_w, box_h = renderer.kind_size[:, kind]
        left, top, w, h = left * scale + x, top * scale + y, box_w * scale, box_h * scale
        clip = height  # maxy when the road pass reached segment n
        for d, maxy in zip(drawn, drawn_maxy):
            if d < n:
                clip = maxy
        bottom = min(top + h, clip)
        reduce = max(SPRITE_SIZES[SPRITE_NAMES[kind]][0] / w, 1.0)
        level = kind * atlas.depth + min(int(math.log2(reduce)), atlas.depth - 1)
        level_w, level_h = atlas.size[:, level].tolist()
        for row in range(height):
            if not top <= row + 0.5 < bottom:
                continue
            source_row = min(int((row + 0.5 - top) * (level_h / h)), level_h - 1)
            for column in range(width):
                if not left <= column + 0.5 < left + w:
                    continue
                source_column = min(int((column + 0.5 - left) * (level_w / w)), level_w - 1)
                source = atlas.base[level] + source_row * level_w + source_column
                if atlas.opaque[source]:
                    flat[row * width + column] = atlas.colour[source]

    for n in range(DRAW_DISTANCE - 1, 0, -1):
        segment = (proj.base + n) % n_segments
        for car in np.flatnonzero(segment_of_car == segment):
            kind = int(traffic.kind[car])
            left = -renderer.kind_size[0, kind] / 2 + traffic.offset[car] * half_road
            paint(n, kind, left, -renderer.kind_size[1, kind],
                  traffic.z[car] % SEGMENT_LENGTH / SEGMENT_LENGTH)
        first, last = track.sprite_start[segment], track.sprite_start[segment + 1]
        for kind, offset in zip(track.sprite_kind[first:last], track.sprite_offset[first:last]):
            kind = int(kind)
            left = offset * half_road - renderer.kind_size[0, kind] * (offset < 0)
            paint(n, kind, left, -renderer.kind_size[1, kind], 0.0)
        if n == proj.player_n:
            flat[player_pixel] = atlas.colour[player_source]
    if proj.player_n == 0:
        flat[player_pixel] = atlas.colour[player_source]


@pytest.mark.parametrize("width,height", [(84, 84), (120, 90), (64, 48)])
def test_sprite_pass_matches_slow_reference(width, height):
    """Roadside sprites, cars and the player, drawn by the vectorised pass, are exactly the
    slow reference's, on v4 (hills, palms at the start, the lap end) with traffic."""
    rng = np.random.default_rng(width)
    track = with_sprites(make_track("v4"), rng)
    renderer = Renderer(track, width, height)
    for position in (0.0, 3 * SEGMENT_LENGTH + 41.0, 60 * SEGMENT_LENGTH + 120.5,
                     2310 * SEGMENT_LENGTH + 7.0, 4700 * SEGMENT_LENGTH + 199.0,
                     track.length - 120 * SEGMENT_LENGTH + 3.5):
        base = int(position // SEGMENT_LENGTH)
        # 60 cars near the camera, one of them just in front of it (drawn after the player)
        z = (base + rng.uniform(1, 150, 60)) * SEGMENT_LENGTH % track.length
        z[0] = (base + 1.5) * SEGMENT_LENGTH % track.length
        traffic = Traffic(z=z, offset=rng.uniform(-1.2, 1.2, 60), speed=np.full(60, 5000.0),
                          kind=rng.choice([KIND[k] for k in ("CAR01", "CAR04", "SEMI", "TRUCK")],
                                          60).astype(np.int16))
        state = player(position, x=rng.uniform(-1, 1), steer=int(rng.integers(-1, 2)),
                       bounce=rng.uniform(-1.5, 1.5))
        proj = project(renderer.road, state.position, state.x, width, height)
        drawn, drawn_maxy, owner = visible_segments(proj, height)
        under = np.zeros((height, width), dtype=np.uint32)
        renderer._road(proj, owner, under)  # the road under the sprites, as a frame has it
        fast, slow = under.copy(), under.copy()
        renderer._sprites(proj, drawn, drawn_maxy, renderer._instances(proj, traffic),
                          renderer._player_pixels(proj, state), fast)
        reference_sprite_pass(renderer, track, traffic, state, proj, drawn, drawn_maxy, slow)
        assert (slow != under).sum() > 0.02 * width * height, position  # sprites were drawn
        np.testing.assert_array_equal(fast, slow, err_msg=f"position {position}")


def test_repeated_indices_in_one_assignment_keep_the_last_value():
    """The sprite pass paints back to front with one assignment and relies on this."""
    rng = np.random.default_rng(5)
    for size in (1, 7, 84 * 84, 480 * 360):
        index = rng.integers(0, size, 3 * size)
        value = rng.integers(0, 2**32, 3 * size, dtype=np.uint64).astype(np.uint32)
        painted = np.zeros(size, dtype=np.uint32)
        painted[index] = value
        expected = np.zeros(size, dtype=np.uint32)
        last = {}
        for i, v in zip(index.tolist(), value.tolist()):
            last[i] = v
        expected[list(last)] = list(last.values())
        np.testing.assert_array_equal(painted, expected)


def test_renderer_survives_pickling():
    track = make_track("v2")
    renderer = Renderer(track, 84, 84, human=True)
    first = renderer.render(player(5000.0), None).copy()
    copy = pickle.loads(pickle.dumps(renderer))
    np.testing.assert_array_equal(copy.render(player(5000.0), None), first)
    moved = copy.render(player(90000.0), None)  # its buffers are live, not stale copies
    assert (moved != first).any()


def test_background_layers_rotate_with_their_offsets():
    track = make_track("straight")
    width, height = 96, 80
    renderer = Renderer(track, width, height)
    base = renderer.render(player(1000.0), None).copy()
    turned = renderer.render(player(1000.0, sky_offset=0.25, hill_offset=0.25,
                                    tree_offset=0.25), None)
    sky = slice(0, height // 2 - 2)  # rows above the road
    # the visible half-width window of each 2W-wide strip moved right by a quarter strip
    shift = int(2 * width * 0.25)
    np.testing.assert_array_equal(turned[sky, :width - shift], base[sky, shift:])
    assert (turned[sky] != base[sky]).any()


def test_hud_only_on_the_human_view():
    track = make_track("v2")
    state = player(5000.0, speed=12000.0)
    plain = Renderer(track, 480, 360).render(state, None).copy()
    human = Renderer(track, 480, 360, human=True).render(state, None)
    differs = np.flatnonzero((plain != human).any(axis=(1, 2)))
    assert len(differs) and differs.max() < 30  # a strip at the top
    assert render.format_lap_time(75.36) == "1.15.3" and render.format_lap_time(9.99) == "9.9"


def test_to_gray_known_answers():
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255], [10, 20, 30]]],
                   dtype=np.uint8)
    gray = to_gray(rgb)
    assert gray.shape == (1, 5, 1) and gray.dtype == np.uint8
    # 54.213, 182.376, 18.411, 255, 18.596 -> floor(x + 0.5)
    np.testing.assert_array_equal(gray[0, :, 0], [54, 182, 18, 255, 19])
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        to_gray(np.zeros((2, 2), dtype=np.uint8))


@pytest.mark.parametrize("width,height,bad", [(0, 84, "0"), (84, -3, "-3"), (84.0, 84, "84.0"),
                                              ("84", 84, "'84'"), (84, True, "True")])
def test_bad_sizes_raise(width, height, bad):
    with pytest.raises(ValueError, match=bad):
        Renderer(make_track("straight"), width, height)


def test_track_shorter_than_the_draw_distance_is_refused():
    with pytest.raises(ValueError, match="200 segments"):
        Renderer(hand_track(flat(200)), 84, 84)


def car_pixels(gap):
    """Pixels of the 84x84 frame that one car (width 0.3) on the centre line `gap` segments ahead
    of the player changes on the straight track, and the (columns, rows) they span."""
    env = sim.RacerEnv(track="straight", traffic=1)
    env.reset(seed=0)
    assert env.traffic.width[0] == pytest.approx(0.3)
    env.player.bounce = 0.0
    segment = (env.player.position + PLAYER_Z) // SEGMENT_LENGTH
    frames = []
    for ahead in (gap, env.track.n_segments // 2):  # the car, then the car far out of sight
        env.traffic.z = np.array([(segment + ahead) * SEGMENT_LENGTH])
        env.traffic.offset = np.zeros(1)
        env.traffic.plan = None
        frames.append(Renderer(env.track, 84, 84).render(env.player, env.traffic))
    changed = np.any(frames[0] != frames[1], axis=2)
    return int(changed.sum()), int(changed.any(axis=0).sum()), int(changed.any(axis=1).sum())


def test_how_big_a_car_ahead_is_in_the_agents_frame():
    """Braking from top speed to the slowest car (0.25) takes 30 * 0.75^2 = 17 segments, plus 9
    of closing in a 0.2 s decision: a car 26 segments ahead is what an agent must see to brake
    in time, and it is 10 pixels of 84 x 84."""
    assert car_pixels(5) == (110, 12, 11)
    assert car_pixels(26) == (10, 4, 3)
    assert car_pixels(40) == (3, 2, 2)
