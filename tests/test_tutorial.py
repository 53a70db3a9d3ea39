"""tutorial.md and README.md stay true to the code: every function or class they cite exists,
every relative link and picture exists, every pytest command of the exercises selects tests,
every dqn_racer.py flag they name exists, and the tutorial's worked examples hold."""
import ast
import pathlib
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

import trainer_plumbing as plumbing
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
TUTORIAL = (ROOT / "tutorial.md").read_text()
README = (ROOT / "README.md").read_text()
PYTHON_SOURCES = [ROOT / "dqn_racer.py", ROOT / "trainer_plumbing.py", *sorted((ROOT / "sim").glob("*.py")),
                  *sorted((ROOT / "replay_ext").glob("*.py")), ROOT / "tools" / "make_starter.py",
                  ROOT / "tests" / "exercise_checks.py"]
CPP_SOURCES = sorted((ROOT / "replay_ext").glob("*.hpp")) + sorted(
    (ROOT / "replay_ext").glob("*.cpp"))
SPANS = re.findall(r"`([^`\n]+)`", TUTORIAL)
# the pytest options that tests/conftest.py adds
PYTEST_OPTIONS = {"--impl", "--bug"}


def defined_names():
    """Functions, classes and module-level names of the Python sources; C++ functions and
    classes of replay_ext; names bound with `def name(` in pybind11 (.def("name", ...))."""
    names = set()
    for path in PYTHON_SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, ast.alias):
                names.add(node.asname or node.name.split(".")[-1])
            elif isinstance(node, ast.Assign):
                names.update(t.id for t in node.targets if isinstance(t, ast.Name))
    for path in CPP_SOURCES:
        text = path.read_text()
        names.update(re.findall(r"\b(\w+)\s*\([^;{}]*\)\s*(?:const\s*)?\{", text))
        names.update(re.findall(r"\b(?:class|struct)\s+(\w+)", text))
        names.update(re.findall(r'\.def\(\s*"(\w+)"', text))
    return names


def words_in_sources():
    return set(re.findall(r"\w+", "".join(p.read_text() for p in PYTHON_SOURCES + CPP_SOURCES)))


def code_parts(span):
    """`a.b(...)` or `A::b` -> ["a", "b"]; None for spans that are not code names."""
    if re.search(r"\.(py|md|hpp|cpp|csv|json|pt|png|gif)$", span):
        return None  # a file name
    match = re.fullmatch(r"([A-Za-z_]\w*(?:(?:\.|::)[A-Za-z_]\w*)*)(\(.*\))?", span)
    return None if match is None else re.split(r"\.|::", match.group(1))


def test_every_cited_function_or_class_exists():
    defined, words = defined_names(), words_in_sources()
    missing = []
    for span in SPANS:
        parts = code_parts(span)
        if parts is None or parts[0] == "sim" and len(parts) > 1 and parts[1] in defined:
            continue
        called = span.endswith(")")
        looks_like_code = called or len(parts) > 1 or any(
            "_" in p or re.fullmatch(r"[A-Z]\w*[a-z]\w*[A-Z]\w*|[A-Z]{3,}", p) for p in parts)
        if not looks_like_code or parts[0].startswith("test_"):
            continue
        # a call must be a definition; any other code name must at least appear in the code
        pool = defined if called else words
        missing += [f"`{span}`: {p}" for p in parts if p not in pool]
    assert not missing, f"tutorial.md cites names the code does not define: {missing}"


def test_the_tutorial_cites_the_main_functions():
    # a guard that the span parsing above actually sees the tutorial's code names
    cited = {parts[0] for span in SPANS if (parts := code_parts(span))}
    assert {"q_learning_target", "double_dqn_target", "huber_loss", "linear_epsilon",
            "importance_weights", "QNetwork", "RankBasedHeap"} <= cited


def relative_links(text):
    links = re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", text)
    return [link for link in links if not re.match(r"[a-z]+://|#|mailto:", link)]


@pytest.mark.parametrize("name", ["tutorial.md", "README.md"])
def test_relative_links_and_images_exist(name):
    text = (ROOT / name).read_text()
    links = relative_links(text)
    assert links, f"{name}: no relative links found (the parser is broken)"
    missing = [link for link in links if not (ROOT / link.split("#")[0]).exists()]
    assert not missing, f"{name} links to files that do not exist: {missing}"


def github_anchor(heading):
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_tutorial_contents_anchors_match_headings():
    anchors = {github_anchor(h) for h in re.findall(r"^#+ (.+)$", TUTORIAL, flags=re.M)}
    wanted = re.findall(r"\]\(#([^)]+)\)", TUTORIAL)
    assert wanted and not [a for a in wanted if a not in anchors], (
        f"contents links without a heading: {[a for a in wanted if a not in anchors]}")


def cited_source_paths():
    paths = set()
    for span in SPANS:
        for token in span.split():
            # "../" paths lie outside the repository (the project's reference texts)
            if re.fullmatch(r"[\w./-]+\.(py|hpp|cpp|md)(::\S+)?", token) and "/" in token \
                    and not token.startswith("../"):
                paths.add(token.split("::")[0])
    return paths


def test_cited_source_files_exist():
    paths = cited_source_paths()
    assert "tests/test_dqn_math.py" in paths
    # my_*.py: the student's own copy, made by the tutorial's `cp` command
    missing = [p for p in paths if "*" not in p and not (ROOT / p).exists()
               and not (ROOT / "tests" / p).exists() and not p.rsplit("/")[-1].startswith("my_")]
    assert not missing, f"tutorial.md names files that do not exist: {missing}"


def pytest_commands():
    """The pytest commands of the tutorial (in backticks or in indented code lines)."""
    lines = [s for s in SPANS if s.startswith("pytest ")]
    lines += [line.strip() for line in TUTORIAL.splitlines() if line.startswith("    pytest ")
              or line.startswith("       pytest ")]
    return sorted(set(lines))


def parse_pytest_command(command):
    """(test files, -k expression or None, unknown options) of one pytest command line."""
    words = shlex.split(command)[1:]
    files, keyword, unknown = [], None, []
    i = 0
    while i < len(words):
        word = words[i]
        if word == "-k":
            keyword, i = words[i + 1], i + 2
            continue
        if word in PYTEST_OPTIONS:
            i += 2
            continue
        if word.startswith("-"):
            unknown.append(word)
        else:
            files.append(word)
        i += 1
    return files or ["tests"], keyword, unknown  # no files: pytest's testpaths, tests/


def keyword_matches(expression, node_id):
    """pytest's -k: case-insensitive substring match of each name against the test's names
    (its function name with parameters, its file), combined with and/or/not."""
    file_name, _, test_name = node_id.partition("::")
    names = [test_name.lower(), pathlib.Path(file_name).name.lower()]
    python = re.sub(r"[\w\[\]-]+", lambda m: m.group(0) if m.group(0) in ("and", "or", "not")
                    else str(any(m.group(0).lower() in n for n in names)), expression)
    return eval(python)  # only True/False/and/or/not/parentheses remain


@pytest.fixture(scope="module")
def collected_ids():
    """Node ids of every test file the tutorial names: one `pytest --collect-only` for all."""
    files = sorted({f for command in pytest_commands() for f in parse_pytest_command(command)[0]})
    expanded = sorted({str(p.relative_to(ROOT)) for f in files for p in ROOT.glob(f)
                       if p.is_file()})
    result = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", *expanded],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"collecting the tutorial's tests failed:\n{result.stdout}"
    return [line for line in result.stdout.splitlines() if "::" in line]


def test_every_exercise_command_selects_tests(collected_ids):
    commands = pytest_commands()
    assert len(commands) >= 10, f"the exercise list has too few pytest commands: {commands}"
    empty, bad_options = [], []
    for command in commands:
        files, keyword, unknown = parse_pytest_command(command)
        bad_options += [f"{command!r}: {u}" for u in unknown]
        paths = {str(p.relative_to(ROOT)) for f in files for p in ROOT.glob(f)}
        selected = [i for i in collected_ids
                    if any(i.split("::")[0] == p or i.startswith(p + "/") for p in paths)
                    and (keyword is None or keyword_matches(keyword, i))]
        if not paths or not selected:
            empty.append(command)
    assert not bad_options, f"options pytest does not know here: {bad_options}"
    assert not empty, f"these tutorial commands select no test: {empty}"


def test_tests_named_in_the_tutorial_exist(collected_ids):
    named = re.findall(r"`(?:(test_\w+\.py)::)?(test_\w+(?:\[[^\]]*\])?)`", TUTORIAL)
    assert named
    missing = [f"{f}::{t}" if f else t for f, t in named
               if not any(i.endswith(f"{f}::{t}" if f else f"::{t}") or
                          (not f and re.search(rf"::{re.escape(t)}\[", i)) for i in collected_ids)]
    assert not missing, f"tutorial.md names tests that do not exist: {missing}"


def test_dqn_racer_flags_named_in_the_tutorial_exist(dqn):
    known = set(plumbing.build_parser(dqn.Args)._option_string_actions) | PYTEST_OPTIONS
    flags = {flag for span in SPANS for flag in re.findall(r"(?<![\w-])--[a-z][\w-]*", span)}
    assert "--target-period" in flags
    assert not flags - known, f"tutorial.md names flags that do not exist: {sorted(flags - known)}"


def test_worked_examples(dqn):
    """The numbers of tutorial sections 2, 6 and 8."""
    from replay_ext import RankBasedHeap

    t = torch.tensor
    y = dqn.q_learning_target(t([0.5, 0.5]), t([0.0, 1.0]), 0.99, t([[1.0, 2.0, 0.5]] * 2))
    assert y.tolist() == pytest.approx([2.48, 0.5]), "section 2: y = 2.48, or 0.5 when terminated"
    y = dqn.double_dqn_target(t([0.0]), t([0.0]), 0.99, t([[1.0, 3.0, 2.0]]), t([[2.0, 0.5, 4.0]]))
    assert y.item() == pytest.approx(0.99 * 0.5), "section 6: online picks 1, target says 0.5"
    y = dqn.double_dqn_target(t([0.0]), t([0.0]), 0.99, t([[5.0, 0.0, 0.0]]),  # Q(s), the bug
                              t([[2.0, 0.5, 4.0]]))
    assert y.item() == pytest.approx(0.99 * 2.0), "section 6: the bug picks 0 and uses 2.0"
    heap = RankBasedHeap(8, alpha=0.7, batch_size=4, seed=0)
    for i in range(8):
        heap.add(i)
    assert heap.segment_boundaries().tolist() == [1, 1, 3, 5, 8], "section 8: N 8, k 4, alpha 0.7"
    assert dqn.importance_weights(np.array([1, 2, 4, 7]), 0.7, 0.5) == pytest.approx(
        [0.506, 0.645, 0.822, 1.000], abs=1e-3), "section 8: (r / 7)^0.35"


def test_projection_worked_example():
    """Tutorial section 13: on a flat straight at 480x360, the near edge of the segment 2,000
    units ahead of the camera projects to row 256 with a half width of 201 px, and the one at
    4,000 units to row 218 and 101 px; the horizon is row 180."""
    from sim.render import RoadArrays, project
    from sim.track import SEGMENT_LENGTH, make_track

    proj = project(RoadArrays(make_track("straight")), 0.0, 0.0, 480, 360)
    x, y, w = proj.screen[1:, 0]  # p1 (near edge) of the segments n = 0 .. D-1
    for distance, row, half_width in ((2000, 256, 201), (4000, 218, 101)):
        n = distance // SEGMENT_LENGTH
        assert (y[n], w[n], x[n]) == (row, half_width, 240), (
            f"segment {n} ({distance} units ahead) should project to row {row}, half width "
            f"{half_width}, centre 240; got row {y[n]}, half width {w[n]}, centre {x[n]}")
    # the last drawn segment, 59,800 units ahead: 180 + 0.839 * 1000 * 180 / 59800 = 182.5
    assert y[-1] == 183, "the far end of the road lies just below the horizon (row 180)"


def test_the_paper_settings_table_is_the_preset(dqn):
    """Section 11's table lists every setting --preset paper sets, with the paper's value and
    today's default, in the order of trainer_plumbing.PAPER_SETTINGS."""
    rows = re.findall(r"^\| (\d+) \| `--([\w-]+)` \| ([^|]+) \| ([^|]+) \|", TUTORIAL, re.M)
    defaults = dqn.Args()
    expected = [(str(number), name.replace("_", "-"), str(paper), str(getattr(defaults, name)))
                for number, (name, paper, _, _) in enumerate(plumbing.PAPER_SETTINGS, 1)]
    assert [tuple(cell.strip() for cell in row) for row in rows] == expected, (
        "tutorial section 11's table must match PAPER_SETTINGS and the Args defaults")
    anchors = {ROOT / "results" / "README.md": None, ROOT / "results" / "archive.md": None,
               ROOT / "tutorial.md": None}
    for path in anchors:
        anchors[path] = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
                         for h in re.findall(r"^#+ (.+)$", path.read_text(), re.M)}
    for _, _, _, evidence in plumbing.PAPER_SETTINGS:
        if "#" in evidence:
            file, anchor = evidence.split("#")
            assert anchor in anchors[ROOT / file], f"{evidence}: no such section"
