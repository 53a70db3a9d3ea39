"""Builds the C++ extension replay_ext._rank_heap and lists the docs a wheel installs; everything
else is in pyproject.toml. The extension is optional: without a C++17 compiler the install still
succeeds, with a warning, and everything but --prioritized works (replay_ext/__init__.py)."""
import glob
import sys

from pybind11.setup_helpers import Pybind11Extension
from setuptools import setup

extra_compile_args = [] if sys.platform == "win32" else ["-Wall", "-Wextra", "-O3"]
DOCS = "share/doc/dqn-racer"  # under sys.prefix, with the repository's layout so links work

setup(
    ext_modules=[
        Pybind11Extension(
            "replay_ext._rank_heap",
            sources=["replay_ext/bindings.cpp"],
            depends=["replay_ext/rank_heap.hpp"],
            include_dirs=["replay_ext"],
            cxx_std=17,
            extra_compile_args=extra_compile_args,
            optional=True,
        )
    ],
    data_files=[
        (DOCS, ["README.md", "tutorial.md"]),
        (f"{DOCS}/exercises", sorted(glob.glob("exercises/*.md"))),
        (f"{DOCS}/docs", sorted(glob.glob("docs/*.png") + glob.glob("docs/*.gif"))),
        (f"{DOCS}/results", ["results/README.md", "results/archive.md",
                             *sorted(glob.glob("results/*.png"))]),
    ],
)
