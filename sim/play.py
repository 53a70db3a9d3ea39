"""Drive the racer yourself with the arrow keys, through Gymnasium's own gymnasium.utils.play.

    python -m sim.play                                  # Racer-v0 at the game's own speed
    python -m sim.play RacerTraffic-v0 --max-laps 2 --record me.npz
    racer-play --track v4 --fps 10                      # the package's console command

Left and right steer, up accelerates, down brakes, no key coasts; Esc or closing the window
quits. The window shows the human view with the HUD (--render-width x --render-height, scaled by
--zoom), and its caption the lap being driven, the last and the best lap time. Every RacerEnv
argument is a flag (--track, --traffic, --sprites true, --start-position 0.5, ...) that overrides
the registered id's value; the action set is always "9" (the only one with every arrow-key
combination, the brake and "noop"). --fps is agent steps per second: the default 5 is the game's
own speed (one step is 0.2 s of game time), lower is easier. --record FILE.npz saves the session
as an episodes file (sim.recording: every frame from the reset on, the actions, rewards, lap
times and the env's settings), for experiments/compare_human.py and as demonstrations for
dqn_racer.py; Ctrl-C saves it too, then exits with code 130.
Needs pygame: pip install "dqn-racer[play]".
"""
import argparse
import inspect
import sys

import gymnasium as gym

import sim  # noqa: F401  (registers the ids)
from sim.env import ACTION_SETS, PLAY_ACTION_SET, RacerEnv
from sim.recording import RecordEpisodes, check_destination, save_episodes
from sim.window import import_pygame, lap_caption

# RacerEnv arguments that play sets itself
FIXED_OPTIONS = {"action_set": PLAY_ACTION_SET, "render_mode": "rgb_array"}
NOT_FLAGS = set(FIXED_OPTIONS) | {"self", "reward_fn"}


def make_play_env(env_id="Racer-v0", **options):
    """gym.make(env_id) with `options` and what play needs: the "9" action set, rgb_array."""
    spec = gym.spec(env_id)  # a gymnasium error naming the id if it is not registered
    if spec.entry_point != "sim.env:RacerEnv":
        raise ValueError(f"{env_id} is not a racer environment (its entry point is "
                         f"{spec.entry_point!r}); choose one of Racer-v0, RacerTraffic-v0")
    fixed = set(options) & set(FIXED_OPTIONS)
    if fixed:
        raise ValueError(f"play sets {sorted(fixed)} itself: {FIXED_OPTIONS}")
    return gym.make(env_id, **options, **FIXED_OPTIONS)


def play(env, fps=None, zoom=None, seed=None, callback=None):
    """Let a person drive `env` (a RecordEpisodes of make_play_env's env: it records the
    session) until the window closes. `callback` (play's signature) runs after each step."""
    pygame = import_pygame()
    from gymnasium.utils import play as gymnasium_play  # imports pygame, switches matplotlib
    racer = env.unwrapped
    if racer.action_keys != ACTION_SETS[PLAY_ACTION_SET]:
        raise ValueError(f'play needs action_set "{PLAY_ACTION_SET}" (make_play_env sets it)')

    def on_step(*transition):
        best_lap_time = min(env.lap_times) if env.lap_times else None
        pygame.display.set_caption(lap_caption(transition[-1], best_lap_time))
        if callback is not None:
            callback(*transition)

    try:
        gymnasium_play.play(env, fps=fps or env.metadata["render_fps"], zoom=zoom, seed=seed,
                            noop=racer.action_names.index("noop"), callback=on_step)
    finally:  # also after Ctrl-C: close the window
        pygame.quit()


def _option_value(text):
    """A flag's value as RacerEnv takes it: none, true/false, an int, a float, else the text."""
    words = {"none": None, "true": True, "false": False}
    if text.lower() in words:
        return words[text.lower()]
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def build_parser():
    parser = argparse.ArgumentParser(
        prog="racer-play", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 2)[2])
    parser.add_argument("env_id", nargs="?", default="Racer-v0",
                        help="a registered racer id (default Racer-v0)")
    parser.add_argument("--fps", type=int, default=None,
                        help="agent steps per second (default 5: the game's own speed)")
    parser.add_argument("--zoom", type=float, default=None, help="scale the window by this")
    parser.add_argument("--seed", type=int, default=None, help="seed of every reset")
    parser.add_argument("--record", metavar="FILE.npz", default=None,
                        help="save the session's frames, actions, rewards and lap times")
    options = parser.add_argument_group("RacerEnv arguments (default: the registered id's)")
    for name, parameter in inspect.signature(RacerEnv.__init__).parameters.items():
        if name not in NOT_FLAGS:
            options.add_argument(f"--{name.replace('_', '-')}", dest=name, type=_option_value,
                                 default=argparse.SUPPRESS, metavar="VALUE",
                                 help=f"(RacerEnv's default {parameter.default!r})")
    return parser


def main(argv=None, keys=None):
    """Play, print the laps, save the recording; the exit code: 0, 130 after Ctrl-C, 2 for bad
    input or no pygame. keys(env) -> a play callback that presses keys by program
    (experiments/record_with_keys.py); None: a person does."""
    parser = build_parser()
    args = vars(parser.parse_args(argv))
    env_id, fps, zoom, seed, record = (args.pop(key) for key in
                                       ("env_id", "fps", "zoom", "seed", "record"))
    try:
        import_pygame()
    except gym.error.DependencyNotInstalled as error:
        print(f"{parser.prog}: {error}", file=sys.stderr)
        return 2
    try:
        if record is not None:
            check_destination(record)
        env = RecordEpisodes(make_play_env(env_id, **args))
    except (ValueError, gym.error.Error) as error:
        parser.error(str(error))
    interrupted = False
    try:
        play(env, fps=fps, zoom=zoom, seed=seed, callback=keys(env) if keys else None)
    except KeyboardInterrupt:
        interrupted = True
    env.close()
    episodes = env.episodes()
    ended = sum(bool(e.terminated[-1] or e.truncated[-1]) for e in episodes)
    laps = ", ".join(f"{seconds:.1f} s" for episode in episodes
                     for seconds in episode.lap_times()) or "none"
    print(f"{'stopped by Ctrl-C: ' if interrupted else ''}"
          f"{sum(e.steps for e in episodes)} steps, {ended} episodes ended; laps: {laps}")
    if record is not None and episodes:
        save_episodes(record, episodes, env.settings)
        print(f"recorded to {record}")
    elif record is not None:
        print(f"nothing to record to {record}: no step was driven")
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
