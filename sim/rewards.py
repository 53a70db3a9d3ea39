"""Per-sub-frame reward functions of the paper and of the cs231n-project code (original_game.md B9).

Each reward is a pure function f(telemetry) -> float for ONE rendered sub-frame; the env averages
them over the sub-frames of an agent step (reward_reduce="mean", as the paper's server did) or
sums them. `telemetry` is a dict with at least:
    speed, max_speed  world units/s (S = speed / max_speed, the paper's eq. 7)
    collision         "" (none), "car" or "sprite"
    off_road          |x| > x_bound (the env's terminal edge, 0.8 by default)
    in_lane           in_lane(x), see below
    progress          position along the lap in [0, 1) (only "position" uses it)
The checks go in the code's order: collision, then off road, then stopped.
"""


def speed_fraction(speed, max_speed):
    """S = current speed / maximum attainable speed (paper eq. 7)."""
    return speed / max_speed


def in_lane(x):
    """The Python code's INLANE: |x| <= 0.2 or 0.5 <= |x| <= 0.8.

    With 3 lanes the lane centres are at x = 0 and +-2/3 (markers at +-1/3), so these are
    bands around the centre lane (+-0.2) and around the outer lanes' centres (0.5..0.8, whose
    outer limit is also the terminal edge 0.8). The browser's vestigial JS reward used narrower
    bands (|x| <= 0.1 or 0.6..0.8); the reward actually trained on used these.
    """
    ax = abs(x)
    return ax <= 0.2 or 0.5 <= ax <= 0.8


def lane(x, off_road):
    """The lane the car is in: 0 (left), 1 (centre), 2 (right), or -1 when off road (an int in
    every case, so vector envs can stack it)."""
    if off_road:
        return -1
    if x < -1 / 3:
        return 0
    if x > 1 / 3:
        return 2
    return 1


def speed_reward(crash, stopped, cap, slope):
    """A reward of the R1 family: `crash` on a collision or off road, `stopped` at speed 0, else
    min(cap, 0.2 + slope * S)."""
    def reward(t):
        if t["collision"] or t["off_road"]:
            return crash
        if t["speed"] == 0:
            return stopped
        return min(cap, 0.2 + slope * speed_fraction(t["speed"], t["max_speed"]))
    return reward


r1 = speed_reward(crash=-5.0, stopped=-10.0, cap=10.0, slope=5.0)
r1.__doc__ = """R1 (paper eq. 8): -5 on a collision or off road, -10 when stopped, else
min(10, 0.2 + 5S) (the min never binds: at most 5.2)."""

# The code's "rishi-1" (aws-5/aws-6): pays for moving at all, as its cap is reached at S = 0.08.
saturating_speed = speed_reward(crash=-0.5, stopped=-0.1, cap=1.0, slope=10.0)
saturating_speed.__doc__ = """-0.5 on a collision or off road, -0.1 when stopped, else
min(1, 0.2 + 10S), which saturates at 1 once S >= 0.08."""


def r2(t):
    """R2 (paper eq. 9, the code's HEAD default): -1 on a collision, -0.8 off road, -1 when
    stopped, else S in lane and 0.8 S out of lane."""
    if t["collision"]:
        return -1.0
    if t["off_road"]:
        return -0.8
    if t["speed"] == 0:
        return -1.0
    s = speed_fraction(t["speed"], t["max_speed"])
    return s if t["in_lane"] else 0.8 * s


def position(t):
    """The pos-reward branch's "position": -1 on a collision, -0.8 off road (no stopped case),
    else min(1, progress x (3 in lane, 1 out of lane)), progress = fraction of the lap."""
    if t["collision"]:
        return -1.0
    if t["off_road"]:
        return -0.8
    return min(1.0, t["progress"] * (3.0 if t["in_lane"] else 1.0))


# The cs231n-project code named its rewards after their authors; scripts may still use those
# names, so they stay as aliases of the descriptive ones.
REWARD_ALIASES = {"rishi": "R1", "raphie": "R2", "rishi-1": "saturating-speed"}
REWARDS = {"R1": r1, "R2": r2, "saturating-speed": saturating_speed, "position": position}
REWARDS.update({alias: REWARDS[name] for alias, name in REWARD_ALIASES.items()})
