"""The classroom kit: the starter is generated from dqn_racer.py and is up to date, putting the
solutions back gives dqn_racer.py, the untouched starter fails each exercise with one line in
the tutorial's order, and each grader names a classic mistake planted in a copy."""
import importlib.util
import pathlib
import re
import subprocess
import sys
import textwrap

import pytest

import exercise_checks as checks

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import make_starter  # noqa: E402


def test_the_committed_starter_is_the_generated_one():
    assert make_starter.main(["--check"]) == 0, "run python tools/make_starter.py and commit it"


def test_putting_the_solutions_back_gives_the_trainer():
    solution = (ROOT / "dqn_racer.py").read_text()
    starter = (ROOT / "exercises" / "dqn_racer_starter.py").read_text()
    assert make_starter.put_back(starter, solution) == solution
    assert starter.count("raise NotImplementedError(") == len(make_starter.HINTS) == 10


def run_pytest(tmp_path, source, *tests):
    copy = tmp_path / "my_copy.py"
    copy.write_text(source)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           *tests, "--impl", str(copy)], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def test_the_untouched_starter_fails_each_exercise_with_one_line_in_order(tmp_path):
    result = run_pytest(tmp_path, (ROOT / "exercises" / "dqn_racer_starter.py").read_text(),
                        "tests/test_exercises.py")
    assert result.returncode == 1
    numbers = [int(n) for n in re.findall(r"^Exercise (\d+) not done yet", result.stdout, re.M)]
    assert numbers == list(range(1, 11)), result.stdout[-3000:]
    assert "Traceback" not in result.stdout and "NotImplementedError" not in result.stdout
    assert "10 failed" in result.stdout


def test_the_starter_with_the_solutions_put_back_passes(tmp_path):
    starter = (ROOT / "exercises" / "dqn_racer_starter.py").read_text()
    filled = make_starter.put_back(starter, (ROOT / "dqn_racer.py").read_text())
    result = run_pytest(tmp_path, filled, "tests/test_exercises.py", "tests/test_dqn_math.py")
    assert result.returncode == 0, result.stdout[-3000:]


def mutant(name, source):
    """A fresh copy of dqn_racer.py whose function `name` is replaced by `source`."""
    spec = importlib.util.spec_from_file_location(f"mutant_{name}", ROOT / "dqn_racer.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    namespace = dict(vars(module))
    exec(textwrap.dedent(source), namespace)
    owner, _, attribute = name.rpartition(".")
    setattr(getattr(module, owner) if owner else module, attribute, namespace[attribute])
    return module


def edited(function, old, new):
    """The source of one of dqn_racer's functions with a line changed (a planted mistake)."""
    source = (ROOT / "dqn_racer.py").read_text()
    start = source.index(f"\ndef {function}(") + 1
    end = source.index("\n\n\n", start)
    body = source[start:end]
    assert old in body, old
    return body.replace(old, new)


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
         return (np.asarray(ranks, dtype=np.float64) ** (alpha * beta)).astype(np.float32)""",
     "exactly 1"),
    (8, "linear_beta", """
     def linear_beta(step, beta0, total_steps):
         return beta0 + (1.0 - beta0) * step / total_steps""", "passes 1"),
    (9, "linear_epsilon", """
     def linear_epsilon(step, start, end, decay_steps):
         return start + (end - start) * step / decay_steps""", "keeps falling"),
    (10, "learn", ("learn", "weights = None if not args.prioritized else "
                   "torch.from_numpy(batch.weights).to(device)", "weights = None"),
     "ignores the importance weights"),
    (10, "learn", ("learn", "    optimizer.zero_grad(set_to_none=True)\n", ""),
     "gradients zeroed"),
    (10, "learn", ("learn", "optimizer.step()", "pass"), "must take an optimizer step"),
]


@pytest.mark.parametrize("number, name, source, diagnosis", MISTAKES,
                         ids=[f"exercise{m[0]}-{m[3][:20]}" for m in MISTAKES])
def test_each_grader_names_the_classic_mistake(number, name, source, diagnosis, reference):
    if isinstance(source, tuple):
        source = edited(*source)
    module = mutant(name, source)
    check = getattr(checks, f"check_{number}")
    with pytest.raises(AssertionError) as failure:
        check(module, reference) if number == 10 else check(module)
    assert diagnosis in str(failure.value), str(failure.value)
    assert "Traceback" not in str(failure.value)


def test_the_graders_pass_the_solutions(reference):
    for number in range(1, 11):
        check = getattr(checks, f"check_{number}")
        check(reference, reference) if number == 10 else check(reference)


def test_the_hints_count_the_solutions_lines():
    """"Our solution uses N lines" is true: N code lines (no blanks, no comments) in the body."""
    source = (ROOT / "dqn_racer.py").read_text()
    lines = source.split("\n")
    for exercise in make_starter.exercises(source):
        body = [line for line in lines[exercise.marker_line + 1:exercise.end_line]
                if line.strip() and not line.strip().startswith("#")]
        claimed = int(re.search(r"uses (\d+) line", make_starter.HINTS[exercise.number])[1])
        assert claimed == len(body), f"exercise {exercise.number}: {claimed} vs {len(body)}"
