"""Record a session through sim.play's own code path, its arrow keys pressed by a program.

    python experiments/record_with_keys.py --track v4 --laps 2 --record keys_v4.npz
    python experiments/record_with_keys.py RacerTraffic-v0 --laps 1 --seed 3 --record keys.npz

A student's path end to end without a person at the keyboard: `python -m sim.play` runs
(gymnasium.utils.play, under SDL's dummy video driver unless SDL_VIDEODRIVER is set) and after
every step this script posts the pygame key events (KEYDOWN, KEYUP of left, right, up, down)
that turn the keys held into those of the action experiments/baselines.py's scripted9 driver
chooses now; play reads them before the next step, as it reads a person's (so the first step,
with no key yet, is "noop"). The file is the one a student's --record writes (sim.recording).
It stops after --laps completed laps or --steps steps by posting the window's QUIT event.
Every other flag is sim.play's (env id, --record, --seed, --track, --traffic, ...); --fps 1000
and a 160 x 120 view are the defaults here, so it drives as fast as the machine can.
"""
import argparse
import os
import pathlib
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # before pygame opens its display
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import sim.play  # noqa: E402
from baselines import scripted9_action  # noqa: E402  (experiments/ is this script's folder)
from sim.window import import_pygame  # noqa: E402

FAST_VIEW = ["--fps", "1000", "--render-width", "160", "--render-height", "120"]


def scripted_keys(laps, steps):
    """sim.play.main's keys: keys(env) is the play callback that, after each step, posts the key
    events from the keys held to scripted9's, or QUIT after `laps` laps or `steps` steps."""
    def keys(env):
        pygame = import_pygame()
        arrows = (pygame.K_LEFT, pygame.K_RIGHT, pygame.K_UP, pygame.K_DOWN)  # KEY_NAMES' order
        held, driven = set(), [0]

        def press(*transition):
            driven[0] += 1
            if len(env.lap_times) >= laps or driven[0] >= steps:
                pygame.event.post(pygame.event.Event(pygame.QUIT))
                return
            keys_down = env.unwrapped.action_keys[scripted9_action(env)]
            wanted = {code for code, down in zip(arrows, keys_down) if down}
            for code in held - wanted:
                pygame.event.post(pygame.event.Event(pygame.KEYUP, key=code))
            for code in wanted - held:
                pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=code))
            held.clear()
            held.update(wanted)

        return press

    return keys


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="Every "
                                     "other flag is sim.play's: python -m sim.play --help")
    parser.add_argument("--laps", type=int, default=1, help="stop after this many laps (1)")
    parser.add_argument("--steps", type=int, default=5000, help="or this many steps (5000)")
    known, play_flags = parser.parse_known_args(argv)
    if known.laps < 1 or known.steps < 1:
        parser.error("--laps and --steps must be at least 1")
    return sim.play.main([*FAST_VIEW, *play_flags], keys=scripted_keys(known.laps, known.steps))


if __name__ == "__main__":
    sys.exit(main())
