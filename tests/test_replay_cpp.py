"""Builds and runs the standalone C++ test of replay_ext/rank_heap.hpp (no Python involved):
optimised with warnings as errors, and under AddressSanitizer + UndefinedBehaviorSanitizer.
It includes the exact comparison of the fast rank lookup (find_ranks) with std::lower_bound."""
import os
import pathlib
import shutil
import subprocess

import pytest

REPLAY_EXT = pathlib.Path(__file__).resolve().parents[1] / "replay_ext"
SANITIZERS = ["-g", "-fsanitize=address,undefined", "-fno-omit-frame-pointer"]


@pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++")
@pytest.mark.parametrize("flags", [["-O1"], SANITIZERS], ids=["O1", "asan-ubsan"])
def test_cpp_header_tests_pass(tmp_path, flags):
    binary = tmp_path / "test_rank_heap"
    subprocess.run(
        ["g++", "-std=c++17", *flags, "-Wall", "-Wextra", "-Werror", f"-I{REPLAY_EXT}",
         str(REPLAY_EXT / "test_rank_heap.cpp"), "-o", str(binary)],
        check=True,
    )
    # halt_on_error makes any UBSan report fail the run, not just print.
    env = dict(os.environ, UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1")
    result = subprocess.run([str(binary)], capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "all checks passed" in result.stdout
    assert "runtime error" not in result.stderr and "Sanitizer" not in result.stderr
