"""Track layouts, heights, colours and sprite placement against original_game.md A6/A7/A10."""
import numpy as np
import pytest

from sim import track as T


def sections_of_s_curves(first):
    return [(first + 150 * i, 150, c) for i, c in enumerate((-2.0, 4.0, 2.0, -2.0, -4.0))]


def test_segment_counts():
    assert T.make_track("v2").n_segments == 4221
    assert T.make_track("v4").n_segments == 6705
    assert T.make_track("straight").n_segments == 500
    easy = T.make_track("easy")
    assert 300 < easy.n_segments < 1000
    assert T.make_track("v4").length == 6705 * 200


def test_js_loop_count_of_fractional_sections():
    assert T.js_count(6.25) == 7 and T.js_count(6) == 6 and T.js_count(0) == 0
    v2 = T.make_track("v2")
    assert v2.sections[0][0] == 21  # straight(SHORT/4 = 6.25) is 3 x 7 segments


def test_v2_sections_match_the_spec_table():
    expected = (sections_of_s_curves(21) + [(1071, 150, 4.0), (1221, 300, 4.0)]
                + sections_of_s_curves(1671) + [(2421, 300, -4.0), (2721, 300, 4.0)]
                + sections_of_s_curves(3171) + [(3921, 300, -2.0)])
    assert T.make_track("v2").sections == expected


def test_v4_sections_match_the_spec_table():
    rolling = lambda first: [(first + 150, 75, 2.0), (first + 300, 75, -2.0)]
    expected = (rolling(75) + sections_of_s_curves(525) + [(1275, 150, 4.0)] + rolling(1665)
                + [(2115, 600, 4.0)] + sections_of_s_curves(3015) + [(3765, 300, -4.0),
                                                                     (4365, 300, 4.0)]
                + sections_of_s_curves(5355) + [(6105, 600, -2.0)])
    assert T.make_track("v4").sections == expected


def test_curve_profile_of_a_section():
    v2 = T.make_track("v2")
    first, count, curve = v2.sections[1]  # enter 50 (ease in), hold 50, leave 50 (ease in-out)
    seg = v2.curve[first:first + count]
    assert seg[0] == 0 and seg[25] == pytest.approx(curve * 0.25)
    assert np.all(seg[50:100] == curve)
    assert seg[100] == curve and seg[125] == pytest.approx(curve / 2)


@pytest.mark.parametrize("name", ["v2", "v4", "straight", "easy"])
def test_heights_are_continuous(name):
    t = T.make_track(name)
    assert t.y1[0] == 0
    np.testing.assert_array_equal(t.y1[1:], t.y2[:-1])


def test_v4_heights_follow_the_spec():
    v4 = T.make_track("v4")
    for end_segment, height in ((525, 3998), (1275, 7998), (2865, 25392), (4365, 53390),
                                (5355, 42786), (6105, 46786)):
        assert v4.y2[end_segment - 1] == pytest.approx(height, abs=1.0)
    assert v4.y2[-1] == pytest.approx(186, abs=1.0)  # the easing never reaches its target
    assert v4.y2.min() == pytest.approx(-1999, abs=1) and v4.y2.max() == pytest.approx(54785, abs=1)
    assert not T.make_track("v2").y2.any()


def test_colours():
    t = T.make_track("v2")
    assert list(t.color[:12]) == [0, 0, 0, 1, 1, 1, 2, 2, 0, 1, 1, 1]  # START at 6 and 7
    assert list(t.color[-3:]) == [T.COLOR_FINISH] * 3


def test_random_tracks_are_seeded():
    a, b, c = T.random_track(3), T.random_track(3), T.random_track(4)
    np.testing.assert_array_equal(a.curve, b.curve)
    assert a.sections == b.sections
    assert a.curve.shape != c.curve.shape or not np.array_equal(a.curve, c.curve)
    assert a.n_segments >= 3000 and not a.curve[:75].any()  # starts with a straight
    assert {abs(s[2]) for s in a.sections} <= {2.0, 4.0}
    assert not a.y2.any()
    hilly = T.random_track(3, hills=True)
    assert hilly.y2.any() and abs(hilly.y2[-1]) < 400


def test_js_random_int_gives_endpoints_half_weight():
    assert list(T.js_random_int(0, 5, np.array([0.0, 0.09, 0.1, 0.99]))) == [0, 0, 1, 5]
    u = (np.arange(22000) + 0.5) / 22000  # an exact grid of uniforms
    counts = np.bincount(T.js_random_int(0, 11, u))
    assert counts[0] == counts[11] == 1000 and np.all(counts[1:11] == 2000)
    plants = T.js_random_choice(T.PLANTS, u)
    assert np.sum(plants == T.KIND["TREE1"]) == 1000 and np.sum(plants == T.KIND["BUSH1"]) == 2000


def test_sprite_sizes_are_spec_a10():
    assert len(T.SPRITE_SIZES) == 34 and T.SPRITE_NAMES[0] == "PALM_TREE"
    assert T.SPRITE_SIZES["PALM_TREE"] == (215, 540)
    assert T.SPRITE_SIZES["BILLBOARD08"] == (385, 265)
    assert T.SPRITE_SIZES["SEMI"] == (122, 144)
    assert T.SPRITE_SIZES["PLAYER_STRAIGHT"] == (80, 41)
    assert T.SPRITE_SIZES["PLAYER_UPHILL_RIGHT"] == (80, 45)
    assert T.SPRITE_SCALE == 0.00375 and T.PLAYER_W == pytest.approx(0.3)


def sprites_at(t, segment):
    a, b = t.sprite_start[segment], t.sprite_start[segment + 1]
    return [(T.SPRITE_NAMES[k], o) for k, o in zip(t.sprite_kind[a:b], t.sprite_offset[a:b])]


def test_v4_sprite_placement_counts():
    t = T.with_sprites(T.make_track("v4"), np.random.default_rng(0))
    names = np.array(T.SPRITE_NAMES)[t.sprite_kind]
    # 9 billboards + 2 gateway pairs + 43 x 2 palms + 150 x 3 column avenue + 2169 plants
    # + 57 groups of (1 billboard + 20 plants)
    assert len(names) == 9 + 4 + 86 + 450 + 2169 + 57 * 21 == 3915
    expected_billboards = ["07", "06", "08", "09", "01", "02", "03", "04", "05"]
    for segment, number in zip(range(20, 181, 20), expected_billboards):
        assert sprites_at(t, segment)[0] == ("BILLBOARD" + number, -1.0)
    assert sprites_at(t, 240)[:2] == [("BILLBOARD07", -1.2), ("BILLBOARD06", 1.2)]
    assert ("BILLBOARD07", -1.2) in sprites_at(t, 6705 - 25)
    first_200 = t.sprite_start[200]
    palm_segments = np.unique(np.repeat(np.arange(200), np.diff(t.sprite_start[:201]))[
        names[:first_200] == "PALM_TREE"])
    assert len(palm_segments) == 43 and palm_segments[:3].tolist() == [10, 14, 18]
    assert palm_segments[-1] == 197
    assert np.sum(names == "COLUMN") == 150
    assert np.all(t.sprite_offset[names == "COLUMN"] == 1.1)
    assert np.all(np.diff(t.sprite_start) >= 0) and t.sprite_start[-1] == len(names)


def test_sprites_are_seeded():
    road = T.make_track("v4")
    a = T.with_sprites(road, np.random.default_rng(5))
    b = T.with_sprites(road, np.random.default_rng(5))
    c = T.with_sprites(road, np.random.default_rng(6))
    np.testing.assert_array_equal(a.sprite_offset, b.sprite_offset)
    np.testing.assert_array_equal(a.sprite_kind, b.sprite_kind)
    assert not np.array_equal(a.sprite_offset, c.sprite_offset)


def test_unknown_track_names_the_value():
    with pytest.raises(ValueError, match="'v9'"):
        T.make_track("v9")
