"""Shared fixtures. `pytest --impl my_dqn_racer.py` grades a student's copy of the trainer.

Every test that exercises the trainer asks for the `dqn` fixture instead of importing
`dqn_racer` directly, so a teacher can blank out a function in a copy of the file and the same
tests say exactly what is wrong with it.
"""
import importlib.util
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def pytest_addoption(parser):
    parser.addoption(
        "--impl",
        default=None,
        metavar="PATH",
        help="grade this copy of dqn_racer.py instead of the project's own",
    )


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
    """The trainer module under test: dqn_racer.py, or the file given with --impl."""
    return load_trainer(request.config.getoption("--impl") or ROOT / "dqn_racer.py")
