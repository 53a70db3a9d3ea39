"""How close does dqn_racer.py's training loop get to the cost of its network work alone?

For uniform and prioritized replay, in the same process:
  loop: dqn_racer.train() on Racer-v0 after learning has started (env steps, replay, epsilon-
        greedy, one update every --train-frequency steps, metrics), in agent steps per second;
  bare: the same network work and nothing else: a greedy forward for one state every step and
        one learn() on a fixed minibatch every --train-frequency steps (no env, no replay).
The ratio loop / bare is the share of the bound the loop reaches (goal: >= 0.9). Each loop run is
paired with a bare run just before it, because on a shared machine the speed drifts; the ratio of
steps per CPU second of this process is printed too, as it is less disturbed by other programs,
and so is the share of the loop's own time spent inside its network calls (q_values and learn),
measured in the same run: the least disturbed estimate of the same ratio.

With --peer sb3, only uniform replay runs (SB3's kind), and each repeat also times
Stable-Baselines3's DQN("CnnPolicy") on the same env over the same steps after learning starts
(settings matched in sb3_dqn), after our loop in even repeats and before it in odd ones, and
prints the ratio ours / SB3.

    python bench/bench_train.py                    # defaults: the script's default network
    python bench/bench_train.py --steps 4000 --repeats 3
    python bench/bench_train.py --peer sb3 --repeats 3   # needs pip install 'dqn-racer[sb3]'
    python bench/bench_train.py --peer sb3 --no-double   # the same target as SB3's DQN
    python bench/bench_train.py --compare "--n-step 3 --augment shift --dueling" --repeats 4
    python bench/bench_train.py --base "--n-step 1" --compare "--n-step 3" --repeats 4

--compare times one update (drawing the minibatch, with n-step returns and shifts, and learn)
with the given trainer flags against one with the defaults (or --base's flags), in the same
process, alternating.
"""
import argparse
import dataclasses
import importlib.util
import pathlib
import shlex
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402


def bare_steps_per_second(args, steps):
    """(steps per wall second, steps per CPU second) of only the network work: act every step,
    learn every train_frequency steps."""
    device = torch.device("cpu")
    config = plumbing.network_config(args)
    q_net = dqn_racer.make_network(config, device)
    target_net = dqn_racer.make_network(config, device)
    optimizer = dqn_racer.make_optimizer(args, q_net.parameters())
    channels = (3 if args.obs_mode == "rgb" else 1) * args.history
    rng = np.random.default_rng(0)
    shape = (args.batch_size, args.obs_size, args.obs_size, channels)
    batch = dqn_racer.Batch(
        rng.integers(0, 256, shape, dtype=np.uint8), rng.integers(0, 3, args.batch_size),
        rng.normal(size=args.batch_size).astype(np.float32),
        rng.integers(0, 256, shape, dtype=np.uint8), np.zeros(args.batch_size, np.float32),
        np.ones(args.batch_size, np.float32), np.arange(args.batch_size),
        np.ones(args.batch_size, np.int64))
    state = batch.states[0]
    dqn_racer.learn(q_net, target_net, optimizer, batch, args, device)  # warm up
    start, cpu_start = time.perf_counter(), time.process_time()
    for step in range(1, steps + 1):
        dqn_racer.q_values(q_net, state, device).argmax()
        if step % args.train_frequency == 0:
            dqn_racer.learn(q_net, target_net, optimizer, batch, args, device)
    return steps / (time.perf_counter() - start), steps / (time.process_time() - cpu_start)


def loop_steps_per_second(args):
    """(steps per wall second, per CPU second, share of the time inside the network calls)."""
    inside = [0.0]

    def timed(function):
        def wrapper(*a, **kw):
            start = time.perf_counter()
            result = function(*a, **kw)
            inside[0] += time.perf_counter() - start
            return result
        return wrapper

    original = dqn_racer.q_values, dqn_racer.learn
    dqn_racer.q_values, dqn_racer.learn = map(timed, original)  # train() looks them up here
    try:
        with tempfile.TemporaryDirectory() as runs_dir:
            summary = dqn_racer.train(dqn_racer.Args(**{**vars(args), "runs_dir": runs_dir}))
    finally:
        dqn_racer.q_values, dqn_racer.learn = original
    learning_steps = summary["step"] - args.learning_starts
    learning_seconds = learning_steps / summary["learning_steps_per_second"]
    return (summary["learning_steps_per_second"], summary["learning_steps_per_cpu_second"],
            inside[0] / learning_seconds)


def update_cost(args):
    """Seconds per update in dqn_racer.train() after learning starts: drawing the minibatch
    (with the replay's n-step returns and shifts) and the learning step, per update."""
    spent, updates = [0.0], [0]
    sample, update = dqn_racer.sample_minibatch, dqn_racer.update

    def timed(function, counts):
        def wrapper(*a, **kw):
            start = time.perf_counter()
            result = function(*a, **kw)
            spent[0] += time.perf_counter() - start
            updates[0] += counts
            return result
        return wrapper

    dqn_racer.sample_minibatch, dqn_racer.update = timed(sample, 0), timed(update, 1)
    try:
        with tempfile.TemporaryDirectory() as runs_dir:
            dqn_racer.train(dataclasses.replace(args, runs_dir=runs_dir))
    finally:
        dqn_racer.sample_minibatch, dqn_racer.update = sample, update
    return spent[0] / updates[0]


def compare_updates(args, flags, repeats, base_flags=""):
    """The cost of an update with the trainer flags `flags` against one with `base_flags` (the
    defaults if empty), alternating the two in one process (the one first in one repeat goes
    second in the next)."""
    def with_flags(text):
        given = vars(plumbing.build_parser(dqn_racer.Args).parse_args(shlex.split(text)))
        changed = dataclasses.replace(args, **given)
        plumbing.validate(changed)
        return changed

    base_args, other = with_flags(base_flags), with_flags(flags)
    for repeat in range(repeats):
        order = (base_args, other) if repeat % 2 == 0 else (other, base_args)
        costs = {id(run): update_cost(run) for run in order}
        base, new = costs[id(base_args)], costs[id(other)]
        print(f"run {repeat}: an update costs {1000 * base:.1f} ms with "
              f"{base_flags or 'the defaults'}, {1000 * new:.1f} ms with {flags}: "
              f"ratio {new / base:.3f}", flush=True)


def sb3_dqn(args):
    """SB3's DQN on our trainer's env (our training's random starts too) with our settings where
    SB3 has them. What differs: SB3's DQN has no Double DQN (its target is max_a Q^(s', a), one
    forward pass fewer per update), it always clips the gradient norm (inf here: a no-op that
    still computes the norm), it counts the target period in env steps (ours in updates, so
    ours x train_frequency; with --target-tau both average after every update), it stores s
    and s' apart in its own replay, and it moves the channels first with VecTransposeImage."""
    import gymnasium as gym
    from stable_baselines3 import DQN

    env = dqn_racer.make_env(args)
    env.close()
    return DQN(
        "CnnPolicy", gym.make(env.spec, start_position="random"), seed=args.seed, device="cpu",
        buffer_size=args.replay_size, learning_starts=args.learning_starts,
        train_freq=args.train_frequency, gradient_steps=1, batch_size=args.batch_size,
        target_update_interval=(args.train_frequency if args.target_tau
                                else args.target_period * args.train_frequency),
        tau=args.target_tau or 1.0, gamma=args.gamma,
        learning_rate=args.learning_rate, max_grad_norm=float("inf"),
        exploration_initial_eps=args.eps_end, exploration_final_eps=args.eps_end,
        policy_kwargs={"optimizer_class": torch.optim.Adam, "normalize_images": True,
                       "optimizer_kwargs": {"eps": args.adam_eps}})


def sb3_steps_per_second(args):
    """(steps per wall second, per CPU second) of SB3's DQN.learn() after learning starts."""
    from stable_baselines3.common.callbacks import BaseCallback

    class LearningClock(BaseCallback):
        def _on_step(self):
            if self.num_timesteps == args.learning_starts:
                self.start = time.perf_counter(), time.process_time()
            return True

    model, clock = sb3_dqn(args), LearningClock()
    model.learn(total_timesteps=args.total_steps, callback=clock)
    wall, cpu = time.perf_counter() - clock.start[0], time.process_time() - clock.start[1]
    steps = args.total_steps - args.learning_starts
    return steps / wall, steps / cpu


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000, help="measured steps after learning "
                        "starts, per run")
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=1, help="pairs of runs per replay kind")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: one per core)")
    parser.add_argument("--track", default="v2")
    parser.add_argument("--no-double", action="store_true", help="our loop with the DQN target "
                        "(3) instead of Double DQN (4): the algorithm SB3's DQN runs")
    parser.add_argument("--peer", choices=["sb3"], help="time this library's DQN beside our "
                        "uniform-replay loop")
    parser.add_argument("--compare", metavar="FLAGS", help="time an update with these trainer "
                        "flags against one with the defaults, e.g. \"--n-step 3 --dueling\"")
    parser.add_argument("--base", metavar="FLAGS", default="", help="with --compare: against "
                        "these flags instead of the defaults, e.g. \"--n-step 1\"")
    cli = parser.parse_args()
    if cli.peer == "sb3" and importlib.util.find_spec("stable_baselines3") is None:
        sys.exit("--peer sb3 needs Stable-Baselines3: pip install 'dqn-racer[sb3]' "
                 "(or 'stable-baselines3>=2.3')")
    if cli.compare:
        compare_updates(dqn_racer.Args(
            run_name="bench_compare", total_steps=cli.learning_starts + cli.steps,
            learning_starts=cli.learning_starts, replay_size=cli.learning_starts + cli.steps,
            eps_decay_steps=1, checkpoint_every=10 ** 9, eval_every=10 ** 9, threads=cli.threads,
            track=cli.track), cli.compare, cli.repeats, cli.base)
        return
    for prioritized in (False,) if cli.peer else (False, True):
        name = "prioritized" if prioritized else "uniform"
        # epsilon reaches its end at once, so nearly every step needs a forward pass, as in bare
        args = dqn_racer.Args(
            run_name=f"bench_{name}", total_steps=cli.learning_starts + cli.steps,
            learning_starts=cli.learning_starts, replay_size=cli.learning_starts + cli.steps,
            eps_decay_steps=1, checkpoint_every=10 ** 9, prioritized=prioritized,
            threads=cli.threads, track=cli.track, double=not cli.no_double)
        plumbing.seed_everything(args.seed, torch.device("cpu"), args.threads)
        for repeat in range(cli.repeats):
            if cli.peer and repeat % 2 == 1:
                peer, peer_cpu = sb3_steps_per_second(args)
            bare, bare_cpu = bare_steps_per_second(args, cli.steps)
            loop, loop_cpu, network_share = loop_steps_per_second(args)
            if cli.peer and repeat % 2 == 0:
                peer, peer_cpu = sb3_steps_per_second(args)
            print(f"{name:12s} run {repeat}: loop {loop:6.1f} steps/s, bare network bound "
                  f"{bare:6.1f} steps/s, ratio {loop / bare:.3f} | per CPU second: loop "
                  f"{loop_cpu:6.1f}, bare {bare_cpu:6.1f}, ratio {loop_cpu / bare_cpu:.3f} | "
                  f"network calls {network_share:.1%} of the loop's time", flush=True)
            if cli.peer:
                print(f"{'':12s} sb3 DQN {'after' if repeat % 2 == 0 else 'before'} our loop: "
                      f"{peer:6.1f} steps/s, ours / SB3 {loop / peer:.3f} | per CPU second: "
                      f"{peer_cpu:6.1f}, ours / SB3 {loop_cpu / peer_cpu:.3f}", flush=True)


if __name__ == "__main__":
    main()
