"""The README's commands work as written: every `python dqn_racer.py ...` line parses with the
script's own parser, the files a run is documented to write are the ones the script writes, and
the install and test commands are the ones CI (.ci/run) runs. Nothing is trained here."""
import pathlib
import re
import shlex

import pytest

import trainer_plumbing as plumbing

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
CI = (ROOT / ".ci" / "run").read_text()


def bash_lines():
    """The commands of the README's ```bash blocks, comments removed."""
    blocks = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    lines = [line.split("  #")[0].strip() for block in blocks for line in block.splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def trainer_commands():
    """`python dqn_racer.py ...` from the code blocks and from inline `code` in the text."""
    inline = re.findall(r"`(python dqn_racer\.py[^`]*)`", README)
    return [c for c in bash_lines() + inline if c.startswith("python dqn_racer.py")]


def test_readme_has_code_blocks_with_commands():
    assert any(line.startswith("pip install") for line in bash_lines())
    assert len(trainer_commands()) >= 4, trainer_commands()


def test_trainer_commands_parse_with_the_scripts_parser(dqn, capsys):
    parser = plumbing.build_parser(dqn.Args)
    bad = []
    for command in trainer_commands():
        argv = shlex.split(command)[2:]
        try:
            given = vars(parser.parse_args(argv))
        except SystemExit as exit:  # --help prints and exits 0; a bad flag exits 2
            if exit.code != 0:
                bad.append(command)
            continue
        dqn.Args(**given)  # every parsed flag is a setting of the run
    capsys.readouterr()
    assert not bad, f"README commands that dqn_racer.py's parser rejects: {bad}"


def test_documented_options_are_flags(dqn):
    # "--help lists every option of the paper as a flag (reward R1/R2, 3 or 9 actions, ...)"
    flags = plumbing.build_parser(dqn.Args)._option_string_actions
    for flag in ("--reward", "--action-set", "--obs-mode", "--history", "--double",
                 "--prioritized", "--loss", "--optimizer", "--learning-rate", "--track",
                 "--traffic", "--checkpoint-every", "--resume", "--eval", "--episodes", "--seed",
                 "--json", "--gif"):
        assert flag in flags, f"the README documents {flag}, which dqn_racer.py does not have"


def test_documented_run_files_are_the_ones_written(dqn):
    documented = set(re.findall(r"`([\w<>]+\.(?:json|csv|pt|npy))`", README))
    assert {"config.json", "metrics.csv", "last.pt", "best.pt", "resume.pt"} <= documented
    source = pathlib.Path(dqn.__file__).read_text() + pathlib.Path(plumbing.__file__).read_text()
    for name in documented - {"summary.json"}:
        written = name.replace("<N>", "{state.step}")
        assert f'"{name}"' in source or f'"{written}"' in source or f"{written}" in source, (
            f"the README says a run writes {name}, but dqn_racer.py never names it")


def test_documented_metrics_columns_are_written(dqn):
    row = re.search(r"`metrics\.csv` \| one row per episode: ([^|]+)\|", README).group(1)
    documented = [c.strip() for c in re.split(r",\s+", row)]  # "1,000" has no space
    column = {"step": "step", "episode reward": "episode_reward",
              "rolling reward over 1,000 steps": "rolling_reward", "mean Q": "mean_q",
              "loss": "loss", "ε": "epsilon", "turns completed": "turns_completed",
              "laps": "laps", "steps/s": "steps_per_second", "episode": "episode"}
    unknown = [c for c in documented if column.get(c) not in plumbing.METRICS]
    assert not unknown, f"README documents metrics.csv columns it does not write: {unknown}"


def test_files_the_readme_names_exist():
    pattern = r"`((?:sim|replay_ext|tests|bench|tools|docs)/[\w./]*|\w+\.(?:py|md))`"
    named = set(re.findall(pattern, README))
    assert "dqn_racer.py" in named
    missing = [p for p in named if not (ROOT / p).exists() and not (ROOT / "sim" / p).exists()]
    assert not missing, f"the README names files that do not exist: {missing}"


def pip_install_args(line):
    words = shlex.split(line)
    start = words.index("install") + 1
    return {w for w in words[start:] if w not in ("--quiet", "-q")}


def test_install_command_matches_ci():
    readme_install = [line for line in bash_lines() if line.startswith("pip install")]
    assert len(readme_install) == 1, readme_install
    # besides the README's install, CI adds the optional extras whose tests skip without them
    ci_installs = [line for line in CI.splitlines()
                   if re.match(r"python -m pip install", line) and "--upgrade pip" not in line
                   and "optional extras" not in line]
    ci_args = set().union(*(pip_install_args(line) for line in ci_installs))
    assert pip_install_args(readme_install[0]) == ci_args, (
        f"README installs {readme_install[0]!r}; .ci/run installs {ci_installs}")


def test_test_command_matches_ci():
    assert "pytest" in bash_lines(), "the README's test command is a plain `pytest`"
    ci_tests = [line for line in CI.splitlines() if re.match(r"python -m pytest", line)]
    assert ci_tests and all(set(shlex.split(line)[3:]) <= {"-q"} for line in ci_tests), (
        f".ci/run must run the whole suite as the README's `pytest` does: {ci_tests}")


def test_pinned_torch_is_explained():
    assert "torch==2.13.0" in " ".join(bash_lines()) and "`torch==2.13.0` is pinned" in README


@pytest.mark.parametrize("name", ["racer.pt", "racer_v4.pt", "racer_traffic.pt"])
def test_the_shipped_agents_load_and_drive(dqn, tmp_path, name):
    """The README's first commands after the install: checkpoints/racer.pt, racer_v4.pt and
    racer_traffic.pt, weights only, <= 8 MB each."""
    path = ROOT / "checkpoints" / name
    assert path.is_file(), f"checkpoints/{name} is shipped and the README drives it"
    assert path.stat().st_size <= 8 * 2**20, f"checkpoints/{name} must stay <= 8 MB"
    weights, config = plumbing.load_weights(str(path))
    assert set(weights) == set(dqn.make_network(config, dqn.torch.device("cpu")).state_dict())
    gif = tmp_path / "drive.gif"
    summary = dqn.main(["--eval", str(path), "--episodes", "1", "--eval-laps", "1",
                        "--gif", str(gif), "--gif-steps", "5", "--threads", "1"])
    assert summary["total"]["episodes"] == 1 and gif.stat().st_size > 0


# The docs as references: the README in a student's order, results/ within its size, every
# relative link and #anchor resolving, no dates where the text states what is true now.
DOCS = ["README.md", "results/README.md", "results/archive.md", "BENCHMARKS.md",
        "experiments/README.md", "CHANGELOG.md", "tutorial.md", "exercises/README.md"]


def headings(text):
    """The markdown headings outside code blocks."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    return re.findall(r"^#+ (.+)$", text, flags=re.M)


def github_anchor(heading):
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_readme_reads_in_a_students_order():
    order = ["Install and train", "How to read it", "The exercises and the lab",
             "Watch an agent drive", "Reference", "What a run produces", "Evaluate your own run",
             "The env in your own code", "Stable-Baselines3 as a peer", "Sweeps",
             "How long things take"]
    found = headings(README)
    missing = [name for name in order if name not in found]
    assert not missing, f"README.md lacks the sections {missing}"
    assert sorted(order, key=found.index) == order, f"README.md's sections out of order: {found}"


@pytest.mark.parametrize("name", ["README.md", "experiments/README.md", "results/README.md"])
def test_pages_that_state_what_is_true_now_carry_no_dates(name):
    dates = re.findall(r"\b20\d\d-\d\d-\d\d\b", (ROOT / name).read_text())
    assert not dates, f"{name} names dates {dates}: they belong in BENCHMARKS.md's column"


def test_the_results_page_is_at_most_5000_words():
    words = len((ROOT / "results" / "README.md").read_text().split())  # as wc -w counts
    assert words <= 5000, f"results/README.md has {words} words: move detail to archive.md"


def test_benchmarks_open_with_one_table_of_todays_figures():
    text = (ROOT / "BENCHMARKS.md").read_text()
    first = text.split("\n## ")[0]
    header = re.search(r"^\| (.+) \|$", first, flags=re.M).group(1)
    assert [cell.strip() for cell in header.split("|")] == [
        "what", "number", "peer", "command", "machine, date"]


@pytest.mark.parametrize("name", DOCS)
def test_relative_links_and_their_anchors_resolve(name):
    page = ROOT / name
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    bad = []
    for link in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://|mailto:", link):
            continue
        path, _, anchor = link.partition("#")
        target = (page.parent / path).resolve() if path else page
        if not target.exists():
            bad.append(f"{link}: no such file")
        elif anchor and target.suffix == ".md" and anchor not in {
                github_anchor(h) for h in headings(target.read_text())}:
            bad.append(f"{link}: no such section")
    assert not bad, f"{name}: {bad}"
