"""Shared fixtures. `pytest --impl exercises/my_copy.py` grades a student's copy of the trainer.

A copy kept outside the repository is graded with `pytest --impl=PATH` (with "="), run in the
repository: pytest reads this file, which adds --impl, only from the folders of the paths on
its command line, and with "=" the copy's path is not taken for one.

Every test that exercises the trainer asks for the `dqn` fixture instead of importing
`dqn_racer` directly, so the same tests grade a copy. With --impl, only those tests run (the
simulator's and the heap's do not depend on the copy; nor does NOT_GRADED), the exercises
first; an exercise not written yet fails its own test with one line, "Exercise N not done yet:
...", instead of a traceback, and every other test that reaches it is skipped ("needs
Exercise N"), so the first lines a student reads are the exercises' in their order.
`pytest --bug NAME` switches one of the original project's silent bugs back on in the module
under test (trainer_plumbing.SILENT_BUGS) to see which tests catch it.
"""
import argparse
import importlib.util
import pathlib
import re
import sys

import pytest

import trainer_plumbing as plumbing

sys.path[:0] = [str(pathlib.Path(__file__).resolve().parent / "tools"),
                str(pathlib.Path(__file__).resolve().parent / "tests")]
from make_starter import exercises  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent
NOT_DONE = re.compile(r"^Exercise (\d+)(.*)$", re.S)
# Tests of the trainer that --impl leaves out: they test the plumbing, not the exercises, and
# would make grading a finished copy take minutes.
NOT_GRADED = {
    "test_ctrl_c_saves_and_resume_matches_uninterrupted_prioritized_run": "signals and resume "
    "(a minute of training)",
}


def pytest_addoption(parser):
    parser.addoption("--impl", default=None, metavar="PATH",
                     help="grade this copy of dqn_racer.py instead of the project's own")
    parser.addoption("--bug", default=None, metavar="NAME",
                     help=f"switch on one of the original project's silent bugs in the trainer "
                          f"under test: {', '.join(plumbing.SILENT_BUGS)}")


def pytest_configure(config):
    bug = config.getoption("--bug")
    if bug is not None and bug not in plumbing.SILENT_BUGS:
        raise pytest.UsageError(f"--bug: unknown bug {bug!r}; choose one of "
                                f"{', '.join(plumbing.SILENT_BUGS)}")


def pytest_collection_modifyitems(config, items):
    """With --impl: only the tests of the trainer, the exercises first, in their order."""
    if config.getoption("--impl") is None:
        return
    def grades_the_copy(item):
        file = item.nodeid.split("::")[0].rsplit("/", 1)[-1]
        return ("dqn" in getattr(item, "fixturenames", ())
                and getattr(item, "originalname", "") not in NOT_GRADED
                and re.match(r"test_(dqn_|exercises)", file))

    graded = [item for item in items if grades_the_copy(item)]
    config.hook.pytest_deselected(items=[item for item in items if not grades_the_copy(item)])
    items[:] = sorted(graded, key=lambda item: "test_exercises.py" not in item.nodeid)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """An unwritten exercise (its NotImplementedError) is one line naming it in its own test and
    skips every other test that reaches it; a grader's diagnosis is one line saying what is
    wrong, not a traceback."""
    outcome = yield
    report = outcome.get_result()
    exercise_test = item.nodeid.startswith("tests/test_exercises.py")
    match = call.excinfo and unwritten_exercise(call.excinfo.value)
    if match and exercise_test:
        report.longrepr = f"Exercise {match[1]} not done yet{match[2]}"
    elif match:  # a test of the whole trainer, in its setup (a fixture's run) or its call
        report.outcome = "skipped"
        report.longrepr = (str(item.path), item.location[1],
                           f"Skipped: needs Exercise {match[1]}, not done yet")
    elif call.excinfo is not None and call.excinfo.errisinstance(AssertionError) and (
            exercise_test):
        # a grader's diagnosis is the whole message: no traceback through the grader's code
        report.longrepr = f"{item.callspec.id}: {str(call.excinfo.value).splitlines()[0]}"


def unwritten_exercise(error):
    """The match of NOT_DONE if `error` is, or was raised while handling, the NotImplementedError
    of an exercise not written yet (pytest.raises(RuntimeError) catches one, then fails)."""
    while error is not None:
        if isinstance(error, NotImplementedError) and NOT_DONE.match(str(error)):
            return NOT_DONE.match(str(error))
        error = error.__cause__ or error.__context__
    return None


def load_trainer(path, name="dqn_racer_under_test"):
    """Import the trainer script at `path` as a module (it is a script, not a package)."""
    path = pathlib.Path(path).resolve()
    if not path.is_file():
        raise pytest.UsageError(f"--impl: no such file: {path}")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def dqn(request):
    """The trainer module under test: dqn_racer.py, or the file given with --impl; with --bug
    NAME, patched to carry that bug for the whole session."""
    module = load_trainer(request.config.getoption("--impl") or ROOT / "dqn_racer.py")
    bug = request.config.getoption("--bug")
    if bug is not None:
        plumbing.silent_bug(module, argparse.Namespace(bug=bug, mystery_seed=0, eval="")
                            ).__enter__()
    return module


@pytest.fixture(scope="module")
def local_ray():
    """A Ray instance of two CPUs for one test module (the sweep's tests)."""
    ray = pytest.importorskip("ray")
    # "local": a new instance even where `ray start` left a cluster running (as the sweep does)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level="warning", _system_config={"worker_niceness": 0})
    yield
    ray.shutdown()


@pytest.fixture(scope="session")
def reference():
    """The project's own dqn_racer.py: the solutions, for exercises that build on others."""
    return load_trainer(ROOT / "dqn_racer.py", "dqn_racer_reference")


@pytest.fixture
def graded(dqn, reference, monkeypatch):
    """graded(n): the module under test with every exercise but n taken from the solutions, so
    that an unfinished exercise never fails the tests of another."""
    def only(number):
        for exercise in exercises((ROOT / "dqn_racer.py").read_text()):
            if exercise.number != number:
                owner, _, attribute = exercise.name.rpartition(".")
                target = getattr(dqn, owner) if owner else dqn
                source = getattr(reference, owner) if owner else reference
                monkeypatch.setattr(target, attribute, source.__dict__[attribute])
        return dqn

    return only
