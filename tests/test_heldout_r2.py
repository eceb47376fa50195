"""Issue 3: a few hundred CPU steps drive the head's held-out R² above 0; `--shuffle-targets` stays at or below 0.

The fixture makes the future predictable from the observation and the action: the square in the middle of the
frame brightens ("move the square up", even episodes) or dims ("down", odd ones) linearly over the episode, the
state is the square's (column, row, brightness) and the action its next one, so the action latents z_t have to
know which way the square goes. Every episode has its own background colour, so the two held-out episodes are
scenes the head never saw. The targets are patch dynamics of the tiny random SigLIP, horizon 3.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TINY_POLICY, WRIST, precompute

from phrvla import tiny
from phrvla.train import TrainConfig, train

SPEC = tiny.SyntheticSpec(episode_lengths=[10] * 8, cameras={WRIST: (48, 48)}, motion="fade", signals="square")
HELD_OUT = 2
# the debug SmolVLA with SmolVLA's head width (the tiny policy's own default, 16, reaches 0.27; docs/method.md)
# and a learning rate for a 300-step run
POLICY = TINY_POLICY + (("head_width", 128), ("head_num_heads", 4), ("optimizer_lr", 3e-3))
STEPS = 300
REAL_MIN_R2 = 0.2  # measured 0.414 (shuffled: -0.027, against the mean -0.037); see docs/method.md


@pytest.fixture(scope="module")
def fade_store(tmp_path_factory, siglip_dir):
    root = tmp_path_factory.mktemp("data") / "fade"
    tiny.make_dataset(root, repo_id="phrvla/fade", spec=SPEC)
    store = tmp_path_factory.mktemp("stores") / "fade.zarr"
    rc = precompute("--dataset", "phrvla/fade", "--root", root, "--encoder", "siglip", "--encoder-path", siglip_dir,
                    "--out", store)  # fmt: skip
    assert rc == 0
    return store


def test_the_fixture_holds_out_unseen_backgrounds_and_the_action_moves_the_square():
    hw = SPEC.cameras[WRIST]
    backgrounds = [tuple(tiny.synthetic_frame(SPEC, 0, e, 0, hw)[0, 0]) for e in range(len(SPEC.episode_lengths))]
    assert not set(backgrounds[-HELD_OUT:]) & set(backgrounds[:-HELD_OUT])
    for e in (0, 1):  # brightening and dimming: the action is the next state
        states_actions = [tiny._signals(SPEC, e, t, 10) for t in range(10)]
        states, actions = np.array([s for s, _ in states_actions]), np.array([a for _, a in states_actions])
        np.testing.assert_allclose(actions[:-1, :3], states[1:, :3])
        assert np.all(np.diff(states[:, 2]) > 0) == (e == 0) and np.all(np.diff(states[:, 2]) < 0) == (e == 1)


def _final_r2(store, out, vlm_dir, shuffle: bool) -> dict:
    cfg = TrainConfig(
        targets=store, output_dir=out, vlm_path=str(vlm_dir), steps=STEPS, batch_size=8, num_workers=0, horizon=3,
        holdout_episodes=HELD_OUT, shuffle_targets=shuffle, policy_overrides=POLICY, progress=False,
    )  # fmt: skip
    history = train(cfg)
    assert [m["step"] for m in history if "heldout_r2" in m] == [STEPS]  # evaluated once, at the end
    return history[-1]


@pytest.mark.slow
def test_heldout_r2_is_positive_with_real_targets_and_not_with_shuffled_ones(tmp_path, fade_store, vlm_dir, caplog):
    control = "--shuffle-targets: a control, each sample paired with another sample's targets"
    with caplog.at_level("INFO", logger="phrvla"):
        real = _final_r2(fade_store, tmp_path / "real", vlm_dir, shuffle=False)
        assert control not in caplog.text
        shuffled = _final_r2(fade_store, tmp_path / "shuffled", vlm_dir, shuffle=True)
        assert control in caplog.text  # the control says it is one (was: its log read like a real run's)
    figures = (real["heldout_r2"], shuffled["heldout_r2"], shuffled["heldout_r2_vs_mean"])
    assert real["heldout_r2"] > REAL_MIN_R2, figures
    assert shuffled["heldout_r2"] <= 0 and shuffled["heldout_r2_vs_mean"] <= 0, figures  # against both predictors
