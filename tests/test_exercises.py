"""The thirteen exercises, in their order (exercises/README.md); graded on your copy with
`pytest --impl exercises/my_copy.py` (one of them: `-k exercise_03`; a copy kept outside the
repository: `--impl=PATH`). Each takes every other exercise from the solutions (the `graded`
fixture), so one unfinished exercise never fails another's test."""
import pytest

import exercise_checks as checks

EXERCISES = ("dqn_target_eq3", "frame_stacking_at_episode_starts", "double_dqn_target_eq4",
             "td_error_eq6", "huber_loss", "paper_loss_eq5", "importance_weights",
             "beta_schedule", "epsilon_schedule", "learning_step", "n_step_returns_eq10",
             "large_margin_loss_eq12", "late_learning_rate_eq13")


@pytest.mark.parametrize("number", range(1, len(EXERCISES) + 1),
                         ids=[f"exercise_{n:02d}_{name}" for n, name in enumerate(EXERCISES, 1)])
def test_exercise(number, graded, reference):
    check = getattr(checks, f"check_{number}")
    check(graded(number), reference) if number == 10 else check(graded(number))
