"""Pictures of the racer for the docs: what a human sees and what the agent sees.

    python tools/make_screenshot.py            # docs/human_view.png  (480x360 human view, HUD)
                                               # docs/agent_view.png  (the 84x84 observation, x4)
                                               # docs/human_view.gif  (a scripted drive, <= 1 MB)
    python tools/make_screenshot.py --seed 3 --steps 150 --gif-steps 40

Both views come from one RacerTraffic-v0 episode ("v4" track, 200 cars, roadside sprites)
driven by the scripted look-ahead driver of experiments/baselines.py (it steers toward the
inside of the coming bends and keeps the throttle down), which here also swerves round cars
close ahead. The stills are the last step's frames.
"""
import argparse
import io
import pathlib
import sys

import gymnasium as gym
import numpy as np
from PIL import Image

import sim  # noqa: F401  (registers the environments)
from sim.track import PLAYER_Z, SEGMENT_LENGTH

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import baselines  # noqa: E402  (the scripted look-ahead driver)

DOCS = ROOT / "docs"
GIF_LIMIT = 1_000_000  # bytes


def look_ahead_action(env):
    """The baselines' scripted driver (inside of the bends ahead), plus: aim for the other side
    of the road when a car is close ahead."""
    game = env.unwrapped
    track, player, traffic = game.track, game.player, game.traffic
    target = baselines.bend_target(env)
    if traffic is not None and len(traffic.z):
        gap = (traffic.z - player.position - PLAYER_Z) % track.length
        close = np.flatnonzero((gap < 15 * SEGMENT_LENGTH)
                               & (np.abs(traffic.offset - target) < 0.5))
        if len(close):
            nearest = traffic.offset[close[np.argmin(gap[close])]]
            target = nearest - 0.6 if nearest > 0 else nearest + 0.6
    return baselines.steer_toward(env, target)


def drive(seed, steps, gif_steps):
    """Run the driver; return the last human frame, the last observation and the GIF frames."""
    env = gym.make("RacerTraffic-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=seed)
    gif_frames = []
    for step in range(steps):
        obs, _, terminated, truncated, _ = env.step(look_ahead_action(env))
        if step >= steps - gif_steps:
            gif_frames.append(env.render())
        if terminated or truncated:
            obs, _ = env.reset()
    human = env.render()
    env.close()
    return human, obs, gif_frames


def save_gif(frames, path, fps=10):
    """Save an animated GIF, halving the frame size until it fits GIF_LIMIT."""
    scale = 1.0
    while True:
        images = [Image.fromarray(frame) for frame in frames]
        if scale < 1:
            size = (round(images[0].width * scale), round(images[0].height * scale))
            images = [image.resize(size, Image.Resampling.BOX) for image in images]
        images = [image.quantize(colors=128, method=Image.Quantize.MEDIANCUT) for image in images]
        buffer = io.BytesIO()
        images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                       duration=1000 // fps, loop=0, optimize=True)
        if buffer.tell() <= GIF_LIMIT or scale < 0.3:
            path.write_bytes(buffer.getvalue())
            return buffer.tell(), images[0].size
        scale *= 0.75


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0, help="episode seed (track sprites, cars)")
    parser.add_argument("--steps", type=int, default=30,
                        help="agent steps (0.2 s each) driven before the still pictures")
    parser.add_argument("--gif-steps", type=int, default=30,
                        help="the last this many steps go into the GIF")
    parser.add_argument("--out", type=pathlib.Path, default=DOCS, help="output folder")
    args = parser.parse_args()
    if not 0 < args.gif_steps <= args.steps:
        parser.error(f"--gif-steps must be in 1..--steps, got {args.gif_steps}")
    args.out.mkdir(parents=True, exist_ok=True)

    human, obs, gif_frames = drive(args.seed, args.steps, args.gif_steps)
    Image.fromarray(human).save(args.out / "human_view.png")
    agent = Image.fromarray(obs)
    agent.resize((obs.shape[1] * 4, obs.shape[0] * 4), Image.Resampling.NEAREST).save(
        args.out / "agent_view.png")
    size, frame_size = save_gif(gif_frames, args.out / "human_view.gif")
    print(f"wrote {args.out / 'human_view.png'}, {args.out / 'agent_view.png'} and "
          f"{args.out / 'human_view.gif'} ({len(gif_frames)} frames of {frame_size[0]}x"
          f"{frame_size[1]}, {size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
