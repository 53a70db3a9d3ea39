"""The command line of dqn_racer.py: --preset paper, the limits of each setting, and bad input
as one line with exit code 2 before any long work starts."""
import subprocess
import sys

import pytest

import trainer_plumbing as plumbing


def parse(dqn, argv):
    args, _ = plumbing.parse_settings(dqn.Args, dqn.make_network, argv)
    return args


def test_preset_paper_sets_every_value_the_paper_states(dqn):
    args = parse(dqn, ["--preset", "paper"])
    for name, value, _, _ in plumbing.PAPER_SETTINGS:
        assert getattr(args, name) == value, f"--preset paper must set --{name} to {value}"
    assert (args.optimizer, args.loss, args.x_bound, args.train_start) == (
        "rmsprop", "paper", 0.8, "line")
    assert (args.replay_size, args.learning_starts, args.eps_end, args.eps_decay_steps) == (
        300_000, 50_000, 0.1, 500_000)
    assert args.target_period == 10_000 and args.total_steps == 300_000
    assert args.max_episode_steps == 0, "the paper had no episode limit: 0 means none"


def test_flags_after_the_preset_override_it_and_flags_before_it_do_not(dqn):
    assert parse(dqn, ["--preset", "paper", "--x-bound", "1.0"]).x_bound == 1.0
    assert parse(dqn, ["--x-bound", "1.0", "--preset", "paper"]).x_bound == 0.8
    assert parse(dqn, ["--preset", "paper", "--optimizer", "adam"]).optimizer == "adam"


def test_no_episode_limit_reaches_the_env_as_none(dqn):
    env = dqn.make_env(dqn.Args(track="easy", obs_size=36, max_episode_steps=0))
    assert env.unwrapped.max_steps is None


def test_help_lists_the_papers_settings(dqn, capsys):
    with pytest.raises(SystemExit):
        plumbing.build_parser(dqn.Args).parse_args(["--help"])
    out = capsys.readouterr().out
    for name, value, why, _ in plumbing.PAPER_SETTINGS:
        assert f"--{name.replace('_', '-')}: paper {value}" in out and why[:30] in " ".join(out.split())


@pytest.mark.parametrize("argv, names", [
    (["--seed", str(2**32)], "--seed"),
    (["--x-bound", "0"], "--x-bound"),
    (["--x-bound", "-1"], "--x-bound"),
    (["--replay-size", "100000000"], "--replay-size"),
    (["--obs-size", "5000"], "--obs-size"),
    (["--traffic", "1000000000"], "--traffic"),
    (["--eval", "checkpoints/racer.pt", "--json", "no/such/folder/x.json"], "--json"),
    (["--eval", "checkpoints/racer.pt", "--gif", "no/such/folder/x.gif"], "--gif"),
    (["--run-name", "../../x"], "--run-name"),
    (["--eval", "checkpoints/racer.pt", "--resume", "runs/x"], "--resume"),
    (["--max-episode-steps", "-1"], "--max-episode-steps"),
    (["--track", "v9"], "--track"),
    (["--preset", "atari"], "--preset"),
])
def test_bad_input_is_one_line_and_exit_code_2(argv, names):
    """Run as a user would: the process prints one line naming the flag, no traceback."""
    result = subprocess.run([sys.executable, "dqn_racer.py", *argv], capture_output=True,
                            text=True, timeout=120, cwd=plumbing.__file__.rsplit("/", 1)[0])
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, f"{argv}: exit code {result.returncode}, {result.stderr}"
    assert len(lines) == 1 and names in lines[0] and "Traceback" not in result.stderr, (
        f"{argv} must give one line naming {names}, got:\n{result.stderr}")


def test_runs_dir_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("")
    result = subprocess.run([sys.executable, "dqn_racer.py", "--runs-dir", str(tmp_path / "file")],
                            capture_output=True, text=True, timeout=120,
                            cwd=plumbing.__file__.rsplit("/", 1)[0])
    assert result.returncode == 2 and "--runs-dir" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_device_cuda_without_a_cuda_device_names_the_flag(dqn, monkeypatch, capsys):
    """On a CPU-only laptop, --device cuda is a clear error, not a crash inside the checks."""
    monkeypatch.setattr(plumbing.torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as stop:
        parse(dqn, ["--device", "cuda"])
    assert stop.value.code == 2
    assert "--device cuda: no CUDA device" in capsys.readouterr().err
