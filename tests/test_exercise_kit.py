"""The classroom kit: the starter is generated from dqn_racer.py and is up to date, putting the
solutions back gives dqn_racer.py, the untouched starter shows the thirteen exercises first and in
their order, each grader names a classic mistake planted in a copy and passes correct answers,
every message shows its inputs, the docs list what the kit names, and a run of one's own copy
names that copy in its closing line."""
import importlib.util
import os
import pathlib
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import conftest
import exercise_checks as checks
import trainer_plumbing as plumbing
from test_dqn_run import SMALL

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import make_starter  # noqa: E402

NUMBERS = range(1, len(make_starter.HINTS) + 1)


def test_the_committed_starter_is_the_generated_one():
    assert make_starter.main(["--check"]) == 0, "run python tools/make_starter.py and commit it"


def test_putting_the_solutions_back_gives_the_trainer():
    solution = (ROOT / "dqn_racer.py").read_text()
    starter = (ROOT / "exercises" / "dqn_racer_starter.py").read_text()
    assert make_starter.put_back(starter, solution) == solution
    assert starter.count("raise NotImplementedError(") == len(make_starter.HINTS) == 13


def run_pytest(tmp_path, source, *arguments):
    """pytest on a copy kept outside the repository, in the form the docs give for it."""
    copy = tmp_path / "my_copy.py"
    copy.write_text(source)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           f"--impl={copy}", *arguments], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)


def test_the_untouched_starter_shows_the_exercises_first_in_their_order(tmp_path):
    """The whole graded run, as a student starts it: its first messages are exercises 1, 2, ...,
    13, one line each; the tests of the whole trainer that need an exercise are skipped, not
    errors printed before them."""
    result = run_pytest(tmp_path, (ROOT / "exercises" / "dqn_racer_starter.py").read_text())
    assert result.returncode == 1, result.stdout[-3000:]
    # the first lines of each failure's message: a grader's or pytest's ("E   ...")
    messages = re.findall(r"^(?:E  |ERROR|Exercise \d+ not done yet)", result.stdout, re.M)
    expected = [f"Exercise {n} not done yet" for n in NUMBERS]
    assert messages[:len(expected)] == expected, result.stdout[-3000:]
    assert messages.count("ERROR") == 0 and messages.count(expected[0]) == 1, result.stdout
    assert "NotImplementedError" not in result.stdout, result.stdout[-3000:]
    summary = result.stdout.strip().splitlines()[-1]
    assert "skipped" in summary and "error" not in summary, summary


def test_the_starter_with_the_solutions_put_back_passes(tmp_path):
    starter = (ROOT / "exercises" / "dqn_racer_starter.py").read_text()
    filled = make_starter.put_back(starter, (ROOT / "dqn_racer.py").read_text())
    result = run_pytest(tmp_path, filled, "tests/test_exercises.py", "tests/test_dqn_math.py")
    assert result.returncode == 0, result.stdout[-3000:]


def fresh_trainer(name):
    """A fresh copy of the dqn_racer module, to plant a mistake in."""
    spec = importlib.util.spec_from_file_location(f"mutant_{name}", ROOT / "dqn_racer.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def plant(module, name, function):
    owner, _, attribute = name.rpartition(".")
    setattr(getattr(module, owner) if owner else module, attribute, function)
    return module


def mutant(name, source):
    """A fresh copy of dqn_racer.py whose function `name` is replaced by `source`."""
    module = fresh_trainer(name)
    namespace = dict(vars(module))
    exec(textwrap.dedent(source), namespace)
    return plant(module, name, namespace[name.rpartition(".")[2]])


def edited(function, *changes):
    """The source of one of dqn_racer's functions with lines changed (a planted mistake):
    changes are (old, new) pairs."""
    source = (ROOT / "dqn_racer.py").read_text()
    start = source.index(f"\ndef {function}(") + 1
    body = source[start:source.index("\n\n\n", start)]
    for old, new in changes:
        assert old in body, old
        body = body.replace(old, new)
    return body


FINITE_CHECK = ("    if not torch.isfinite(loss):  # stop before a nan or inf reaches the weights"
                '\n        raise FloatingPointError(f"the loss is {loss.item()}")\n')
STEP = "    optimizer.step()\n"
COPY = "    target_net.load_state_dict(q_net.state_dict())\n"
ENDS = "ends = (terminated > 0) | last"
DONE = "done = terminated[np.arange(len(steps)), steps - 1]"
MARGINS = "margins = torch.full_like(q, margin).scatter(1, demo_actions.unsqueeze(1), 0.0)"
MARGIN_LOSS = "return (q + margins).max(dim=1).values - q_demo"

# (exercise, function, the planted mistake: its source or (function, (old, new), ...), what the
# grader must say). exercises/README.md lists the same mistakes (a test below checks it).
MISTAKES = [
    (1, "q_learning_target", """
     def q_learning_target(rewards, terminated, gamma, next_q_target):
         return rewards + gamma * next_q_target.max(dim=1).values""", "still bootstraps"),
    (2, "UniformReplay._frame_numbers", """
     def _frame_numbers(self, k):
         return np.stack([k - i for i in range(self.history + 1)], axis=1)""",
     "crosses episode starts"),
    (3, "double_dqn_target", """
     def double_dqn_target(rewards, terminated, gamma, next_q_online, next_q_target):
         return rewards + gamma * (1.0 - terminated) * next_q_target.max(dim=1).values""",
     "your target equals eq. (3)"),
    (3, "double_dqn_target", """
     def double_dqn_target(rewards, terminated, gamma, next_q_online, next_q_target):
         best = next_q_target.argmax(dim=1, keepdim=True)
         return rewards + gamma * (1.0 - terminated) * next_q_online.gather(1, best).squeeze(1)""",
     "the roles are swapped"),
    (3, "double_dqn_target", """
     def double_dqn_target(rewards, terminated, gamma, next_q_online, next_q_target):
         best = next_q_online.argmax(dim=1, keepdim=True)
         return rewards + gamma * next_q_target.gather(1, best).squeeze(1)""", "still bootstraps"),
    (4, "td_errors", """
     def td_errors(targets, q_taken):
         return q_taken - targets""", "opposite sign"),
    (5, "huber_loss", """
     def huber_loss(delta, weights=None):
         per_sample = torch.where(delta.abs() <= 1, delta * delta, delta.abs() - 0.5)
         return (per_sample if weights is None else per_sample * weights).mean()""",
     "lacks its factor 1/2"),
    (5, "huber_loss", """
     def huber_loss(delta, weights=None):
         per_sample = F.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=2.0)
         return (per_sample if weights is None else per_sample * weights).mean()""",
     "must end at |x| = 1"),
    (5, "huber_loss", """
     def huber_loss(delta, weights=None):
         return F.huber_loss(delta, torch.zeros_like(delta), delta=1.0)""",
     "ignores the importance weights"),
    (6, "paper_loss", """
     def paper_loss(delta, weights=None):
         per_sample = F.huber_loss(delta, torch.zeros_like(delta), reduction="none")
         return (per_sample if weights is None else per_sample * weights).mean()""",
     "true Huber loss"),
    (7, "importance_weights", """
     def importance_weights(ranks, alpha, beta):
         ranks = np.asarray(ranks, dtype=np.float64)
         return ((ranks.min() / ranks) ** (alpha * beta)).astype(np.float32)""",
     "must get the smallest weight"),
    (7, "importance_weights", """
     def importance_weights(ranks, alpha, beta):
         ranks = np.asarray(ranks, dtype=np.float64)
         p = ranks ** -alpha / np.sum(ranks ** -alpha)
         return ((len(ranks) * p) ** -beta).astype(np.float32)""", "(N P(i))^-beta as written"),
    (7, "importance_weights", """
     def importance_weights(ranks, alpha, beta):
         return (np.asarray(ranks, dtype=np.float64) ** (alpha * beta)).astype(np.float32)""",
     "exactly 1"),
    (8, "linear_beta", """
     def linear_beta(step, beta0, total_steps):
         return beta0 + (1.0 - beta0) * step / total_steps""", "passes 1"),
    (9, "linear_epsilon", """
     def linear_epsilon(step, start, end, decay_steps):
         return start + (end - start) * step / decay_steps""", "keeps falling"),
    (9, "linear_epsilon", """
     def linear_epsilon(step, start, end, decay_steps):
         return max(0.0, start + (end - start) * step / decay_steps)""", "stops at 0"),
    (10, "learn", ("learn", ("weights = None if not args.prioritized else "
                             "torch.from_numpy(batch.weights).to(device)", "weights = None")),
     "ignores the importance weights"),
    (10, "learn", ("learn", ("    optimizer.zero_grad(set_to_none=True)\n", "")),
     "gradients zeroed"),
    (10, "learn", ("learn", ("optimizer.step()", "pass")), "must take an optimizer step"),
    (10, "learn", ("learn", ("delta = td_errors(targets, q_taken)",
                             "delta = q_taken - targets")), "opposite sign"),
    (10, "learn", ("learn", ("if args.double:", "if not args.double:")),
     "differ from the target this setting asks for"),
    (10, "learn", ("learn", ("q_all.mean().item()", "q_taken.mean().item()")),
     "mean_q must be the mean"),
    (10, "learn", ("learn", (STEP, STEP + COPY)), "learn must leave Q^ alone"),
    (10, "learn", ("learn", ("    q_all = q_net(states)\n", COPY + "    q_all = q_net(states)\n")),
     "learn must leave Q^ alone"),
    (10, "learn", ("learn", (FINITE_CHECK, "")), "took the step anyway"),
    (10, "learn", ("learn", ("if not torch.isfinite(loss):", "if torch.isnan(loss):")),
     "took the step anyway"),
    (10, "learn", ("learn", ("raise FloatingPointError", "raise ValueError")),
     "must raise FloatingPointError"),
    (10, "learn", ("learn", (FINITE_CHECK, ""), (STEP, STEP + FINITE_CHECK)),
     "after changing the weights"),
    (11, "n_step_returns", ("n_step_returns", (ENDS, "ends = last.copy()")), "past a crash"),
    (11, "n_step_returns", ("n_step_returns", (ENDS, "ends = terminated > 0")), "past `last`"),
    (11, "n_step_returns", ("n_step_returns", (ENDS, "ends = np.zeros_like(last)")),
     "never stops before n steps"),
    (11, "n_step_returns", ("n_step_returns", ("gamma ** j, 0.0", "gamma ** (j + 1), 0.0")),
     "the first reward r_t counts in full"),
    (11, "n_step_returns", ("n_step_returns", (DONE, "done = np.zeros(len(steps))")),
     "no bootstrap after a crash"),
    (11, "n_step_returns", ("n_step_returns", (DONE, "done = terminated[:, -1]")),
     "the flag of the window's last step"),
    (11, "n_step_returns", ("n_step_returns", (DONE, "done = terminated.max(axis=1)")),
     "belongs to the next episode"),
    (11, "n_step_returns", ("n_step_returns", ("np.float32), steps", "np.float32), steps - 1")),
     "m counts the rewards summed"),
    (11, "n_step_returns", ("n_step_returns", ("np.float32), steps",
                                               "np.float32), np.full_like(steps, len(j))")),
     "yours is always n"),
    (11, "n_step_returns", ("n_step_returns", ("returns.astype(np.float32)", "returns")),
     "must be float32"),
    (11, "n_step_returns", """
     def n_step_returns(rewards, terminated, last, gamma):
         return (rewards * gamma ** np.arange(rewards.shape[1])).sum(axis=1)""",
     "must return the three arrays"),
    (12, "large_margin_loss", ("large_margin_loss", (MARGINS, "margins = torch.full_like(q, "
                                                              "margin)")), "added to a_E too"),
    (12, "large_margin_loss", ("large_margin_loss", (MARGINS, "margins = torch.zeros_like(q)"
                               ".scatter(1, demo_actions.unsqueeze(1), margin)")),
     "added to a_E only"),
    (12, "large_margin_loss", ("large_margin_loss", (".max(dim=1)", ".min(dim=1)")),
     "takes the min over actions"),
    (12, "large_margin_loss", ("large_margin_loss", (
        MARGIN_LOSS, "return q_demo - (q + margins).max(dim=1).values")), "the opposite sign"),
    (12, "large_margin_loss", ("large_margin_loss", (
        MARGIN_LOSS, "return (q + margins).max(dim=1).values")), "does not subtract Q(s, a_E)"),
    (12, "large_margin_loss", ("large_margin_loss", (
        MARGIN_LOSS, f"return ({MARGIN_LOSS[7:]}).mean()")), "a loss per sample"),
    (12, "large_margin_loss", ("large_margin_loss", (
        MARGIN_LOSS, f"return ({MARGIN_LOSS[7:]}).detach()")), "keep its gradient"),
    (13, "late_learning_rate", ("late_learning_rate", (
        "decay_start == 0 or step <= decay_start else linear_epsilon(\n"
        "        step - decay_start, lr, 0.0, total_steps - decay_start)",
        "decay_start == 0 else linear_epsilon(step, lr, 0.0, total_steps)")), "falls from step 0"),
    (13, "late_learning_rate", ("late_learning_rate", (
        "total_steps - decay_start)", "total_steps)")), "reaches 0 total_steps after"),
    (13, "late_learning_rate", ("late_learning_rate", (
        "step - decay_start, lr, 0.0,", "step - decay_start, 0.0, lr,")), "rises back to lr"),
    (13, "late_learning_rate", ("late_learning_rate", ("decay_start == 0 or ", "")),
     "means the rate never falls"),
]


def planted(name, source):
    return mutant(name, edited(*source) if isinstance(source, tuple) else source)


def run_check(number, module, reference):
    check = getattr(checks, f"check_{number}")
    return check(module, reference) if number == 10 else check(module)


@pytest.mark.parametrize("number, name, source, diagnosis", MISTAKES,
                         ids=[f"exercise{m[0]}-{m[3][:24]}" for m in MISTAKES])
def test_each_grader_names_the_classic_mistake(number, name, source, diagnosis, reference):
    with pytest.raises(AssertionError) as failure:
        run_check(number, planted(name, source), reference)
    assert diagnosis in str(failure.value), str(failure.value)
    assert "Traceback" not in str(failure.value)


def test_the_graders_pass_the_solutions(reference):
    for number in NUMBERS:
        run_check(number, reference, reference)


def test_a_walk_that_also_stops_at_k_itself_passes_exercise_2(reference):
    """A correct _frame_numbers that stops the walk at an episode start for column 0 too: it
    differs from the solution only on frames that start an episode, which are never sampled."""
    module = mutant("UniformReplay._frame_numbers", """
        def _frame_numbers(self, k):
            numbers = [k]
            for _ in range(self.history):
                newest = numbers[-1]
                at_start = self.episode_start[newest % self.capacity]
                numbers.append(np.where(at_start, newest, newest - 1))
            return np.stack(numbers, axis=1)""")
    checks.check_2(module)
    replay = module.UniformReplay(20, (1, 1, 1), history=3, seed=0)
    for k in range(12):
        replay.add(np.zeros((1, 1, 1), np.uint8), 0, 0.0, False, episode_start=k in (0, 5))
    sampled = np.flatnonzero(replay._valid(np.arange(12)))
    assert np.array_equal(replay._frame_numbers(sampled),
                          reference.UniformReplay._frame_numbers(replay, sampled))
    assert 5 not in sampled and 0 not in sampled


# what each grader shows of its inputs when a result matches no named mistake
INPUTS_SHOWN = {1: ("q_learning_target", "rewards [1, 0, -1]"),
                2: ("UniformReplay._frame_numbers", "k [6, 8, 2, 1, 11]"),
                3: ("double_dqn_target", "next_q_online [[1, 5], [3, 0], [0, 9]]"),
                4: ("td_errors", "targets [1, -2, 0.5, 4]"),
                5: ("huber_loss", "x in [0, 0.5, -0.5, 1, 2, -3]"),
                6: ("paper_loss", "x in [0, 0.5, -0.5, 1, 2, -3]"),
                7: ("importance_weights", "ranks [1, 2, 4, 7]"),
                8: ("linear_beta", "step 0, 50, 100, 250"),
                9: ("linear_epsilon", "step 0, 50, 100, 150, 300"),
                11: ("n_step_returns", "last [[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0]"),
                12: ("large_margin_loss", "demo_actions [2, 2, 0, 0]"),
                13: ("late_learning_rate", "step 0, 100, 150, 200, 300")}


@pytest.mark.parametrize("number", sorted(INPUTS_SHOWN))
def test_a_result_no_mistake_explains_is_shown_with_its_inputs(number, reference):
    name, inputs = INPUTS_SHOWN[number]
    module = fresh_trainer(name)
    owner, _, attribute = name.rpartition(".")
    right = getattr(getattr(module, owner) if owner else module, attribute)

    def off_by_an_eighth(*args, **kwargs):
        result = right(*args, **kwargs)
        return (result[0] - 0.125, *result[1:]) if isinstance(result, tuple) else result - 0.125

    with pytest.raises(AssertionError) as failure:
        run_check(number, plant(module, name, off_by_an_eighth), reference)
    message = str(failure.value)
    assert inputs in message and "got" in message and "expected" in message, message


def test_the_hints_count_the_solutions_lines():
    """"Our solution uses N lines" is true: N code lines (no blanks, no comments) in the body."""
    source = (ROOT / "dqn_racer.py").read_text()
    lines = source.split("\n")
    for exercise in make_starter.exercises(source):
        body = [line for line in lines[exercise.marker_line + 1:exercise.end_line]
                if line.strip() and not line.strip().startswith("#")]
        claimed = int(re.search(r"uses (\d+) line", make_starter.HINTS[exercise.number])[1])
        assert claimed == len(body), f"exercise {exercise.number}: {claimed} vs {len(body)}"


def test_the_readme_lists_the_mistakes_the_kit_names():
    readme = (ROOT / "exercises" / "README.md").read_text()
    listed = {(number, phrase.replace("\\|", "|")) for number, phrase in
              re.findall(r'^\| (\d+) \|.*\| "([^"]+)" \|$', readme, re.M)}
    planted_here = {(str(number), diagnosis) for number, _, _, diagnosis in MISTAKES}
    assert listed == planted_here, (f"only in exercises/README.md: {listed - planted_here}; "
                                    f"only planted here: {planted_here - listed}")


def test_the_tests_left_out_of_grading_exist():
    sources = "".join(path.read_text() for path in (ROOT / "tests").glob("test_dqn_*.py"))
    for name in conftest.NOT_GRADED:
        assert f"\ndef {name}(" in sources, f"conftest.NOT_GRADED names no test: {name}"


@pytest.mark.parametrize("argv0, trainer, cwd, command", [
    ("dqn_racer.py", "/repo/dqn_racer.py", "/repo", "python dqn_racer.py"),
    ("/repo/exercises/my_copy.py", "/repo/exercises/my_copy.py", "/repo",
     "python exercises/my_copy.py"),
    ("/venv/bin/dqn-racer", "/venv/lib/site-packages/dqn_racer.py", "/home/me", "dqn-racer"),
    ("/venv/lib/pytest/__main__.py", "/tmp/class/my_copy.py", "/repo",
     "python /tmp/class/my_copy.py"),
])
def test_the_closing_lines_name_the_command_that_was_started(argv0, trainer, cwd, command):
    assert plumbing.started_command(argv0, trainer, cwd) == command


def test_a_run_of_ones_own_copy_says_how_to_drive_it_with_the_copy(tmp_path):
    copy = tmp_path / "my_copy.py"
    copy.write_text((ROOT / "dqn_racer.py").read_text())
    result = subprocess.run([sys.executable, "my_copy.py", *SMALL, "--total-steps", "150",
                             "--run-name", "mine"], capture_output=True, text=True, cwd=tmp_path,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    closing = result.stdout.strip().splitlines()[-1]
    expected = f"drive it: python my_copy.py --eval {os.path.join('runs', 'mine', 'best.pt')}"
    assert closing.endswith(expected), closing
