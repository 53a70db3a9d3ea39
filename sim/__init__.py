"""sim: JavaScript Racer in numpy, as Gymnasium environments for deep Q-learning.

Importing the package registers two environments:
    "Racer-v0"        the paper's final setting: the v2 track (curves only, 4,221 segments),
                      no cars, no roadside sprites.
    "RacerTraffic-v0" the v4 track (curves, hills and bumps, 6,705 segments) with its roadside
                      sprites and 200 cars.
Both take RacerEnv's keyword arguments (see sim.env.RacerEnv), e.g.
    gymnasium.make("Racer-v0", obs_mode="gray", max_laps=1)
and carry a time limit of MAX_EPISODE_STEPS (5,000 agent steps, 1,000 s of game time, the
trainer's --max-episode-steps): gymnasium.make wraps them in TimeLimit, so a driver that never
crashes still ends its episodes in Stable-Baselines3's evaluate_policy, rl-zoo or CleanRL loops.
gymnasium.make(id, max_episode_steps=N) sets another limit; dqn_racer.make_env leaves it off and
truncates through RacerEnv's own max_steps (0: never, the paper).

Modules:
    sim.track    constants, the segment builder, the layouts and sprite placement
                 (original_game.md A2, A6, A7)
    sim.physics  PlayerState, Traffic and one physics update in the game's order
                 (original_game.md A5)
    sim.rewards  the per-frame reward functions R1 and R2 (paper eqs. 7-9) and the code's others
    sim.render   the numpy renderer (original_game.md A8)
    sim.sprites  procedural sprite and background bitmaps
    sim.env      RacerEnv, the Gymnasium environment
    sim.window   the pygame window of render_mode="human" (pygame only when it opens)
    sim.play     `python -m sim.play`: drive it yourself with the arrow keys
    sim.recording  the episodes file of sim.play --record and baselines.py --record
                 (demonstrations for the trainer, lap times for compare_human.py)
Each module lists its deliberate deviations from JavaScript Racer in its docstring.
"""
import gymnasium

from sim.env import RacerEnv
from sim.track import TOTAL_CARS

__all__ = ["RacerEnv", "MAX_EPISODE_STEPS"]

MAX_EPISODE_STEPS = 5_000  # the registered time limit: the trainer's --max-episode-steps

gymnasium.register("Racer-v0", entry_point="sim.env:RacerEnv",
                   kwargs={"track": "v2", "traffic": 0, "sprites": False},
                   max_episode_steps=MAX_EPISODE_STEPS)
gymnasium.register("RacerTraffic-v0", entry_point="sim.env:RacerEnv",
                   kwargs={"track": "v4", "traffic": TOTAL_CARS, "sprites": True},
                   max_episode_steps=MAX_EPISODE_STEPS)
