"""The ten exercises, in the order of the tutorial; graded on your copy with
`pytest --impl exercises/my_copy.py`. Each test takes every other exercise from the solutions
(the `graded` fixture), so one unfinished exercise never fails another's test."""
import exercise_checks as checks


def test_exercise_01_dqn_target_eq3(graded):
    checks.check_1(graded(1))


def test_exercise_02_frame_stacking_at_episode_starts(graded):
    checks.check_2(graded(2))


def test_exercise_03_double_dqn_target_eq4(graded):
    checks.check_3(graded(3))


def test_exercise_04_td_error_eq6(graded):
    checks.check_4(graded(4))


def test_exercise_05_huber_loss(graded):
    checks.check_5(graded(5))


def test_exercise_06_paper_loss_eq5(graded):
    checks.check_6(graded(6))


def test_exercise_07_importance_weights(graded):
    checks.check_7(graded(7))


def test_exercise_08_beta_schedule(graded):
    checks.check_8(graded(8))


def test_exercise_09_epsilon_schedule(graded):
    checks.check_9(graded(9))


def test_exercise_10_learning_step(graded, reference):
    checks.check_10(graded(10), reference)
