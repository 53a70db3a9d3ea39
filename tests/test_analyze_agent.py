"""experiments/analyze_agent.py: action shares, saliency maps and t-SNE thumbnails by known
answers, and the four outputs of a run on a checkpoint trained here for 200 steps. Also: the
commands of experiments/README.md parse, and every run they plot or analyze is trained there."""
import json
import pathlib
import re
import shlex
import sys

import numpy as np
import pytest

import trainer_plumbing as plumbing
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import analyze_agent  # noqa: E402


def test_action_shares():
    shares = analyze_agent.action_shares([0, 1, 1, 2], 3)
    assert shares.tolist() == [0.25, 0.5, 0.25]
    assert analyze_agent.action_shares([8, 8], 9).tolist() == [0] * 8 + [1], (
        "actions never chosen get a share of 0")
    with pytest.raises(ValueError, match="no actions"):
        analyze_agent.action_shares([], 3)
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        analyze_agent.action_shares([0, 3], 3)


def wire(q_net, channel, cell, offset, unit):
    """Connect one input pixel to hidden unit `unit` of a zeroed 36x36 QNetwork and nothing else.

    conv1 (8x8, stride 4) output cell (i, j) reads pixels 4i.., 4j..: filter `unit` looks at
    `offset` inside that window; conv2 (4x4/2) output (0, 0) reads conv1 cells (0..3, 0..3) and
    conv3 (3x3) reads conv2 (0, 0) at its own (0, 0): so the pixel is
    (4 cell[0] + offset[0], 4 cell[1] + offset[1]) and reaches feature `unit` with gain 1."""
    conv1, conv2, conv3 = q_net.features[0], q_net.features[2], q_net.features[4]
    conv1.weight[unit, channel, offset[0], offset[1]] = 1.0
    conv2.weight[unit, unit, cell[0], cell[1]] = 1.0
    conv3.weight[unit, unit, 0, 0] = 1.0
    q_net.head[0].weight[unit, unit] = 1.0


def test_saliency_map_of_a_network_that_reads_two_pixels(dqn):
    q_net = dqn.QNetwork(3, 2, 36)
    with torch.no_grad():
        for p in q_net.parameters():
            p.zero_()
        wire(q_net, channel=0, cell=(1, 2), offset=(1, 1), unit=0)   # pixel (5, 9), red
        wire(q_net, channel=2, cell=(3, 0), offset=(6, 3), unit=1)   # pixel (18, 3), blue
        wire(q_net, channel=1, cell=(3, 0), offset=(6, 3), unit=2)   # pixel (18, 3), green
        out = q_net.head[2]
        out.weight[0, :3] = torch.tensor([1.0, -2.0, 1.0])  # Q0 = red - 2 blue + green + 50
        out.bias[0] = 50.0
        out.weight[1, 0], out.bias[1] = 3.0, -50.0                         # Q1 = 3 p1 - 50
    state = np.full((36, 36, 3), 100, np.uint8)  # positive inputs keep the ReLUs open
    expected = np.zeros((36, 36))
    expected[18, 3] = 1.0   # max(|-2|, |1|) / 255 over blue and green: normalised to 1
    expected[5, 9] = 0.5    # 1/255 (a sum over channels would give 1/3, no abs 1)
    got = analyze_agent.saliency_map(q_net, state)
    assert got.shape == (36, 36)
    np.testing.assert_allclose(got, expected, atol=1e-6, err_msg=(
        "the map is |dQ(s, greedy a)/ds| (a = 0 here, Q1 would mark only (5, 9)), the max over "
        "channels, divided by its maximum"))
    assert (state == 100).all(), "the state is left as it was"


def test_saliency_map_of_a_constant_network_is_zero(dqn):
    q_net = dqn.QNetwork(1, 3, 36)
    with torch.no_grad():
        q_net.head[2].weight.zero_()
    got = analyze_agent.saliency_map(q_net, np.zeros((36, 36, 1), np.uint8))
    assert np.array_equal(got, np.zeros((36, 36))), "no gradient: zeros, not NaN"


def test_recording_policy_records_the_greedy_step_and_the_hidden_layer(dqn):
    torch.manual_seed(0)
    q_net = dqn.QNetwork(3, 3, 36)
    recording = analyze_agent.Recording()
    policy = analyze_agent.recording_policy(q_net, torch.device("cpu"), recording)
    state = np.random.default_rng(0).integers(0, 256, (36, 36, 3), dtype=np.uint8)
    action, qs = policy(state, None)
    analyze_agent.saliency_map(q_net, state)  # later forward passes must not be recorded
    with torch.no_grad():
        x = torch.from_numpy(state).permute(2, 0, 1).unsqueeze(0).float() / 255
        hidden = q_net.head[1](q_net.head[0](q_net.features(x)))[0].numpy()
        expected_qs = q_net.head[2](torch.from_numpy(hidden)).numpy()
    np.testing.assert_allclose(qs, expected_qs, rtol=1e-5)
    assert action == int(expected_qs.argmax())
    assert len(recording.hidden) == 1 and recording.hidden[0].shape == (512,)
    # float32 sums in another order differ by ~1e-8: a small activation needs the atol
    np.testing.assert_allclose(recording.hidden[0], hidden, rtol=1e-5, atol=1e-6)
    assert recording.actions == [action] and recording.states[0] is state


def test_thumbnails_are_the_extreme_points():
    points = [[0, 0], [5, 0], [0, 5], [-5, 0], [0, -5], [1, 1]]
    assert analyze_agent.pick_thumbnail_indices(points, 4) == [1, 2, 3, 4], (
        "+x, +y, -x, -y in that order")
    assert analyze_agent.pick_thumbnail_indices([[10, 10], [0, 0], [1, 1]], 2) == [0, 1]
    assert sorted(analyze_agent.pick_thumbnail_indices([[10, 10], [0, 0], [1, 1]], 5)) == [
        0, 1, 2], "distinct points, at most as many as there are"
    with pytest.raises(ValueError, match=r"\(n, 2\)"):
        analyze_agent.pick_thumbnail_indices(np.zeros((3, 3)), 2)


def test_subsample_and_evenly_spaced():
    assert analyze_agent.subsample(5, 10, seed=0).tolist() == [0, 1, 2, 3, 4]
    sample = analyze_agent.subsample(100, 10, seed=3)
    assert len(set(sample)) == 10 and sample.tolist() == sorted(sample) and sample.max() < 100
    assert sample.tolist() == analyze_agent.subsample(100, 10, seed=3).tolist(), "seeded"
    assert analyze_agent.evenly_spaced(11, 4).tolist() == [0, 3, 7, 10]
    assert analyze_agent.evenly_spaced(2, 4).tolist() == [0, 1]


def test_analysis_of_a_tiny_checkpoint(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    pytest.importorskip("sklearn")
    analyze_agent.dqn_racer.main([
        "--total-steps", "200", "--learning-starts", "100", "--replay-size", "400",
        "--obs-size", "36", "--track", "easy", "--runs-dir", str(tmp_path), "--run-name", "t",
        "--threads", "1"])
    out = tmp_path / "figures" / "t"
    analysis = analyze_agent.main([  # dqn_racer flags and the analysis' mix in any order
        "--threads", "1", str(tmp_path / "t" / "last.pt"), "--out", str(out), "--max-points",
        "5", "--episodes", "2", "--track", "easy", "--max-episode-steps", "30"])
    for suffix in ("_actions.png", "_tsne.png", "_saliency.png"):
        assert (tmp_path / "figures" / f"t{suffix}").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((tmp_path / "figures" / "t_analysis.json").read_text())
    assert saved == json.loads(json.dumps(analysis))
    assert list(saved["action_shares"]) == ["left+faster", "right+faster", "faster"]
    assert sum(saved["action_shares"].values()) == pytest.approx(1.0)
    steps = [e["steps"] for e in saved["evaluation"]["episodes"]]
    assert saved["states"] == sum(steps), "one recorded state per step driven"
    assert saved["tsne_states"] == min(5, saved["states"])
    assert saved["saliency_steps"][0] == 0 and saved["saliency_steps"][-1] == steps[0] - 1


def test_bad_options_name_the_problem(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit:
        analyze_agent.main([str(tmp_path / "none.pt"), "--out", str(tmp_path / "x")])
    assert exit.value.code == 2 and "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        analyze_agent.main([str(tmp_path / "none.pt"), "--out", "x", "--max-points", "0"])
    assert "--max-points must be >= 5, got 0" in capsys.readouterr().err


def test_experiments_readme_commands_parse_and_use_trained_runs(dqn):
    text = (ROOT / "experiments" / "README.md").read_text()
    code = "\n".join(re.findall(r"```bash\n(.*?)```", text, flags=re.S))
    commands = [shlex.split(c.replace("$seed", "1")) for c in re.findall(r"python [^;\n]+", code)]
    assert len(commands) > 20
    trained = set()
    for argv in commands:
        assert (ROOT / argv[1]).is_file(), f"no script {argv[1]}"
        if argv[1] == "dqn_racer.py":
            args = dqn.Args(**vars(plumbing.build_parser(dqn.Args).parse_args(argv[2:])))
            plumbing.validate(args)
            if not args.eval:
                trained.add(args.run_name)
    assert {f"{name}_s1" for name in ("base", "fig6_r1", "fig6_r2", "lr_1e-3", "lr_1e-5",
                                      "naive", "ddqn_per", "rmsprop", "adam", "adagrad",
                                      "gray_h1", "gray_h4", "default")} == trained
    used = re.findall(r"runs/([\w.-]+?)(?:_s\*|_s1/best\.pt)", code.replace("$seed", "1"))
    assert len(used) > 20 and {f"{name}_s1" for name in used} <= trained, (
        "the plots, analyses and evaluations read runs that the page trains")
