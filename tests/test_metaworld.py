"""Meta-World on CPU (OSMesa): expert demonstrations as LeRobot datasets, closed-loop evaluation, bad input."""

from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from conftest import drop_tensors, hold_lock, stop_holder
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from phrvla import tiny
from phrvla.cli import eval as eval_cli
from phrvla.cli import make_metaworld as record_cli
from phrvla.errors import PhrvlaError, run_cli
from phrvla.metaworld import env as mw
from phrvla.metaworld.evaluate import EvalConfig, compare_tables, evaluate, read_results, summarize
from phrvla.metaworld.record import read_attempts

SIZE = 64  # render size of the recorded cameras and of the evaluation
REPO = "phrvla/metaworld-reach"
# reach-v3's expert succeeds after 46, 51 and 41 steps from seeds 0, 1, 2: with 48 steps seed 1 fails
EXPECTED = [(0, 46, True, 0), (1, 48, False, None), (2, 41, True, 1)]  # (seed, steps, success, episode)


def _record(*args) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = run_cli("phrvla-make-metaworld", record_cli.main, ["--no-progress", *map(str, args)])
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("metaworld") / "reach"
    rc, printed = _record(
        "--tasks", "reach-v3", "--episodes-per-task", 3, "--max-steps", 48, "--image-size", SIZE, "--seed", 0,
        "--out", root, "--repo-id", REPO,
    )  # fmt: skip
    assert rc == 0
    return root, printed


def _episode(ds: LeRobotDataset, episode: int) -> list[dict]:
    return [ds[i] for i in range(len(ds)) if int(ds[i]["episode_index"]) == episode]


def _uint8(chw: torch.Tensor) -> np.ndarray:
    return (chw.permute(1, 2, 0).numpy() * 255).round().astype(np.float32)  # (H, W, 3)


def test_recording_is_a_lerobot_dataset_with_both_cameras_and_success_bookkeeping(recorded):
    root, printed = recorded
    assert "2 episodes kept, 1 dropped" in printed
    attempts = read_attempts(root)
    assert [(a["seed"], a["num_steps"], a["success"], a["episode_index"]) for a in attempts] == EXPECTED
    ds = LeRobotDataset(REPO, root=root)
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames == 46 + 41
    assert ds.meta.camera_keys == [mw.IMAGE_KEY, mw.GRIPPER_KEY]
    assert not (root / "images").exists()  # lerobot's writer leaves its emptied frame folders; we drop them
    assert ds.meta.features[mw.STATE_KEY]["shape"] == (4,) and ds.meta.features["action"]["shape"] == (4,)
    item = ds[50]  # in episode 1
    assert item[mw.IMAGE_KEY].shape == item[mw.GRIPPER_KEY].shape == (3, SIZE, SIZE)
    assert item[mw.STATE_KEY].shape == item["action"].shape == (4,)
    assert item["task"] == "Reach a goal position" == mw.TASK_DESCRIPTIONS["reach-v3"]
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 50 - 46
    for key in ds.meta.camera_keys:  # the dropped attempt left no frames behind in the videos
        with av.open(str(root / "videos" / key / "chunk-000" / "file-000.mp4")) as f:
            assert sum(1 for _ in f.decode(video=0)) == 46 + 41


def test_recorded_episode_replays_from_its_seed(recorded):
    root, _ = recorded
    ds = LeRobotDataset(REPO, root=root, episodes=[1])
    frames = _episode(ds, 1)
    assert len(frames) == 41
    env = mw.make_env("reach-v3", image_size=SIZE)
    try:
        obs, _ = env.reset(seed=2)  # episode 1 is the attempt with seed 2
        for t, frame in enumerate(frames):
            if t in (0, len(frames) - 1):  # the cameras: corner2 as lerobot flips it, and gripperPOV
                for key, live in ((mw.IMAGE_KEY, obs["pixels"]), (mw.GRIPPER_KEY, env.render_gripper())):
                    decoded, live = _uint8(frame[key]), live.astype(np.float32)
                    err = np.abs(decoded - live).mean()
                    assert err < 0.5 * np.abs(decoded - np.flip(live, (0, 1))).mean(), key  # AV1 is lossy
                other = _uint8(frame[mw.GRIPPER_KEY])
                assert np.abs(_uint8(frame[mw.IMAGE_KEY]) - other).mean() > 10  # two different cameras
            assert torch.equal(frame[mw.STATE_KEY], torch.from_numpy(env.raw_obs[:4].astype(np.float32)))
            obs, _, _, _, info = env.step(frame["action"].numpy())  # the recorded action, open loop
            assert info["is_success"] == (t == len(frames) - 1)  # success exactly at the last recorded step
    finally:
        env.close()


def test_corner2_frame_is_lerobots_rendering():
    from lerobot.envs.metaworld import MetaworldEnv

    ours = mw.make_env("reach-v3")  # lerobot's size, 480
    theirs = MetaworldEnv(task="reach-v3", obs_type="pixels_agent_pos")
    try:
        obs, _ = ours.reset(seed=7)
        theirs._env._freeze_rand_vec, theirs._env._last_rand_vec = True, ours._env._last_rand_vec
        ref, _ = theirs.reset()
        assert np.array_equal(obs["agent_pos"], ref["agent_pos"])
        action = np.array([0.5, -0.3, 0.2, 1.0], np.float32)
        # one step: reset leaves the goal marker's drawn position stale until the next physics step
        (obs, *_), (ref, *_) = ours.step(action), theirs.step(action)
        assert np.array_equal(obs["agent_pos"], ref["agent_pos"])
        assert np.array_equal(obs["pixels"], ref["pixels"])  # same camera placement, same flip
        assert not np.array_equal(obs["pixels"], np.flip(ref["pixels"], (0, 1)))
    finally:
        ours.close()
        theirs.close()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, recorded, vlm_dir, siglip_dir) -> Path:
    """Freshly exported by phrvla-train on the recorded data: the env's inputs (corner2 + state) as
    policy cameras, the gripper camera as a target-only camera (2 steps; tiny random models)."""
    from conftest import TINY_POLICY, precompute

    from phrvla.train import TrainConfig, train

    work = tmp_path_factory.mktemp("ckpt")
    store = work / "store.zarr"
    assert precompute("--dataset", REPO, "--root", recorded[0], "--encoder", "siglip", "--encoder-path", siglip_dir,
                      "--out", store) == 0  # fmt: skip
    cfg = TrainConfig(
        targets=store, output_dir=work / "run", vlm_path=str(vlm_dir), cameras=(mw.GRIPPER_KEY,),
        policy_cameras=(mw.IMAGE_KEY,), steps=2, batch_size=2, num_workers=0, horizon=3,
        policy_overrides=TINY_POLICY, progress=False,
    )  # fmt: skip
    assert train(cfg)[-1]["loss_align"] > 0  # trained with gripper-camera targets
    out = work / "run" / "checkpoints" / "last" / "pretrained_model"
    assert sorted(json.loads((out / "config.json").read_text())["input_features"]) == [mw.IMAGE_KEY, mw.STATE_KEY]
    return out


def _eval(*args) -> int:
    return run_cli("phrvla-eval", eval_cli.main, ["--no-progress", *map(str, args)])


def test_eval_runs_an_exported_checkpoint_end_to_end(tmp_path, checkpoint, capsys):
    out = tmp_path / "results"
    rc = _eval(
        "--policy-path", checkpoint, "--tasks", "reach-v3", "--episodes", 1, "--max-steps", 8, "--seed", 3,
        "--out", out,
    )  # fmt: skip
    printed = capsys.readouterr()
    assert rc == 0 and "average success" in printed.out
    assert "WARNING: its VLM (" in printed.err and "randomly initialised" in printed.err  # was: said nowhere
    assert "rendering at" not in printed.err  # at the size it was trained on (was: 128 px, whatever that was)
    assert "Running rollout" not in printed.err and "Stepping through eval batches" not in printed.err  # lerobot's
    results = json.loads((out / "results.json").read_text())
    assert results == read_results(out)
    task = results["tasks"]["reach-v3"]
    assert task["num_episodes"] == results["average"]["num_episodes"] == 1 and task["episodes"][0]["seed"] == 3
    rate = results["average"]["success_rate"]
    assert 0.0 <= rate <= 1.0 and rate == task["success_rate"] == results["tiers"]["easy"]["success_rate"]
    assert results["settings"]["image_size"] == SIZE and results["settings"]["random_init"].startswith("its VLM (")
    md = (out / "results.md").read_text()
    assert "**WARNING: its VLM (" in md and "randomly initialised: these rates say nothing about the method.**" in md
    assert f"| **Average** | **{100 * rate:.1f}%** |" in md and "| episodes | 1 |" in md
    assert "| Easy |" in md and "| Medium |" not in md


@pytest.mark.filterwarnings("ignore:Constant")  # Meta-World's experts warn about their own gains
def test_eval_counts_successes_through_lerobots_rollout(tmp_path, checkpoint, monkeypatch):
    real_step = mw.MetaworldSim.step

    def expert_step(self, action):  # the scripted expert drives, whatever the policy says
        return real_step(self, np.clip(self.expert_policy.get_action(self.raw_obs), -1, 1).astype(np.float32))

    monkeypatch.setattr(mw.MetaworldSim, "step", expert_step)
    import phrvla.metaworld.evaluate as evaluation

    warned = []
    monkeypatch.setattr(evaluation.log, "warning", lambda msg, *args: warned.append(msg % args))
    cfg = EvalConfig(
        policy_path=checkpoint, out=tmp_path / "r", tasks=("reach-v3",), num_episodes=2, seed=0,
        image_size=2 * SIZE, max_steps=48, batch_size=2, progress=False,
    )  # fmt: skip
    results = evaluate(cfg)
    assert results["settings"]["image_size"] == 2 * SIZE  # as asked, with a warning (the expert drives anyway)
    assert f"rendering at {2 * SIZE} px, but the policy was trained on {SIZE} px frames" in warned[0]
    # the recorder's seeds 0 and 1: the expert succeeds from seed 0 within 48 steps, not from seed 1
    assert results["tasks"]["reach-v3"]["episodes"] == [{"seed": 0, "success": True}, {"seed": 1, "success": False}]
    assert results["average"]["success_rate"] == 0.5
    assert "| reach-v3 (Easy) | 50.0% |" in (tmp_path / "r" / "results.md").read_text()


def test_tier_means_average_and_side_by_side_table():
    def run(rates: dict[str, float]) -> dict:
        return summarize({t: {"tier": mw.tier_of(t), "success_rate": r, "num_episodes": 4} for t, r in rates.items()})

    phr = run({"reach-v3": 1.0, "button-press-v3": 0.5, "push-v3": 0.25})  # easy, easy, hard
    base = run({"reach-v3": 0.75, "push-v3": 0.0, "basketball-v3": 0.5})  # easy, hard, medium
    assert phr["tiers"]["easy"]["success_rate"] == 0.75 and phr["tiers"]["hard"]["success_rate"] == 0.25
    assert phr["average"]["success_rate"] == 0.5  # mean of the tiers (as the paper), not of the 3 tasks
    assert base["average"]["success_rate"] == pytest.approx(0.75 / 3 + 0.5 / 3)
    table = compare_tables({"PHR": phr, "λ=0": base})
    lines = table.splitlines()
    assert lines[0] == "| | PHR | λ=0 |"
    assert "| Easy | 75.0% | 75.0% |" in lines and "| Medium | – | 50.0% |" in lines
    assert "| Hard | 25.0% | 0.0% |" in lines and "| **Average** | **50.0%** | **41.7%** |" in lines
    assert "| episodes | 12 | 12 |" in lines and "| button-press-v3 (Easy) | 50.0% | – |" in lines
    assert [line.split(" | ")[0] for line in lines[2:6]] == ["| Easy", "| Medium", "| Hard", "| **Average**"]


def test_an_interrupted_recording_leaves_no_dataset_and_the_next_run_starts_it_over(tmp_path, monkeypatch, caplog):
    from phrvla.metaworld import record as rec

    out = tmp_path / "reach"
    cfg = rec.RecordConfig(out=out, repo_id=REPO, tasks=("reach-v3",), num_episodes_per_task=2, image_size=SIZE,
                           max_steps=48, progress=False)  # fmt: skip
    expert, calls = rec.rollout_expert, []

    def cut_on_the_second_attempt(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return expert(*args, **kwargs)

    monkeypatch.setattr(rec, "rollout_expert", cut_on_the_second_attempt)
    with pytest.raises(KeyboardInterrupt):
        rec.record(cfg)
    assert not out.exists()  # was: a dataset with one episode and no bookkeeping, taken as recorded
    assert (rec.partial_dir(out) / "meta" / "info.json").is_file()  # the first episode was saved there
    monkeypatch.setattr(rec, "rollout_expert", expert)
    report = rec.record(cfg)
    assert "an interrupted recording" in caplog.text and not rec.partial_dir(out).exists()
    assert [a["seed"] for a in read_attempts(out)] == [0, 1] and report.num_kept == 1  # as EXPECTED
    assert LeRobotDataset(REPO, root=out).num_episodes == 1


def test_a_recording_another_run_is_making_is_left_alone(tmp_path, monkeypatch, capsys):
    from phrvla.metaworld import record as rec

    out = tmp_path / "reach"
    rec.partial_dir(out).mkdir()  # the other run's recording so far
    other = hold_lock(tmp_path / ".reach.lock.recording")  # as that run holds it
    try:
        assert _record("--tasks", "reach-v3", "--out", out, "--repo-id", REPO)[0] == 2
        line = _one_line_error(capsys, "phrvla-make-metaworld")
        assert f"another phrvla-make-metaworld is recording {out} now" in line
        assert rec.partial_dir(out).is_dir() and not out.exists()  # was: deleted as an interrupted recording
    finally:
        stop_holder(other)


def _one_line_error(capsys, prog: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    last = err.splitlines()[-1]
    assert last.startswith(f"{prog}: error: ")
    return last


def test_bad_input(tmp_path, checkpoint, vlm_dir, recorded, capsys):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    out = ["--out", tmp_path / "x", "--repo-id", "a/b"]
    assert _record("--tasks", "reach-v3,reach-v9", *out)[0] == 2
    assert "unknown Meta-World task 'reach-v9'" in _one_line_error(capsys, "phrvla-make-metaworld")
    assert _record("--tier", "impossible", *out)[0] == 2
    assert "unknown tier 'impossible'; use one of easy, medium, hard, very_hard" in _one_line_error(
        capsys, "phrvla-make-metaworld"
    )
    assert _record("--tasks", "reach-v3", "--episodes-per-task", 1, "--max-steps", 5, "--image-size", 32, *out)[0] == 2
    assert "no successful demonstration in 1 attempts" in _one_line_error(capsys, "phrvla-make-metaworld")
    assert not (tmp_path / "x").exists()  # nothing left to block the re-run
    (tmp_path / "x").mkdir()
    assert _record("--tasks", "reach-v3", *out)[0] == 2
    assert f"--out {tmp_path / 'x'} exists; choose a new directory" in _one_line_error(capsys, "phrvla-make-metaworld")

    (tmp_path / "afile").write_text("x")  # were tracebacks: make-metaworld at once, eval after all its rollouts
    assert _record("--tasks", "reach-v3", "--out", tmp_path / "afile" / "x", "--repo-id", "a/b")[0] == 2
    err = _one_line_error(capsys, "phrvla-make-metaworld")
    assert f"--out's directory {tmp_path / 'afile'} is a file; choose a directory" in err
    assert _eval("--policy-path", checkpoint, "--tasks", "reach-v3", "--out", tmp_path / "afile") == 2
    assert f"--out {tmp_path / 'afile'} is a file; choose a directory" in _one_line_error(capsys, "phrvla-eval")
    ev = ["--out", tmp_path / "r", "--episodes", 1]
    assert _eval("--policy-path", tmp_path / "missing", "--tasks", "reach-v3", *ev) == 2
    assert "no config.json there" in _one_line_error(capsys, "phrvla-eval")
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / "config.json").write_text('{"type": "phrvla"}')  # a run's training_state/phrvla_policy
    assert _eval("--policy-path", tmp_path / "state", "--tasks", "reach-v3", *ev) == 2
    assert "is a phrvla training state (future head included); evaluate the exported SmolVLA" in _one_line_error(
        capsys, "phrvla-eval"
    )
    (tmp_path / "enc").mkdir()
    (tmp_path / "enc" / "config.json").write_text('{"model_type": "siglip", "hidden_size": 8}')  # not a policy
    assert _eval("--policy-path", tmp_path / "enc", "--tasks", "reach-v3", *ev) == 2
    err = _one_line_error(capsys, "phrvla-eval")
    assert "cannot load a policy config from" in err and err.endswith("checkpoints/last/pretrained_model")
    assert len(err) < 400
    assert _eval("--policy-path", checkpoint, "--tasks", "fly-v3", *ev) == 2
    assert "unknown Meta-World task 'fly-v3'" in _one_line_error(capsys, "phrvla-eval")
    assert _eval("--policy-path", checkpoint, "--tier", "expert", *ev) == 2
    assert "unknown tier 'expert'" in _one_line_error(capsys, "phrvla-eval")
    both = SmolVLAConfig(**tiny.smolvla_kwargs(vlm_dir, image_size=SIZE, cameras=(mw.IMAGE_KEY, mw.GRIPPER_KEY)))
    SmolVLAPolicy(both).save_pretrained(tmp_path / "both")
    assert _eval("--policy-path", tmp_path / "both", "--tasks", "reach-v3", *ev) == 2
    assert "but the Meta-World env gives only observation.image, observation.state" in _one_line_error(
        capsys, "phrvla-eval"
    )
    # were tracebacks in the first rollout (another state or action width, no postprocessor), or the VLM blamed
    # for the checkpoint's own weights missing
    other = SmolVLAConfig(**tiny.smolvla_kwargs(vlm_dir, image_size=SIZE, cameras=(mw.IMAGE_KEY,), state_dim=8))
    SmolVLAPolicy(other).save_pretrained(tmp_path / "widths")
    assert _eval("--policy-path", tmp_path / "widths", "--tasks", "reach-v3", *ev) == 2
    assert "was trained on state [8], action [4], but the Meta-World env gives a state of 4" in _one_line_error(
        capsys, "phrvla-eval"
    )
    for lost in ("policy_postprocessor.json", "model.safetensors"):
        shutil.copytree(checkpoint, tmp_path / "lost", dirs_exist_ok=True)
        (tmp_path / "lost" / lost).unlink()
        assert _eval("--policy-path", tmp_path / "lost", "--tasks", "reach-v3", *ev) == 2
        assert f"{tmp_path / 'lost'} has no {lost}" in _one_line_error(capsys, "phrvla-eval")
    # a checkpoint that loads its VLM's weights first (as one trained from lerobot/smolvla_base), whose VLM is gone
    shutil.copytree(checkpoint, tmp_path / "moved")
    cfg = json.loads((tmp_path / "moved" / "config.json").read_text())
    cfg.update(load_vlm_weights=True, vlm_model_name=str(tmp_path / "no-vlm"))
    (tmp_path / "moved" / "config.json").write_text(json.dumps(cfg))
    assert _eval("--policy-path", tmp_path / "moved", "--tasks", "reach-v3", *ev) == 2
    err = _one_line_error(capsys, "phrvla-eval")  # was: lerobot's traceback
    assert err.startswith(f"phrvla-eval: error: cannot load the policy in {tmp_path / 'moved'} (")
    assert f"so lerobot reads the VLM's weights and processor from {tmp_path / 'no-vlm'} before" in err
    # a checkpoint whose weights file lacks tensors: lerobot would log them and evaluate random ones
    shutil.copytree(checkpoint, tmp_path / "partial")
    drop_tensors(tmp_path / "partial" / "model.safetensors", "action_out_proj")
    assert _eval("--policy-path", tmp_path / "partial", "--tasks", "reach-v3", *ev) == 2
    err = _one_line_error(capsys, "phrvla-eval")
    assert "lacks 2 of the policy's tensors (model.action_out_proj.bias, model.action_out_proj.weight)" in err
    # a dataset's or store's directory (was: a dataset recorded into the other, results written into it)
    data = recorded[0]
    assert _record("--tasks", "reach-v3", "--out", data / "sub", "--repo-id", "a/b")[0] == 2
    assert f"--out {data / 'sub'} is inside dataset {data}; choose a directory outside it" in _one_line_error(
        capsys, "phrvla-make-metaworld"
    )
    assert _eval("--policy-path", checkpoint, "--tasks", "reach-v3", "--out", data, "--episodes", 1) == 2
    assert f"--out {data} is inside dataset {data}" in _one_line_error(capsys, "phrvla-eval")
    assert not (tmp_path / "r").exists() and not (data / "sub").exists() and not (data / "results.json").exists()


def test_bad_input_found_before_any_rollout(tmp_path, checkpoint, capsys):
    """Each was a traceback after (or during) the work, or lost it: found by a fuzzing helper in session 19."""
    rec = ["--tasks", "reach-v3", "--episodes-per-task", 1, "--max-steps", 5, "--repo-id", "a/b"]
    assert _record(*rec, "--image-size", 24, "--out", tmp_path / "small")[0] == 2  # the AV1 encoder crashed
    assert "--image-size 24 is out of range; use 32 to 480 pixels (the video encoder fails on smaller frames)" in (
        _one_line_error(capsys, "phrvla-make-metaworld")
    )
    assert _record(*rec, "--seed", -1, "--out", tmp_path / "neg")[0] == 2  # gymnasium's error, after the dataset
    assert "--seed -1 is out of range; use 0 to 2^32 - 1" in _one_line_error(capsys, "phrvla-make-metaworld")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")  # was: recorded in full, then refused at the rename
    assert _record(*rec, "--out", tmp_path / "dangling")[0] == 2
    assert f"is a link to {tmp_path / 'nowhere'}, which does not exist" in _one_line_error(
        capsys, "phrvla-make-metaworld"
    )
    mine = tmp_path / "mine.recording"  # someone's own directory beside --out (was: deleted as a partial recording)
    (mine / "notes").mkdir(parents=True)
    (mine / "notes" / "lab.txt").write_text("precious")
    assert _record(*rec, "--out", tmp_path / "mine")[0] == 2
    assert f"{mine} exists and is no interrupted recording of {tmp_path / 'mine'}" in _one_line_error(
        capsys, "phrvla-make-metaworld"
    )
    assert (mine / "notes" / "lab.txt").read_text() == "precious"
    cut = tmp_path / "cut.recording"  # a recording killed as lerobot made meta/, before info.json: still ours
    (cut / "meta").mkdir(parents=True)
    assert _record(*rec, "--out", tmp_path / "cut")[0] == 2  # taken over; 5 steps keep no demonstration
    assert "no successful demonstration in 1 attempts" in _one_line_error(capsys, "phrvla-make-metaworld")
    assert not cut.exists()
    with pytest.raises(SystemExit):  # argparse: an empty repo id (an unset shell variable)
        _record("--tasks", "reach-v3", "--out", tmp_path / "e", "--repo-id", "")
    ev = ["--policy-path", checkpoint, "--tasks", "reach-v3", "--episodes", 2]
    assert _eval(*ev, "--out", tmp_path / "r", "--seed", 2**32) == 2  # numpy's ValueError, after loading
    assert "--seed 4294967296 is out of range; use 0 to 2^32 - 1" in _one_line_error(capsys, "phrvla-eval")
    assert _eval(*ev, "--out", tmp_path / "r", "--device", "gpu") == 2  # safetensors' "device gpu is invalid"
    assert "--device must be cpu, cuda or cuda:N, got 'gpu'" in _one_line_error(capsys, "phrvla-eval")
    assert _eval(*ev, "--out", tmp_path / "dangling") == 2  # was: the rollouts run, then a FileExistsError
    assert f"{tmp_path / 'dangling'} is a link to {tmp_path / 'nowhere'}, which does not exist" in _one_line_error(
        capsys, "phrvla-eval"
    )
    for name, damage in (("model.safetensors", 2), ("policy_preprocessor.json", 2)):  # cut short
        broken = tmp_path / f"cut-{name}"
        shutil.copytree(checkpoint, broken)
        f = broken / name
        f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // damage])
        assert _eval("--policy-path", broken, "--tasks", "reach-v3", "--episodes", 1, "--out", tmp_path / "r") == 2
        err = _one_line_error(capsys, "phrvla-eval")  # were: SafetensorError, JSONDecodeError tracebacks
        assert "copy the checkpoint whole again" in err and ("is damaged" in err or "cannot load the processors" in err)
    assert not (tmp_path / "r").exists()


def test_a_results_file_the_table_cannot_read_is_one_line(tmp_path):
    good = {"tasks": {"reach-v3": {"tier": "easy", "success_rate": 0.5, "num_episodes": 2}},
            "tiers": {"easy": {"success_rate": 0.5, "num_tasks": 1, "num_episodes": 2}},
            "average": {"success_rate": 0.5, "num_tasks": 1, "num_episodes": 2}}  # fmt: skip
    (tmp_path / "results.json").write_text(json.dumps(good))
    assert read_results(tmp_path) == good
    for edit, why in (  # were: KeyError, TypeError, AttributeError tracebacks in the pipeline's results step
        (lambda r: r["tasks"]["reach-v3"].pop("num_episodes"), "tasks.reach-v3.num_episodes null is not an integer"),
        (lambda r: r["average"].update(success_rate="50%"), 'average.success_rate "50%" is not a fraction in 0..1'),
        (lambda r: r.update(tiers={"easy": 0.5}), "tiers.easy is not an object"),
        (lambda r: r["tasks"]["reach-v3"].update(success_rate=7.0), "tasks.reach-v3.success_rate 7.0 is not a fract"),
    ):
        results = json.loads(json.dumps(good))
        edit(results)
        (tmp_path / "results.json").write_text(json.dumps(results))
        with pytest.raises(PhrvlaError, match=f"is not phrvla-eval's results.json \\({re.escape(why)}"):
            read_results(tmp_path)


@pytest.mark.parametrize(
    ("cli", "said"),
    [
        (record_cli, "nothing is kept: the next run removes the partial recording (OUT.recording) and records from"),
        (eval_cli, "no results were written (what --out held before is unchanged); re-run the same command"),
    ],
)
def test_an_interrupt_says_what_is_kept(monkeypatch, capsys, cli, said):
    def interrupted(argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "main", interrupted)
    with pytest.raises(SystemExit) as exit_:
        cli.entry()
    assert exit_.value.code == 130  # was: "completed work is kept, re-run the same command to resume"
    assert f"interrupted; {said}" in capsys.readouterr().err


def test_a_task_without_a_kept_demonstration_is_warned_about(tmp_path, monkeypatch, capsys):
    import phrvla.metaworld.record as rec

    def recorded(cfg):  # reach-v3 kept one of two attempts, push-v3 none
        attempts = [rec.Attempt("reach-v3", 0, 5, True, 0), rec.Attempt("reach-v3", 1, 5, False)]
        return rec.RecordReport(root=cfg.out, attempts=[*attempts, rec.Attempt("push-v3", 0, 5, False)], seconds=1.0)

    monkeypatch.setattr(rec, "record", recorded)
    args = ["--tasks", "reach-v3,push-v3", "--episodes-per-task", 2, "--out", tmp_path / "d", "--repo-id", "a/b"]
    rc, out = _record(*args)
    assert rc == 0 and "kept per task: reach-v3 1, push-v3 0" in out
    assert "WARNING: no demonstration of push-v3 was kept, so the dataset lacks them" in capsys.readouterr().err
