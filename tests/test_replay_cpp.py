"""Builds and runs the standalone C++ test of replay_ext/rank_heap.hpp (no Python involved)."""
import pathlib
import shutil
import subprocess

import pytest

REPLAY_EXT = pathlib.Path(__file__).resolve().parents[1] / "replay_ext"


@pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++")
def test_cpp_header_tests_pass(tmp_path):
    binary = tmp_path / "test_rank_heap"
    subprocess.run(
        ["g++", "-std=c++17", "-O1", "-Wall", "-Wextra", "-Werror", f"-I{REPLAY_EXT}",
         str(REPLAY_EXT / "test_rank_heap.cpp"), "-o", str(binary)],
        check=True,
    )
    result = subprocess.run([str(binary)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "all checks passed" in result.stdout
