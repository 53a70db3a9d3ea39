"""Train dqn_racer.py with one of the original project's silent bugs switched back on.

    python tools/silent_bug_lab.py --bug paper-loss -- --total-steps 30000 --run-name lab_paper_loss
    python dqn_racer.py --total-steps 30000 --run-name lab_correct        # the same without it

Everything after `--` goes to dqn_racer.py unchanged; compare the two runs' metrics.csv. The bug
is applied by the same BUGS entry that `pytest --bug NAME` uses (tests/silent_bugs.py), so the
run carries exactly the bug the tests were shown to catch. tutorial.md section 14 has the lab.
"""
import argparse
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import dqn_racer  # noqa: E402
from silent_bugs import BUGS, apply_bug  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bug", required=True, choices=list(BUGS), help="the bug to switch on")
    parser.add_argument("trainer_args", nargs=argparse.REMAINDER,
                        help="-- then the flags of dqn_racer.py")
    args = parser.parse_args(argv)
    trainer_args = args.trainer_args[1:] if args.trainer_args[:1] == ["--"] else args.trainer_args
    apply_bug(dqn_racer, args.bug)
    print(f"silent-bug lab: training with the bug {args.bug!r} switched on")
    return dqn_racer.main(trainer_args)


if __name__ == "__main__":
    main()
