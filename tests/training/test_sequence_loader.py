"""The sequence loader aligns (a_{t-1}, o_t), never crosses episodes, pads short ones.

It runs on a synthetic Minari dataset written here, without MuJoCo.
"""

import gymnasium as gym
import numpy as np
import pytest
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage

from training.data import SequenceDataset

LENGTHS = (7, 3, 10)  # steps per episode; the second is shorter than the window


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """o_t = 100 * episode + t, a_t = t % 3 (Discrete(3)); the last episode hits its time
    limit, the others terminate."""
    return write_synthetic(tmp_path_factory.mktemp("synthetic"))


def write_synthetic(directory, offset: float = 0.0):
    import minari

    storage = MinariStorage.new(
        directory,
        gym.spaces.Box(-1e6, 1e6, (1,), np.float32),
        gym.spaces.Discrete(3),
        jpeg_encoding=False,
    )
    for episode, steps in enumerate(LENGTHS):
        t = np.arange(steps + 1, dtype=np.float32)
        storage.update_episodes(
            [
                EpisodeBuffer(
                    observations=(offset + 100 * episode + t)[:, None],
                    actions=np.arange(steps) % 3,
                    rewards=[0.0] * steps,
                    terminations=[False] * (steps - 1) + [episode < 2],
                    truncations=[False] * (steps - 1) + [episode == 2],
                )
            ]
        )
    storage.update_metadata(
        {"dataset_id": "testbed/synthetic-v0", "minari_version": minari.__version__}
    )
    return directory


def test_windows_are_aligned_and_stay_inside_episodes(synthetic, tmp_path):
    data = SequenceDataset(synthetic, 5, cache_root=tmp_path)
    # (8 - 5 + 1) + 1 padded + (11 - 5 + 1) windows
    assert len(data) == 4 + 1 + 7
    for item in (data[i] for i in range(len(data))):
        valid = item["mask"].numpy()
        observations = item["observations"][valid, 0].numpy()
        episode, start = divmod(int(observations[0]), 100)
        np.testing.assert_array_equal(
            observations, 100 * episode + start + np.arange(len(observations))
        )
        actions = item["actions"][valid].numpy()
        for k, t in enumerate(start + np.arange(len(observations))):
            expected = np.zeros(3, np.float32) if t == 0 else np.eye(3)[(t - 1) % 3]
            np.testing.assert_array_equal(actions[k], expected)


def test_short_episode_is_padded_and_masked(synthetic, tmp_path):
    data = SequenceDataset(synthetic, 5, cache_root=tmp_path, episodes=[1])
    assert len(data) == 1
    item = data[0]
    assert item["mask"].tolist() == [True] * 4 + [False]
    assert item["observations"][:4, 0].tolist() == [100, 101, 102, 103]
    assert item["actions"][0].abs().sum() == 0 and item["observations"][4, 0] == 0


def test_cache_is_built_once_and_keyed_by_fingerprint(synthetic, tmp_path):
    first = SequenceDataset(synthetic, 4, cache_root=tmp_path)
    built = (first.cache / "observations.npy").stat().st_mtime_ns
    second = SequenceDataset(synthetic, 2, cache_root=tmp_path)
    assert second.cache == first.cache
    assert (second.cache / "observations.npy").stat().st_mtime_ns == built
    assert len(list(tmp_path.iterdir())) == 1


def test_a_dataset_rewritten_with_the_same_metadata_is_decoded_again(tmp_path):
    """Regenerated after a change to a task, a dataset's metadata can be byte for byte the
    old one's: the cache must not serve the old frames."""
    import shutil

    directory = tmp_path / "data"
    write_synthetic(directory)
    old = SequenceDataset(directory, 2, cache_root=tmp_path / "cache")
    assert old[0]["observations"][0, 0] == 0
    shutil.rmtree(directory)
    write_synthetic(directory, offset=0.5)
    new = SequenceDataset(directory, 2, cache_root=tmp_path / "cache")
    assert new.fingerprint == old.fingerprint  # the metadata alone cannot tell them apart
    assert new[0]["observations"][0, 0] == 0.5


def test_bad_length_is_refused(synthetic, tmp_path):
    with pytest.raises(ValueError, match="sequence length must be a positive integer"):
        SequenceDataset(synthetic, 0, cache_root=tmp_path)


def test_terminated_episodes_can_be_held_at_their_goal(synthetic, tmp_path):
    """With ``absorbing`` steps a terminated episode's last observation repeats under random
    actions; an episode that ran out of time is not extended."""
    plain = SequenceDataset(synthetic, 5, cache_root=tmp_path)
    data = SequenceDataset(synthetic, 5, cache_root=tmp_path, absorbing=3)
    assert data.terminated.tolist() == [True, True, False]
    # (8 + 3 - 5 + 1) + (4 + 3 - 5 + 1) + (11 - 5 + 1) windows
    assert len(data) == 7 + 3 + 7
    last = [item for item in (data[i] for i in range(len(data)))
            if item["observations"][0, 0] == 6][0]  # episode 0's last window
    assert last["mask"].all()
    assert last["observations"][:, 0].tolist() == [6, 7, 7, 7, 7]
    np.testing.assert_array_equal(last["actions"][1], np.eye(3)[0])  # the recorded a_6
    held = last["actions"][2:].numpy()
    assert (held.sum(1) == 1).all() and (held.max(1) == 1).all()  # one-hot actions
    held = [item["actions"][1:][item["observations"][1:, 0] == item["observations"][:-1, 0]]
            for item in (data[i] for i in range(len(data)))]  # a repeated frame: held
    assert len({tuple(a.tolist()) for a in np.concatenate(held)}) == 3  # drawn, not fixed
    np.testing.assert_array_equal(data[6]["actions"], data[6]["actions"])  # seeded by index
    timed_out = [data[i]["observations"][-1, 0] for i in range(len(data))]
    assert max(timed_out) == 210 and timed_out.count(210) == 1
    assert len(plain) == 4 + 1 + 7
    with pytest.raises(ValueError, match="absorbing must be a number of steps >= 0"):
        SequenceDataset(synthetic, 5, cache_root=tmp_path, absorbing=-1)


def test_a_goal_held_longer_than_the_window_gives_windows_wholly_at_the_goal(synthetic, tmp_path):
    data = SequenceDataset(synthetic, 5, cache_root=tmp_path, absorbing=8, episodes=[1])
    assert len(data) == 4 + 8 - 5 + 1
    windows = [data[i]["observations"][:, 0].tolist() for i in range(len(data))]
    assert windows[0] == [100, 101, 102, 103, 103]
    assert windows[3:] == [[103] * 5] * 5  # starting at or after the last frame: all held
