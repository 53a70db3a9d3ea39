"""Shared fixtures. `pytest --impl my_dqn_racer.py` grades a student's copy of the trainer.

Every test that exercises the trainer asks for the `dqn` fixture instead of importing
`dqn_racer` directly, so a teacher can blank out a function in a copy of the file and the same
tests say exactly what is wrong with it. `pytest --bug NAME` switches one of the original
project's silent bugs back on in that module (tests/silent_bugs.py) to see which tests catch it.
"""
import importlib.util
import pathlib
import sys

import pytest

from silent_bugs import BUGS, apply_bug

ROOT = pathlib.Path(__file__).resolve().parents[1]


def pytest_addoption(parser):
    parser.addoption(
        "--impl",
        default=None,
        metavar="PATH",
        help="grade this copy of dqn_racer.py instead of the project's own",
    )
    parser.addoption(
        "--bug",
        default=None,
        metavar="NAME",
        help=f"switch on one of the original project's silent bugs in the trainer under test "
             f"(tests/silent_bugs.py): {', '.join(BUGS)}",
    )


def pytest_configure(config):
    bug = config.getoption("--bug")
    if bug is not None and bug not in BUGS:
        raise pytest.UsageError(f"--bug: unknown bug {bug!r}; choose one of {', '.join(BUGS)}")


def load_trainer(path):
    """Import the trainer script at `path` as a module (it is a script, not a package)."""
    path = pathlib.Path(path).resolve()
    if not path.is_file():
        raise pytest.UsageError(f"--impl: no such file: {path}")
    spec = importlib.util.spec_from_file_location("dqn_racer_under_test", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def dqn(request):
    """The trainer module under test: dqn_racer.py, or the file given with --impl; with --bug
    NAME, patched to carry that bug."""
    module = load_trainer(request.config.getoption("--impl") or ROOT / "dqn_racer.py")
    bug = request.config.getoption("--bug")
    return module if bug is None else apply_bug(module, bug)
