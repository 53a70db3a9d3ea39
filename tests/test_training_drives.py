"""Training you can watch: every greedy evaluation leaves drives/step_<N>.gif, the drive of the
current weights from the evaluation's first diverse start with the Q-values drawn, and the drives
change nothing the run writes; with --tensorboard also images and the settings as hparams."""
import csv

import pytest
from PIL import Image

import trainer_plumbing as plumbing

TINY = ["--track", "easy", "--obs-size", "36", "--replay-size", "500", "--learning-starts",
        "100", "--eps-decay-steps", "200", "--max-episode-steps", "60", "--eval-every", "100",
        "--episodes", "2", "--eval-laps", "1", "--threads", "1", "--total-steps", "300"]


def rows(path, leave_out=("steps_per_second",)):
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in leave_out} for row in csv.DictReader(f)]


def test_every_evaluation_leaves_a_drive_and_the_drives_change_nothing(dqn, tmp_path,
                                                                        monkeypatch):
    dqn.main([*TINY, "--runs-dir", str(tmp_path), "--run-name", "drives"])
    run = tmp_path / "drives"
    gifs = sorted(path.name for path in (run / "drives").iterdir())
    assert gifs == ["step_200.gif", "step_300.gif"], "one drive per evaluation (steps 200, 300)"
    for name in gifs:
        with Image.open(run / "drives" / name) as gif:
            assert gif.size == (480, 360) and 1 <= gif.n_frames <= plumbing.DRIVE_STEPS, (
                f"{name}: a short drive of at most {plumbing.DRIVE_STEPS} frames, whatever "
                f"--gif-steps, got {gif.n_frames}")

    monkeypatch.setattr(plumbing.RunFolder, "write_drive", lambda self, evaluate, step: None)
    dqn.main([*TINY, "--runs-dir", str(tmp_path), "--run-name", "no_drives"])
    plain = tmp_path / "no_drives"
    assert not (plain / "drives").exists()
    for name in ("metrics.csv", "evaluations.csv"):
        assert rows(run / name) == rows(plain / name), f"the drives changed {name}"


def test_tensorboard_gets_each_drive_as_images_and_the_settings_as_hparams(dqn, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    dqn.main([*TINY, "--tensorboard", "--runs-dir", str(tmp_path), "--run-name", "tb"])
    events = EventAccumulator(str(next((tmp_path / "tb").glob("events.out.tfevents.*"))),
                              size_guidance={"images": 0})
    events.Reload()
    for name in ("mean_turns_completed", "episodes_with_a_lap", "laps", "crashes"):
        steps = [event.step for event in events.Scalars(f"eval/{name}")]
        assert steps == [200, 300], f"eval/{name} must be logged at every greedy evaluation"
    drives = events.Images("eval/drive")
    assert sorted({image.step for image in drives}) == [200, 300], "each evaluation's drive"
    # up to 16 frames of 480 x 360 in TensorBoard's grid of 8 columns
    assert all(image.width % 480 == 0 and image.height % 360 == 0 for image in drives)
    content = events.PluginTagToContent("hparams")
    assert "_hparams_/experiment" in content and "_hparams_/session_start_info" in content
    session = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/session_start_info"]).session_start_info
    assert session.hparams["learning_rate"].number_value == pytest.approx(1e-4)
    assert session.hparams["track"].string_value == "easy"
    assert session.hparams["total_steps"].number_value == 300
    metrics = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/experiment"]).experiment.metric_infos
    assert "eval/diverse_laps_driven" in {metric.name.tag for metric in metrics}
