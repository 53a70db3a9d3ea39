"""The replay buffers of dqn_racer.py against a slow, obvious reference that keeps every
transition whole: same (s, a, r, s', terminated) across episode boundaries and ring wrap-around,
with history 1 and 4; and prioritized replay's weights and priority updates."""
import numpy as np
import pytest

FRAME_SHAPE = (1, 1, 2)  # two bytes per frame encode the frame's number k


def frame(k):
    return np.array([k % 251, k // 251], dtype=np.uint8).reshape(FRAME_SHAPE)


def number(frame_pixels):
    return int(frame_pixels[..., 0].item()) + 251 * int(frame_pixels[..., 1].item())


def stack(frames, history):
    """The state ending at the last of `frames` (one episode), the first frame repeated."""
    padded = [frames[0]] * history + frames
    return np.concatenate(padded[-history:], axis=-1)


class Reference:
    """Keeps whole transitions: k -> (s, a, r, s', terminated, oldest frame number needed)."""

    def __init__(self, history):
        self.history, self.transitions, self.episode = history, {}, []

    def start(self, k):
        self.episode, self.episode_first = [frame(k)], k

    def step(self, k, action, reward, terminated):
        s = stack(self.episode, self.history)
        self.episode.append(frame(k))
        s_next = stack(self.episode, self.history)
        oldest_needed = max(self.episode_first, k - self.history)
        self.transitions[k] = (s, action, reward, s_next, float(terminated), oldest_needed)


def play(replay, reference, n_frames, rng, on_add=None):
    """Episodes of random length (some of one step, some truncated) into both buffers."""
    k = 0
    while k < n_frames:
        replay.add(frame(k), 0, 0.0, False, episode_start=True)
        reference.start(k)
        k += 1
        length = int(rng.choice([1, 2, 3, 7, 12]))
        for i in range(length):
            if k >= n_frames:
                break
            terminated = i == length - 1 and rng.random() < 0.7  # otherwise truncated
            action, reward = int(rng.integers(9)), float(rng.normal())
            replay.add(frame(k), action, reward, terminated, episode_start=False)
            reference.step(k, action, reward, terminated)
            k += 1
            if on_add is not None:
                on_add(k)
    return k


def valid_numbers(reference, n_added, capacity):
    oldest = max(0, n_added - capacity)
    return {k for k, t in reference.transitions.items() if k < n_added and t[5] >= oldest}


def check_batch(batch, reference, n_added, capacity, history):
    valid = valid_numbers(reference, n_added, capacity)
    channels = FRAME_SHAPE[-1]
    seen = set()
    for j in range(len(batch.actions)):
        k = number(batch.next_states[j][..., -channels:])
        assert k in valid, (f"sampled the transition ending at frame {k}, but it is an episode "
                            f"start or some of its frames were overwritten by the ring buffer")
        s, a, r, s_next, term, _ = reference.transitions[k]
        assert batch.ids[j] == k % capacity, "ids must be the ring slot of the transition"
        assert np.array_equal(batch.states[j], s), (
            f"s of the transition ending at frame {k} is wrong (history {history}): frames "
            f"before the episode's first frame must repeat that first frame")
        assert np.array_equal(batch.next_states[j], s_next), f"s' at frame {k} is wrong"
        assert batch.actions[j] == a and batch.rewards[j] == pytest.approx(r), (
            "the action and reward of a transition are the ones stored with its s' frame")
        assert batch.terminated[j] == term, "terminated must be the flag stored with s'"
        seen.add(k)
    return seen, valid


@pytest.mark.parametrize("history", [1, 4])
def test_uniform_replay_matches_reference_with_wraparound(dqn, history):
    capacity = 23
    replay = dqn.UniformReplay(capacity, FRAME_SHAPE, history, seed=0)
    reference = Reference(history)
    seen_all, valid_all = set(), set()

    def sample_now(n_added):
        if n_added > 30:  # the first transitions exist; include the times the ring wraps
            seen, valid = check_batch(replay.sample(32), reference, n_added, capacity, history)
            seen_all.update(seen)
            valid_all.update(valid)

    n = play(replay, reference, 300, np.random.default_rng(history), on_add=sample_now)
    assert len(replay) == capacity and replay.num_added == n, (
        "a full ring holds `capacity` frames; num_added counts every frame ever written")
    # With many samples at the end every still-complete transition must show up.
    seen = set()
    for _ in range(60):
        seen |= check_batch(replay.sample(32), reference, n, capacity, history)[0]
    assert seen == valid_numbers(reference, n, capacity), (
        "uniform sampling must be able to return every complete transition in the buffer")


@pytest.mark.parametrize("history", [1, 4])
def test_frame_stack_equals_replayed_next_state(dqn, history):
    """The state the agent acts on is the state the replay rebuilds later."""
    replay = dqn.UniformReplay(100, FRAME_SHAPE, history, seed=0)
    frames = dqn.FrameStack(history)
    frames.reset(frame(0))
    replay.add(frame(0), 0, 0.0, False, episode_start=True)
    for k in range(1, 4):
        frames.push(frame(k))
        replay.add(frame(k), 1, 0.0, False, episode_start=False)
    replay.add(frame(4), 0, 0.0, False, episode_start=True)  # a new episode ...
    replay.add(frame(5), 1, 0.0, False, episode_start=False)  # ... of one step so far
    frames.reset(frame(4))
    frames.push(frame(5))
    batch = replay.sample(64)
    newest = [j for j in range(64) if number(batch.next_states[j][..., -2:]) == 5]
    assert newest, "the newest transition should be sampled among 64 draws from 4"
    assert np.array_equal(batch.next_states[newest[0]], frames.state()), (
        "FrameStack.state() must equal the replay's s' for the same moment")


def test_replay_stores_each_frame_once_and_300k_rgb_fits(dqn):
    replay = dqn.UniformReplay(1000, (84, 84, 3), 1, seed=0)
    per_transition = sum(getattr(replay, name).nbytes for name in
                         ("frames", "actions", "rewards", "terminated", "episode_start")) / 1000
    assert replay.frames.shape == (1000, 84, 84, 3) and replay.frames.dtype == np.uint8, (
        "the replay must store ONE uint8 H x W x C frame per transition (no next_obs copy)")
    assert per_transition * 300_000 < 7e9, "a 300,000-transition RGB replay must fit in 7 GB"


def test_replay_refuses_to_sample_without_transitions(dqn):
    replay = dqn.UniformReplay(10, FRAME_SHAPE, 1, seed=0)
    replay.add(frame(0), 0, 0.0, False, episode_start=True)
    with pytest.raises(RuntimeError, match="learning-starts"):
        replay.sample(4)


@pytest.mark.parametrize("history", [1, 4])
def test_prioritized_replay_samples_only_complete_transitions(dqn, history):
    capacity = 40
    replay = dqn.PrioritizedReplay(capacity, FRAME_SHAPE, history, seed=0, alpha=0.7,
                                   batch_size=8)
    reference = Reference(history)
    rng = np.random.default_rng(5)

    def sample_and_update(n_added):
        if n_added > 60:
            batch = replay.sample(8, beta=0.5)
            check_batch(batch, reference, n_added, capacity, history)
            assert batch.weights.max() == pytest.approx(1.0), (
                "importance weights are normalised so the largest in a batch is 1")
            assert np.all((batch.weights > 0) & (batch.weights <= 1.0)), (
                "importance weights lie in (0, 1]")
            replay.update_priorities(batch.ids, np.abs(rng.normal(size=8)))

    play(replay, reference, 400, rng, on_add=sample_and_update)


def test_prioritized_replay_prefers_large_td_errors(dqn):
    capacity = 64
    replay = dqn.PrioritizedReplay(capacity, FRAME_SHAPE, 1, seed=0, alpha=0.7, batch_size=8)
    replay.add(frame(0), 0, 0.0, False, episode_start=True)
    for k in range(1, capacity):
        replay.add(frame(k), 0, 0.0, False, episode_start=False)
    slots = np.arange(1, capacity)
    replay.update_priorities(slots, np.full(capacity - 1, 0.01))
    replay.update_priorities(np.array([17]), np.abs(np.array([-50.0])))  # |TD error| is the priority
    replay.heap.sort()
    counts = np.zeros(capacity)
    for _ in range(200):
        batch = replay.sample(8, beta=1.0)
        np.add.at(counts, batch.ids, 1)
        if 17 in batch.ids:
            assert batch.weights[batch.ids == 17].max() == batch.weights.min(), (
                "the most often replayed transition gets the smallest importance weight")
    assert counts[17] >= 0.8 * 200, (
        "the largest |TD error| has rank 1: the first rank segment draws it almost every time")
    assert counts[17] > 5 * counts[np.arange(capacity) != 17].mean(), (
        "a transition with a large |TD error| must be replayed far more often than the rest")
    assert counts[0] == 0, "slot 0 holds an episode's first frame: it is not a transition"


class NStepReference(Reference):
    """Also keeps each frame's reward, terminated flag and episode, to build n-step targets."""

    def __init__(self, history):
        super().__init__(history)
        self.steps, self.episode_frames = {}, {}

    def start(self, k):
        super().start(k)
        self.episode_frames[k] = self.current = [k]

    def step(self, k, action, reward, terminated):
        super().step(k, action, reward, terminated)
        self.steps[k] = (reward, terminated, self.current)
        self.current.append(k)

    def expected(self, k, n, gamma, n_added):
        """(return, discount, terminated, s' frames) by walking the episode one step at a time."""
        total, j = 0.0, 0
        frames = self.steps[k][2]
        while True:
            reward, terminated, _ = self.steps[k + j]
            total += gamma ** j * reward
            if terminated:
                return total, None, 1.0, None
            at_end = k + j == frames[-1] or k + j == n_added - 1  # truncated, or the newest
            if at_end or j == n - 1:
                reached = frames[:frames.index(k + j) + 1]
                return total, gamma ** (j + 1), 0.0, stack([frame(f) for f in reached],
                                                           self.history)
            j += 1


@pytest.mark.parametrize("history, n", [(1, 3), (4, 3), (4, 5), (1, 1)])
def test_n_step_targets_match_a_step_by_step_walk(dqn, history, n):
    """Eq. (10) from the ring: the sum stops at a crash (no bootstrap) or at a time limit or the
    newest frame (bootstrap from the state reached), with the ring wrapping and history 4."""
    capacity, gamma = 29, 0.9
    replay = dqn.UniformReplay(capacity, FRAME_SHAPE, history, seed=0, n_step=n, gamma=gamma)
    reference = NStepReference(history)
    cases = set()

    def sample_now(n_added):
        if n_added <= 35:
            return
        batch = replay.sample(16)
        for j in range(16):
            k = number(batch.states[j][..., -FRAME_SHAPE[-1]:]) + 1
            total, discount, terminated, s_next = reference.expected(k, n, gamma, n_added)
            where = f"the transition ending at frame {k} with n = {n} (history {history})"
            assert batch.rewards[j] == pytest.approx(total, abs=1e-5), (
                f"{where}: the n-step return must be sum_j gamma^j r_(t+j), stopped at a crash, "
                f"a time limit or the newest frame")
            assert batch.terminated[j] == terminated, (
                f"{where}: terminated must be 1 exactly when a crash ends the window")
            if not terminated:
                assert gamma ** batch.steps[j] == pytest.approx(discount), (
                    f"{where}: the bootstrap comes after m summed rewards (discount gamma^m)")
                assert np.array_equal(batch.next_states[j], s_next), (
                    f"{where}: the bootstrap state must be the state reached after m steps")
            cases.add("crash" if terminated else "full" if discount == pytest.approx(gamma ** n)
                      else "cut")
        assert replay.num_added == n_added

    play(replay, reference, 400, np.random.default_rng(history + n), on_add=sample_now)
    expected = {"crash", "full", "cut"} if n > 1 else {"crash", "full"}
    assert cases >= expected, f"the samples must include every kind of window, saw {cases}"


def test_n_step_returns_known_answers(dqn):
    """Hand-computed eq. (10) with gamma 0.5 on three steps of rewards 1, 2, 4."""
    r = np.array([[1.0, 2.0, 4.0]] * 4, np.float32)
    terminated = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0]], np.float32)
    last = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0]], bool)
    returns, done, steps = dqn.n_step_returns(r, terminated, last, 0.5)
    assert returns.tolist() == [1 + 0.5 * 2 + 0.25 * 4, 1 + 0.5 * 2, 1.0, 1.0], (
        "full window 3; a crash at the second step stops the sum there; a time limit at the "
        "first step leaves only r_t; a crash at the first step too")
    assert steps.tolist() == [3, 2, 1, 1] and done.tolist() == [0, 1, 0, 1]
    one = dqn.n_step_returns(r[:, :1], terminated[:, :1], last[:, :1], 0.99)
    assert one[0].tolist() == [1.0] * 4 and one[2].tolist() == [1] * 4, (
        "n = 1 is the one-step target of eqs. (3) and (4): r, then the next state")
