"""An install without a C++ compiler: setup.py still builds (the extension is optional),
training works without the compiled heap, and --prioritized says in one line how to get it."""
import os
import shutil
import subprocess
import sys
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ["--track", "easy", "--obs-size", "36", "--replay-size", "500", "--learning-starts", "100",
        "--eps-decay-steps", "200", "--max-episode-steps", "60", "--eval-every", "1000",
        "--threads", "1", "--total-steps", "150"]


@pytest.fixture
def no_compiled_heap(monkeypatch):
    """As after an install without a compiler: replay_ext._rank_heap cannot be imported."""
    for name in [name for name in sys.modules if name.startswith("replay_ext")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "replay_ext._rank_heap", None)  # `import` now fails


def test_prioritized_without_the_compiled_heap_is_one_line_and_exit_2(dqn, no_compiled_heap,
                                                                      tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        dqn.main([*TINY, "--prioritized", "--runs-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1, err
    assert "--prioritized: the compiled heap replay_ext._rank_heap is missing" in err
    assert "pip install -e . again" in err
    assert not any(tmp_path.iterdir()), "nothing was started"


def test_training_without_prioritized_needs_no_compiled_heap(dqn, no_compiled_heap, tmp_path):
    summary = dqn.main([*TINY, "--runs-dir", str(tmp_path), "--run-name", "uniform"])
    assert summary["step"] == 150 and not summary["interrupted"]


@pytest.mark.skipif(sys.platform == "win32", reason="CC and CXX name the compiler on Unix")
def test_setup_py_builds_without_a_compiler(tmp_path):
    """With CC and CXX a compiler that always fails, build_ext warns and succeeds, leaving no
    extension behind."""
    pytest.importorskip("pybind11")  # setup.py's build requirement (the test extra has it)
    for name in ("setup.py", "pyproject.toml", "README.md", "LICENSE", "MANIFEST.in"):
        shutil.copy(ROOT / name, tmp_path / name)
    shutil.copytree(ROOT / "replay_ext", tmp_path / "replay_ext",
                    ignore=shutil.ignore_patterns("*.so", "*.pyd", "__pycache__"))
    failing = shutil.which("false")
    env = {**os.environ, "CC": failing, "CXX": failing}
    result = subprocess.run([sys.executable, "setup.py", "build_ext", "--inplace"], cwd=tmp_path,
                            env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert 'building extension "replay_ext._rank_heap" failed' in result.stdout + result.stderr
    assert not list((tmp_path / "replay_ext").glob("_rank_heap*"))
