"""`phrvla-train` end to end on CPU: checkpoints, metrics, export, resume, no encoder, bad input."""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from conftest import (
    FRONT,
    REPO_ID,
    TINY_POLICY,
    WRIST,
    copy_tree,
    drop_tensors,
    hold_lock,
    inspect,
    precompute,
    stop_holder,
    tree_digest,
)
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from phrvla.cli import train as train_cli
from phrvla.errors import PhrvlaError, run_cli
from phrvla.policy.modeling_phrvla import PHRVLAPolicy
from phrvla.store import TargetStore
from phrvla.train import TrainConfig, prepare, train


def _cfg(store, out, vlm_dir, **kw) -> TrainConfig:
    base = dict(targets=store, output_dir=out, vlm_path=str(vlm_dir), steps=4, batch_size=4, num_workers=0,
                horizon=3, policy_overrides=TINY_POLICY, progress=False)  # fmt: skip
    base.update(kw)
    return TrainConfig(**base)


def test_training_writes_lerobot_checkpoints_metrics_and_a_plain_smolvla(tmp_path, siglip_store, vlm_dir):
    out = tmp_path / "run"
    history = train(_cfg(siglip_store, out, vlm_dir, save_every=2, num_workers=2))
    assert [m["step"] for m in history] == [1, 2, 3, 4]
    ckpts = out / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["000002", "000004", "last"]
    assert (ckpts / "last").resolve() == (ckpts / "000004").resolve()
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    want = {"step", "loss", "loss_vla", "loss_align", "grad_norm", "lr", "samples_per_s", "data_wait_s"}
    assert len(lines) == 4 and all(want <= set(m) for m in lines)
    assert all(m["loss"] == pytest.approx(m["loss_vla"] + 0.02 * m["loss_align"], rel=1e-5) for m in lines)
    assert all(m["loss_align"] > 0 for m in lines)
    pretrained = ckpts / "last" / "pretrained_model"
    assert json.loads((pretrained / "config.json").read_text())["type"] == "smolvla"
    assert (pretrained / "policy_preprocessor.json").is_file() and (pretrained / "policy_postprocessor.json").is_file()
    plain = SmolVLAPolicy.from_pretrained(pretrained)
    phr = PHRVLAPolicy.from_pretrained(ckpts / "last" / "training_state" / "phrvla_policy")
    assert phr.future_head is not None
    obs = {
        "observation.images.wrist": torch.rand(2, 3, 64, 64),
        "observation.images.front": torch.rand(2, 3, 48, 64),
        "observation.state": torch.rand(2, 4),
        "observation.language.tokens": torch.randint(0, 20, (2, 5)),
        "observation.language.attention_mask": torch.ones(2, 5, dtype=torch.bool),
    }
    noise = torch.randn(2, 10, 8)
    assert torch.equal(
        plain.predict_action_chunk(dict(obs), noise=noise), phr.predict_action_chunk(dict(obs), noise=noise)
    )


def _interrupted_after(steps: int, cfg: TrainConfig, monkeypatch) -> None:
    """Trains `cfg` and interrupts it (Ctrl-C) as step `steps + 1` starts."""
    import phrvla.train as tr

    real, calls = tr.train_step, []

    def interrupted(run, batch, step):
        if len(calls) == steps:
            raise KeyboardInterrupt
        calls.append(1)
        return real(run, batch, step)

    with monkeypatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(tr, "train_step", interrupted)
        train(cfg)


def test_resume_reproduces_the_uninterrupted_losses(tmp_path, siglip_store, vlm_dir, monkeypatch, caplog):
    full = train(_cfg(siglip_store, tmp_path / "full", vlm_dir))
    _interrupted_after(2, _cfg(siglip_store, tmp_path / "cut", vlm_dir, save_every=2), monkeypatch)  # after step 2's
    with caplog.at_level(logging.INFO, logger="phrvla"):
        resumed = train(_cfg(siglip_store, tmp_path / "cut", vlm_dir, resume=True))
    assert f"resuming from {tmp_path / 'cut' / 'checkpoints' / '000002'} at step 2 of 4" in caplog.text
    assert [m["step"] for m in resumed] == [3, 4]
    for a, b in zip(full[2:], resumed, strict=True):
        assert (a["loss"], a["loss_vla"], a["loss_align"], a["grad_norm"]) == pytest.approx(
            (b["loss"], b["loss_vla"], b["loss_align"], b["grad_norm"]), rel=1e-6
        )
        assert a["lr"] == b["lr"]  # the scheduler resumed too (its rate changes every step of this short schedule)
    assert len({m["lr"] for m in full}) == 4


def test_a_resume_with_more_steps_keeps_the_learning_rate_schedule_it_started_with(
    tmp_path, siglip_store, vlm_dir, caplog
):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    first = train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=3))
    with caplog.at_level(logging.WARNING, logger="phrvla"):
        more = train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=6, resume=True))
    assert "the learning-rate schedule stays the 3 steps this run started with" in caplog.text
    # lerobot's cosine schedule fits itself to a run's length: a 6-step one would still be decaying at steps 4-6;
    # the 3-step run's schedule has reached its final learning rate
    final = SmolVLAConfig().scheduler_decay_lr
    assert first[0]["lr"] > final and [m["lr"] for m in more] == pytest.approx([final] * 3, rel=1e-6)
    fresh = train(_cfg(siglip_store, tmp_path / "fresh", vlm_dir, steps=6))
    assert all(m["lr"] > final * 1.01 for m in fresh[2:5])


def test_a_resume_keeps_its_episodes_while_a_precompute_resume_completes_more(
    tmp_path, siglip_store, vlm_dir, monkeypatch
):
    import zarr

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    flags = zarr.open_array(store / "meta" / "complete", mode="r+")
    flags[1] = False  # episodes 0 and 2 complete when both runs start: train on 0, hold out 2
    full = train(_cfg(store, tmp_path / "full", vlm_dir, eval_every=2))
    _interrupted_after(2, _cfg(store, tmp_path / "cut", vlm_dir, save_every=2, eval_every=2), monkeypatch)
    flags[1] = True  # a phrvla-precompute resume completes episode 1 meanwhile
    record = json.loads((tmp_path / "cut" / "checkpoints" / "last" / "training_state" / "phrvla_run.json").read_text())
    assert (record["train_episodes"], record["heldout_episodes"]) == ([0], [2])
    resumed = train(_cfg(store, tmp_path / "cut", vlm_dir, resume=True, eval_every=2))
    for a, b in zip(full[2:], resumed, strict=True):  # was: trained on episodes 0 and 1, and scored on 2
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6) and a.get("heldout_r2") == b.get("heldout_r2")
    assert "heldout_r2" in resumed[-1]


def test_a_resume_on_other_targets_is_refused(tmp_path, siglip_store, vlm_dir):
    import zarr

    train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1))
    other = copy_tree(siglip_store, tmp_path / "other.zarr")  # another encoder of the same shape
    root = json.loads((other / "zarr.json").read_text())
    root["attributes"]["encoder"]["weights_sha256"] = "sha256:0123"
    (other / "zarr.json").write_text(json.dumps(root))
    with pytest.raises(PhrvlaError, match=r"trained on targets of another store \(encoder weights_sha256 sha256:"):
        train(_cfg(other, tmp_path / "run", vlm_dir, steps=2, resume=True))  # was: went on, on other targets
    fewer = copy_tree(siglip_store, tmp_path / "fewer.zarr")
    zarr.open_array(fewer / "meta" / "complete", mode="r+")[0] = False
    with pytest.raises(PhrvlaError, match="the checkpoint trained on episodes 0, which are not complete in"):
        train(_cfg(fewer, tmp_path / "run", vlm_dir, steps=2, resume=True))


def _crash_linking_last(real):
    def replace(src, dst):
        if os.path.basename(dst) == "last":
            raise KeyboardInterrupt
        return real(src, dst)

    return replace


def test_resume_logs_each_step_once_and_a_new_run_cannot_write_into_an_old_ones_directory(
    tmp_path, siglip_store, vlm_dir, monkeypatch
):
    import phrvla.train as tr

    out = tmp_path / "cut"
    # step 3 ran and was logged, its checkpoint (at 4) never came
    _interrupted_after(3, _cfg(siglip_store, out, vlm_dir, save_every=2), monkeypatch)
    log = out / "metrics.jsonl"
    with log.open("a") as f:
        f.write('{"step": 3, "loss": 0.1')  # a line cut short by a crash
    resumed = train(_cfg(siglip_store, out, vlm_dir, resume=True))
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert [m["step"] for m in lines] == [1, 2, 3, 4]  # step 3 once, from the resumed run; no cut line
    assert [m["loss"] for m in lines[2:]] == [m["loss"] for m in resumed]

    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    logged = log.read_text()
    with pytest.raises(PhrvlaError, match=r"already holds a run \(checkpoints 000002, 000004\); pass --resume"):
        train(_cfg(siglip_store, out, vlm_dir))  # the same command without --resume
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before and log.read_text() == logged

    linked = tmp_path / "cut-while-linking"
    shutil.copytree(out, linked, symlinks=True)
    # a crash as the save at step 6 links checkpoints/last
    monkeypatch.setattr(tr.os, "replace", _crash_linking_last(os.replace))
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(siglip_store, linked, vlm_dir, steps=6, save_every=2, resume=True))
    monkeypatch.undo()
    last = linked / "checkpoints" / "last"  # was: unlinked (lerobot's update_last_checkpoint), read as a cut first save
    assert last.is_symlink() and os.readlink(last) == "000004" and (linked / "checkpoints" / "000006").is_dir()
    assert [m["step"] for m in train(_cfg(siglip_store, linked, vlm_dir, steps=6, resume=True))] == [5, 6]
    assert os.readlink(last) == "000006" and not list(last.parent.glob(".last-*"))  # no temporary link left

    unlinked = tmp_path / "unlinked"  # `last` removed, or pointed elsewhere, by hand: complete checkpoints remain
    shutil.copytree(out, unlinked, symlinks=True)
    last = unlinked / "checkpoints" / "last"
    for change in (last.unlink, lambda: last.symlink_to("000099")):  # missing, then dangling
        change()
        logged = (unlinked / "metrics.jsonl").read_text()
        for resume in (True, False):  # were "no checkpoint; start without --resume", then the log replaced
            with pytest.raises(PhrvlaError, match=r"holds complete checkpoints 000002, 000004; point it at the one to "
                               r"continue from \(ln -sfn 000004 .*last\) and pass --resume"):  # fmt: skip
                train(_cfg(siglip_store, unlinked, vlm_dir, steps=6, resume=resume))
        assert (unlinked / "metrics.jsonl").read_text() == logged

    cut = tmp_path / "first-save-cut"
    shutil.copytree(out, cut, symlinks=True)
    (cut / "checkpoints" / "last").unlink()  # lerobot links `last` when a save is complete: the first one was cut
    shutil.rmtree(cut / "checkpoints" / "000004")
    (cut / "checkpoints" / "000002" / "training_state" / "phrvla_run.json").unlink()  # (the save's last file)
    assert [m["step"] for m in train(_cfg(siglip_store, cut, vlm_dir, steps=2))] == [1, 2]  # a new run, not refused

    for damage in ("training_state/training_step.json", "training_state/phrvla_policy/model.safetensors"):
        broken = tmp_path / damage.replace("/", "_")
        shutil.copytree(out, broken, symlinks=True)  # checkpoints/last stays a link to 000004
        f = broken / "checkpoints" / "000004" / damage
        f.write_bytes(f.read_bytes()[:10])  # cut short
        with pytest.raises(PhrvlaError, match=r"000004 is damaged or incomplete \(.*point checkpoints/last at an"):
            train(_cfg(siglip_store, broken, vlm_dir, steps=6, resume=True))
    # edited by hand, or of the wrong JSON shape (were: KeyError, AttributeError, TypeError, DecodingError tracebacks)
    state = Path("training_state")
    for name, (damage, edit) in enumerate((
        (state / "phrvla_run.json", lambda d: {k: v for k, v in d.items() if k != "train_episodes"}),
        (state / "phrvla_run.json", lambda d: [d]),
        (state / "training_step.json", lambda d: {**d, "step": str(d["step"])}),
        (state / "phrvla_policy" / "config.json", lambda d: {**d, "type": "smolvla"}),
    )):  # fmt: skip
        broken = tmp_path / f"edited{name}"
        shutil.copytree(out, broken, symlinks=True)
        f = broken / "checkpoints" / "000004" / damage
        f.write_text(json.dumps(edit(json.loads(f.read_text()))))
        with pytest.raises(PhrvlaError, match=r"000004 is damaged or incomplete \(.*point checkpoints/last at an"):
            train(_cfg(siglip_store, broken, vlm_dir, steps=6, resume=True))


def test_a_running_trainer_keeps_overwrite_from_replacing_its_store_but_not_a_resume_from_adding_episodes(
    tmp_path, siglip_store, dataset_root, siglip_dir, vlm_dir, monkeypatch, capsys
):
    import zarr

    import phrvla.train as tr
    from phrvla.store import TargetStore, readers_lock

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    zarr.open_array(store / "meta" / "complete", mode="r+")[1] = False  # episode 1 still to do
    base = ["--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    base += ["--out", store, "--batch-size", 5]
    real, seen = tr.train_step, []

    def precompute_meanwhile(run, batch, step):
        if step == 1:  # the trainer reads episodes 0 and 2
            seen.append(precompute(*base))  # a resume adds episode 1: no row the trainer reads changes
            before = tree_digest(store)
            seen.append(precompute(*base, "--overwrite", "--dtype", "float32"))  # would replace the whole store
            seen.append(capsys.readouterr().err)
            seen.append(tree_digest(store) == before)
        return real(run, batch, step)

    monkeypatch.setattr(tr, "train_step", precompute_meanwhile)
    train(_cfg(store, tmp_path / "run", vlm_dir, steps=2, holdout_episodes=0, num_workers=2))
    monkeypatch.undo()
    resumed, replaced, err, untouched = seen
    assert resumed == 0 and TargetStore.open(store).complete().all()
    assert replaced == 2 and untouched  # was: the targets swapped for float32 ones of an empty store mid-run
    assert f"phrvla-precompute: error: a phrvla-train is reading {store} now; let it finish before replacing" in err
    assert not readers_lock(store).exists()  # the trainer took the lock file with it
    assert precompute(*base, "--overwrite", "--dtype", "float32") == 0  # once it has finished
    assert TargetStore.open(store).root["observation.images.wrist"]["patch"].dtype == "float32"


def test_training_is_refused_while_its_store_is_being_replaced_and_not_while_another_run_reads_it(
    tmp_path, siglip_store, vlm_dir, capsys
):
    from phrvla.store import readers_lock

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    args = ["--targets", store, "--vlm-path", vlm_dir, "--steps", 1, "--batch-size", 4, "--horizon", 3]
    for kind, rc_want in (("exclusive", 2), ("shared", 0)):  # a precompute replacing it; another trainer
        other = hold_lock(readers_lock(store), kind)
        try:
            assert inspect(store) == 0
            reading = "(a phrvla-train is reading it now)" in capsys.readouterr().out
            assert reading == (kind == "shared")  # phrvla-inspect tells whether an --overwrite would be refused
            rc, err = _cli(capsys, *args, "--output-dir", tmp_path / kind, *_policy_set(TINY_POLICY))
        finally:
            stop_holder(other)
        assert rc == rc_want, err
        if kind == "exclusive":
            assert f"a phrvla-precompute is replacing {store} now (--overwrite); let it finish" in err
    assert not (tmp_path / "exclusive").exists()
    assert (tmp_path / "shared" / "checkpoints" / "last").is_dir()


def test_a_second_trainer_into_a_running_runs_directory_is_refused(
    tmp_path, siglip_store, vlm_dir, capsys, monkeypatch
):
    import phrvla.train as train_mod
    from phrvla.locks import beside, held

    out = tmp_path / "run"
    args = ["--targets", siglip_store, "--vlm-path", vlm_dir, "--steps", 1, "--batch-size", 4, "--horizon", 3]
    other = hold_lock(beside(out, "train"))  # as a running phrvla-train holds it
    try:
        for extra in ((), ("--resume",)):  # a new run, or a --resume of the running one
            rc, err = _cli(capsys, *args, "--output-dir", out, *extra, *_policy_set(TINY_POLICY))
            assert rc == 2 and f"another phrvla-train is writing {out} now; let it finish (or stop it, then" in err
    finally:
        stop_holder(other)
    assert not out.exists()  # was: both ran to exit 0, their checkpoints and metrics mixed
    seen = []
    real = train_mod._train
    monkeypatch.setattr(train_mod, "_train", lambda cfg: (seen.append(held(beside(out, "train"))), real(cfg))[1])
    rc, err = _cli(capsys, *args, "--output-dir", out, *_policy_set(TINY_POLICY))
    assert rc == 0 and seen == [True] and not held(beside(out, "train")), err  # held for the run, then let go


def test_episodes_completed_while_a_run_starts_are_left_for_the_next_run(tmp_path, siglip_store, vlm_dir, monkeypatch):
    import zarr

    import phrvla.train as tr

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    flags = zarr.open_array(store / "meta" / "complete", mode="r+")
    flags[1] = False  # a precompute resume is computing episode 1
    real = tr.TargetReader

    def completed_meanwhile(*args, **kwargs):  # right after the reader has read the flags
        reader = real(*args, **kwargs)
        flags[1] = True
        return reader

    monkeypatch.setattr(tr, "TargetReader", completed_meanwhile)
    history = train(_cfg(store, tmp_path / "run", vlm_dir, steps=1, holdout_episodes=0))  # was: "episodes [1] are
    assert len(history) == 1  # not complete in target store": one snapshot of the flags now serves the whole run


def test_a_store_without_a_complete_episode_and_a_diverging_loss_stop_in_one_line(
    tmp_path, siglip_store, vlm_dir, monkeypatch
):
    import zarr

    empty = copy_tree(siglip_store, tmp_path / "empty.zarr")
    flags = zarr.open_array(empty / "meta" / "complete", mode="r+").with_config({"write_empty_chunks": True})
    flags[:] = False  # as right after phrvla-precompute started (its chunk file kept, as the store writes it)
    with pytest.raises(PhrvlaError, match="has no complete episode yet; run \\(or finish\\) phrvla-precompute"):
        train(_cfg(empty, tmp_path / "a", vlm_dir))
    lost = copy_tree(siglip_store, tmp_path / "lost.zarr")
    (lost / "meta" / "complete" / "c" / "0").unlink()  # was: "no complete episode yet", as if never computed
    with pytest.raises(PhrvlaError, match="meta/complete has lost its chunk file, so every episode reads as incomp"):
        train(_cfg(lost, tmp_path / "b", vlm_dir))

    import phrvla.train as tr

    real = tr.train_step
    monkeypatch.setattr(tr, "train_step", lambda run, batch, step: {**real(run, batch, step), "loss": float("nan")})
    out = tmp_path / "nan"
    with pytest.raises(PhrvlaError, match="the loss is nan at step 1 .*phrvla-inspect .* --check"):
        train(_cfg(siglip_store, out, vlm_dir, save_every=1))
    assert not (out / "checkpoints").exists()  # no checkpoint of a broken model
    monkeypatch.setattr(tr, "train_step", real)
    with pytest.raises(PhrvlaError, match=r"the loss is inf at step 1 .*; lower --lambda \(1e\+308\)$"):
        train(_cfg(siglip_store, tmp_path / "huge", vlm_dir, lambda_align=1e308))  # was: blamed on the targets


def test_training_needs_no_encoder(tmp_path, dataset_root, siglip_dir, vlm_dir):
    encoder = copy_tree(siglip_dir, tmp_path / "encoder")
    store = tmp_path / "s.zarr"
    assert (
        precompute(
            "--dataset",
            REPO_ID,
            "--root",
            dataset_root,
            "--encoder",
            "siglip",
            "--encoder-path",
            encoder,
            "--out",
            store,
        )
        == 0
    )
    shutil.rmtree(encoder)  # the encoder's weights are gone
    history = train(_cfg(store, tmp_path / "run", vlm_dir, steps=2))
    assert [m["step"] for m in history] == [1, 2]
    assert all(torch.isfinite(torch.tensor([m["loss_vla"], m["loss_align"]])).all() for m in history)
    assert all(m["loss_align"] > 0 for m in history)  # the head was trained on the store's targets
    code = "import sys, phrvla.train; print(sorted(m for m in sys.modules if m.startswith('phrvla.encoders')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"  # the trainer does not even import an encoder


def _cli(capsys, *args) -> tuple[int, str]:
    rc = run_cli("phrvla-train", train_cli.main, ["--no-progress", *map(str, args)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def test_bad_input(tmp_path, siglip_store, split_dataset_root, vlm_dir, capsys, monkeypatch):
    from phrvla.policy_build import check_vlm, local_path

    base = ["--targets", siglip_store, "--vlm-path", vlm_dir, "--output-dir", tmp_path / "o", "--steps", 1]
    rc, err = _cli(capsys, *base, "--root", split_dataset_root, "--dataset", "phrvla/split")
    assert rc == 2 and "was computed from another dataset" in err
    rc, err = _cli(capsys, *base, "--camera", "observation.images.top")
    assert rc == 2 and "camera 'observation.images.top' is not in target store" in err
    rc, err = _cli(capsys, *base, "--camera", "")  # an unset shell variable (was: the default camera, silently)
    assert rc == 2 and "--camera is empty; give a camera key of the store, or multicam" in err
    rc, err = _cli(capsys, *base, "--horizon", 60)
    assert rc == 2 and "longer than the action chunk" in err
    rc, err = _cli(capsys, *base, "--target", "velocity")
    assert rc == 2 and "--target must be one of dynamics, absolute" in err
    rc, err = _cli(capsys, *base, "--resume")
    assert rc == 2 and "--resume: no checkpoint" in err
    rc, err = _cli(capsys, *base, "--policy-set", "chunk_sise=10")
    assert rc == 2 and "'chunk_sise' is not a SmolVLA/PHR config field" in err
    rc, err = _cli(capsys, *base, "--policy-set", "optimizer_lr=abc")
    assert rc == 2 and '--policy-set optimizer_lr: expects a number, got "abc"' in err
    rc, err = _cli(capsys, *base, "--policy-set", "chunk_size=10.5")
    assert rc == 2 and "--policy-set chunk_size: expects an integer, got 10.5" in err
    rc, err = _cli(capsys, *base, "--policy-set", "chunk_size=0")  # was: advised n_action_steps <= 0
    assert rc == 2 and "--policy-set chunk_size must be at least 1, got 0" in err and "n_action_steps" not in err
    rc, err = _cli(capsys, *base, "--policy-set", "chunk_size=4")  # below SmolVLA's n_action_steps, 50
    assert rc == 2 and "set --policy-set n_action_steps=N too, with N at most chunk_size" in err
    rc, err = _cli(capsys, *base, "--policy-set", "chunk_size=4", "--policy-set", "n_action_steps=5")  # given
    assert rc == 2 and "; lower --policy-set n_action_steps to at most chunk_size" in err and ".;" not in err
    # frames SmolVLM's pixel shuffle cannot take (were: reshape and TypeError tracebacks at the first step)
    rc, err = _cli(capsys, *base, "--policy-set", "resize_imgs_with_padding=[48,64]")
    assert rc == 2 and "resize_imgs_with_padding=[48, 64]: frames of height 64 and width 48 make 4 x 3 patches" in err
    assert (
        "needs a square grid whose side is a multiple of 2, e.g. --policy-set resize_imgs_with_padding=[64,64]" in err
    )
    for bad in ("[64]", "[true,true]"):
        rc, err = _cli(capsys, *base, "--policy-set", f"resize_imgs_with_padding={bad}")
        assert rc == 2 and f"resize_imgs_with_padding: expects [width, height], got {bad.replace(',', ', ')}" in err
    for bad in ("nan", "inf", "-1"):
        rc, err = _cli(capsys, *base, "--lambda", bad)
        assert rc == 2 and "--lambda must be a finite number >= 0, got" in err
    rc, err = _cli(capsys, *base, "--policy-set", "chunk_size")
    assert rc == 2 and "--policy-set expects FIELD=VALUE" in err
    (tmp_path / "afile").write_text("x")
    rc, err = _cli(capsys, *base[:4], "--output-dir", tmp_path / "afile")
    assert rc == 2 and f"--output-dir {tmp_path / 'afile'} is a file; choose a directory" in err
    # were tracebacks (NotADirectoryError, OSError) once the run was built; now refused before
    rc, err = _cli(capsys, *base[:4], "--output-dir", tmp_path / "afile" / "run")
    assert rc == 2 and f"--output-dir {tmp_path / 'afile' / 'run'} is under {tmp_path / 'afile'}, a file" in err
    rc, err = _cli(capsys, *base[:4], "--output-dir", "/proc/phrvla-run")
    assert rc == 2 and "cannot create --output-dir /proc/phrvla-run (" in err
    # inside the store (or a dataset): a phrvla-precompute --overwrite would delete the run (was accepted)
    rc, err = _cli(capsys, *base[:4], "--output-dir", Path(siglip_store) / "run")
    assert rc == 2 and f"is inside target store {Path(siglip_store).resolve()}; choose a directory outside" in err
    assert not (Path(siglip_store) / "run").exists()
    for field, message in (  # were torch's ValueError and a ZeroDivisionError, once the run was built
        ("optimizer_lr=-1", "optimizer_lr must be a finite number > 0, got -1"),
        ("optimizer_betas=[2,3]", "optimizer_betas must be two numbers in [0, 1), got [2, 3]"),
        ("optimizer_eps=-1e-8", "optimizer_eps must be a finite number >= 0, got -1e-08"),
        (
            "optimizer_grad_clip_norm=-1",
            "optimizer_grad_clip_norm must be a finite number >= 0 (0: no clipping), got -1",
        ),
        ("head_width=0", "head_width and head_num_heads must be positive, got 0, 4"),
        # a ZeroDivisionError at the first step; a name lerobot would have taken for self-attention
        ("scheduler_decay_steps=0", "scheduler_decay_steps must be a positive integer, got 0"),
        ("scheduler_warmup_steps=-1", "scheduler_warmup_steps must be an integer >= 0, got -1"),
        ('attention_mode="foo"', "attention_mode must be one of cross_attn, self_attn, got 'foo'"),
        # fields the trainer sets from its own flags or the store (were: a checkpoint recording other targets than
        # it trained on, a mean head broadcast against patch targets, plain SmolVLA under --lambda 0.02, tracebacks)
        ('target_cameras=["observation.images.front"]', "target_cameras is set by --camera; give it there"),
        ('target_granularity="mean"', "target_granularity is set by --granularity; give it there"),
        ("target_stride=2", "target_stride is set by --stride; give it there"),
        ("lambda_align=0", "lambda_align is set by --lambda; give it there"),
        ("target_horizon=4", "target_horizon is set by --horizon; give it there"),
        ("target_dim=5", "target_dim is set by the target store (its encoder's latent width); give it there"),
        ("load_vlm_weights=false", "load_vlm_weights is set by phrvla (a VLM's weights are always loaded"),
    ):
        rc, err = _cli(capsys, *base, "--policy-set", field)
        assert rc == 2 and f"--policy-set: {message}" in err, err
    for flag in ("--root", "--targets", "--vlm-path", "--output-dir"):  # an unset shell variable (was: ".")
        with pytest.raises(SystemExit) as exit_:  # argparse's usage line and one error line
            _cli(capsys, *base, flag, "")
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and err.splitlines()[-1].endswith(f"argument {flag}: is empty (an unset shell var"
                                                                        "iable?)")  # fmt: skip
    rc, err = _cli(capsys, *base, "--seed", 2**44)  # was: an int64 overflow at step 1, a traceback
    assert rc == 2 and f"--seed must be in [-2^32, 2^32), got {2**44}" in err
    rc, err = _cli(capsys, *base, "--num-workers", -1)  # was: "--steps and --batch-size must be positive, ..."
    assert rc == 2 and "--num-workers must be at least 0, got -1" in err
    rc, err = _cli(capsys, *base, "--policy-set", "n_action_steps=0")
    assert rc == 2 and "n_action_steps must be positive, got 0" in err
    rc, err = _cli(capsys, *base, "--policy-set", "compile_model=true")
    assert rc == 2 and "compile_model compiles SmolVLA's training forward" in err
    rc, err = _cli(capsys, *base, "--mixed-precision", "fp8")
    assert rc == 2 and "--mixed-precision must be bf16 or no, got 'fp8'" in err
    for flag in ("--save-every", "--eval-every", "--holdout-episodes"):
        rc, err = _cli(capsys, *base, flag, -1)
        assert rc == 2 and f"{flag} must be >= 0, got -1" in err
    rc, err = _cli(capsys, *base, "--shuffle-targets", "--lambda", 0)
    assert rc == 2 and "--shuffle-targets is a control of the future head; it needs --lambda > 0" in err
    rc, err = _cli(capsys, "--targets", siglip_store, "--vlm-path", tmp_path / "nope", "--output-dir", tmp_path / "o")
    assert rc == 2 and f"--vlm-path {tmp_path / 'nope'}: no such directory; give a SmolVLM directory, or a hub" in err
    for missing in ("models/x/smolvlm", "./smolvlm"):  # no hub id: never looked up (was: 47 s of hub retries)
        rc, err = _cli(capsys, "--targets", siglip_store, "--vlm-path", missing, "--output-dir", tmp_path / "o")
        assert rc == 2 and f"--vlm-path {missing}: no such directory" in err and "Retry" not in err
    monkeypatch.setenv("HOME", str(tmp_path))  # `~/vlm`, as a pipeline config holds it (no shell expands it there)
    (tmp_path / "vlm").symlink_to(vlm_dir)
    assert check_vlm("~/vlm", "--vlm-path").model_type == "smolvlm"  # was: OSError, neither library expands `~`
    assert local_path("~/vlm") == str(tmp_path / "vlm")  # recorded as its absolute path
    rc, err = _cli(capsys, "--targets", siglip_store, "--policy-path", "out/x/pretrained_model", *base[4:])
    assert rc == 2 and "--policy-path out/x/pretrained_model: no such directory; give a SmolVLA checkpoint" in err
    (tmp_path / "opt-350m").mkdir()  # empty: AutoConfig would guess a model type from the name
    opt = tmp_path / "opt-350m"
    rc, err = _cli(capsys, "--targets", siglip_store, "--vlm-path", opt, "--output-dir", tmp_path / "o")
    assert rc == 2 and "cannot load a SmolVLM config (model type none: the directory has no config.json)" in err
    rc, err = _cli(capsys, "--targets", siglip_store, "--policy-path", opt, "--output-dir", tmp_path / "o")
    assert rc == 2 and "--policy-path takes a SmolVLA checkpoint, e.g. OUTPUT_DIR/checkpoints/last" in err
    assert len(err.strip().splitlines()) == 1  # was: lerobot's "ERROR:... config.json not found" line before it
    rc, err = _cli(capsys, "--targets", tmp_path / "none" / "s.zarr", *base[2:])
    assert rc == 2 and err.splitlines() == [
        f"phrvla-train: error: target store {tmp_path / 'none' / 's.zarr'} does not exist"
    ]
    rc, err = _cli(capsys, *base, "--batch-size", 1000)
    assert rc == 2 and "fewer than the global batch of 1000 (--batch-size 1000 x 1 processes)" in err
    for bad in ("gpu", "cuda:", "cpu:0"):
        rc, err = _cli(capsys, *base, "--device", bad)
        assert rc == 2 and f"--device must be cpu, cuda or cuda:N, got '{bad}'" in err
    if not torch.cuda.is_available():  # CI: a machine without a GPU
        rc, err = _cli(capsys, *base, "--device", "cuda")
        assert rc == 2 and "--device cuda was given but no CUDA device is available" in err


def test_an_interrupted_run_is_told_to_resume_with_the_flag(monkeypatch, capsys):
    def interrupted(argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_cli, "main", interrupted)
    with pytest.raises(SystemExit) as exit_:
        train_cli.entry()
    assert exit_.value.code == 130  # re-running the same command would be refused: the run dir holds checkpoints
    assert "interrupted; checkpoints already saved are kept; re-run with --resume" in capsys.readouterr().err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])  # SIGTERM: accelerate launch's, on Ctrl-C
def test_ctrl_c_of_launched_processes_is_told_to_resume_too(monkeypatch, capsys, sig):
    """`accelerate launch --cpu --num_processes 2`: torchrun ends the processes before they print (was: exit 130,
    silently)."""
    from torch.distributed.elastic.multiprocessing.api import SignalException

    import phrvla.launch

    def run(args):  # torch.distributed.run's run: Ctrl-C reaches its agent's handler while the processes work
        raise SignalException(f"Process got signal: {sig}", sigval=sig)

    monkeypatch.setattr(phrvla.launch, "_lone_cpu_process", lambda: True)
    monkeypatch.setattr(phrvla.launch, "requested_processes", lambda argv: 2)
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setattr("torch.distributed.run.run", run)
    monkeypatch.setattr(sys, "argv", ["phrvla-train", "--targets", "s.zarr", "--vlm-path", "v", "--steps", "1"])
    with pytest.raises(SystemExit) as exit_:
        train_cli.entry()
    assert exit_.value.code == 130
    assert "interrupted; checkpoints already saved are kept; re-run with --resume" in capsys.readouterr().err


def test_out_of_memory_in_a_step_is_one_line_and_keeps_the_checkpoints(
    tmp_path, siglip_store, vlm_dir, monkeypatch, capsys
):
    from phrvla.policy.future_head import FutureHead

    real, calls = FutureHead.forward, []

    def exhausted(self, z):
        calls.append(z.shape)
        if len(calls) == 3:  # step 2 (after step 1 and its held-out check)
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB. GPU 0 has 2.1 GiB free.")
        return real(self, z)

    monkeypatch.setattr(FutureHead, "forward", exhausted)
    out = tmp_path / "run"
    args = ["--targets", siglip_store, "--vlm-path", vlm_dir, "--output-dir", out, "--steps", 3, "--horizon", 3,
            "--num-workers", 0, "--save-every", 1, "--eval-every", 1, *_policy_set(TINY_POLICY)]  # fmt: skip
    rc, err = _cli(capsys, *args)  # was: a traceback
    assert rc == 2 and "out of cpu memory at step 2 with --batch-size 8 (CUDA out of memory. Tried" in err
    assert "checkpoints saved are kept" in err
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000001", "last"]
    calls.clear()  # the same before any checkpoint: nothing to resume from
    i = args.index("--save-every")
    no_saves = [a if a != out else tmp_path / "first" for a in args[:i] + args[i + 2 :]]
    rc, err = _cli(capsys, *no_saves)
    assert (
        rc == 2 and "at step 2 with --batch-size 8" in err and "no checkpoint was saved yet: re-run with a lower" in err
    )
    monkeypatch.undo()
    rc, _ = _cli(capsys, *args, "--resume")
    assert rc == 0 and [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_a_full_disk_while_saving_is_one_line_and_the_copied_last_directory_is_refused(
    tmp_path, siglip_store, vlm_dir, monkeypatch, capsys
):
    import errno

    from lerobot.utils import train_utils

    real, saves = train_utils.save_training_state, []

    def full(ckpt, *a, **kw):
        saves.append(ckpt.name)
        if len(saves) == 2:  # the second checkpoint: its weights are written, its training state is not
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(ckpt, *a, **kw)

    monkeypatch.setattr(train_utils, "save_training_state", full)
    out = tmp_path / "run"
    args = ["--targets", siglip_store, "--vlm-path", vlm_dir, "--output-dir", out, "--steps", 3, "--horizon", 3,
            "--num-workers", 0, "--save-every", 1, *_policy_set(TINY_POLICY)]  # fmt: skip
    rc, err = _cli(capsys, *args)  # was: safetensors' or the OS's traceback
    assert rc == 2 and err.strip().endswith(
        f"saving the checkpoint of step 2 in {out} failed at step 2 ([Errno 28] No space left on device); "
        "checkpoints/last is still 000001: free space, then --resume"
    )
    monkeypatch.undo()
    assert _cli(capsys, *args, "--resume")[0] == 0  # from 000001, over the cut 000002
    import phrvla.train as tr

    monkeypatch.setattr(tr, "_open_metrics", lambda path, start: open("/dev/full", "a"))  # every flush: ENOSPC
    rc, err = _cli(capsys, *args[: args.index(out)], tmp_path / "log", *args[args.index(out) + 1 :])
    assert rc == 2 and err.strip().splitlines()[-1].startswith(  # was: the close's OSError traceback after it
        f"phrvla-train: error: writing metrics.jsonl in {tmp_path / 'log'} failed at step 1 ([Errno 28] No space"
    )
    monkeypatch.undo()
    copy = tmp_path / "copy"
    shutil.copytree(out, copy, symlinks=False)  # as cp -rL: checkpoints/last becomes a directory
    i = args.index(out)
    rc, err = _cli(capsys, *args[:i], copy, *args[i + 1 :], "--steps", 4, "--resume")
    link = copy / "checkpoints" / "last"  # was: trained to the end, then an IsADirectoryError
    assert rc == 2 and f"{link} is a directory, not the link to a checkpoint" in err
    assert f"rm -r {link} && ln -s 000003 {link}" in err and not (copy / "checkpoints" / "000004").exists()


@pytest.mark.parametrize("damage", ["weights-lost", "weights-cut", "tokenizer-lost", "processor-lost"])
def test_an_incomplete_vlm_directory_is_one_line(tmp_path, siglip_store, vlm_dir, capsys, damage):
    vlm = copy_tree(vlm_dir, tmp_path / "vlm")
    weights = vlm / "model.safetensors"
    if damage == "weights-lost":
        weights.unlink()
    elif damage == "weights-cut":  # a download cut short
        weights.write_bytes(weights.read_bytes()[:10_000])
    else:
        for f in vlm.glob("tokenizer*" if damage == "tokenizer-lost" else "*processor_config.json"):
            f.unlink()
    out = tmp_path / "run"
    rc, err = _cli(capsys, "--targets", siglip_store, "--vlm-path", vlm, "--output-dir", out, "--steps", 1,
                   *_policy_set(TINY_POLICY))  # fmt: skip
    assert rc == 2 and f"--vlm-path {vlm}: cannot load its weights, tokenizer or processor (" in err, err
    assert "download or save the VLM again" in err and not out.exists()  # were: transformers' tracebacks


def test_normalisation_stats_of_the_wrong_shape_or_not_finite_are_one_line(
    tmp_path, siglip_store, dataset_root, vlm_dir, capsys
):
    data = copy_tree(dataset_root, tmp_path / "data")
    stats_file = data / "meta" / "stats.json"
    good = json.loads(stats_file.read_text())
    args = ["--targets", siglip_store, "--root", data, "--vlm-path", vlm_dir, "--steps", 1, *_policy_set(TINY_POLICY)]
    for edit, what in (  # were: a shape RuntimeError at step 1; a NaN loss blamed on the targets
        (lambda st: st["observation.state"].update(mean=[0.0, 0.0]), "observation.state mean has shape [2]"),
        (lambda st: st["action"]["std"].__setitem__(0, float("nan")), "action std is not finite"),
    ):
        stats = json.loads(json.dumps(good))
        edit(stats)
        stats_file.write_text(json.dumps(stats))
        rc, err = _cli(capsys, *args, "--output-dir", tmp_path / "run")
        assert rc == 2 and f"dataset {data}: meta/stats.json's {what}, for a feature of shape [4]; recompute" in err


def test_a_video_cut_short_after_its_header_is_one_line_naming_its_files(
    tmp_path, siglip_store, dataset_root, vlm_dir, capsys
):
    data = copy_tree(dataset_root, tmp_path / "data")
    (video,) = (data / "videos" / FRONT).rglob("*.mp4")  # every episode of the camera in one file
    video.write_bytes(video.read_bytes()[:2000])  # its header whole: the start-up checks pass
    rc, err = _cli(capsys, "--targets", siglip_store, "--root", data, "--vlm-path", vlm_dir, "--steps", 2,
                   "--output-dir", tmp_path / "run", "--num-workers", 2, *_policy_set(TINY_POLICY))  # fmt: skip
    line = err.strip().splitlines()[-1]  # was: torchcodec's RuntimeError in a loader worker's traceback
    assert rc == 2 and re.search(r"phrvla-train: error: sample \d+ of episode \d cannot be read \(RuntimeError: ", line)
    assert f"{video}" in line and "may be damaged or cut short: restore them from the dataset's source" in line


def test_a_damaged_image_frame_is_one_line_naming_its_episode(tmp_path, image_dataset_root):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from phrvla.targets import PHRDataset

    data = copy_tree(image_dataset_root, tmp_path / "images")
    for f in sorted((data / "data").rglob("*.parquet")):
        table = pq.read_table(f)
        if 1 in table.column("index").to_pylist():  # global frame 1: episode 0, frame 1
            row = table.column("index").to_pylist().index(1)
            images = table.column(WRIST).to_pylist()
            images[row] = {"bytes": b"not a png", "path": None}
            column = pa.array(images, type=table.schema.field(WRIST).type)
            pq.write_table(table.set_column(table.schema.get_field_index(WRIST), WRIST, column), f)
    samples = PHRDataset.__new__(PHRDataset)  # its lerobot side alone: no store needed to read a sample
    samples.dataset = LeRobotDataset(REPO_ID, root=data)
    with pytest.raises(PhrvlaError, match=r"^sample 1 of episode 0 cannot be read \(\w+Error: .*; its video files \("):
        samples._sample(1)  # was: the image's decode error again, raised while naming the episode


class _Damaged(torch.utils.data.Dataset):
    def __len__(self):
        return 4

    def __getitem__(self, i):
        raise PhrvlaError("target store s.zarr is damaged: a shard is missing")


def test_an_error_raised_in_a_loader_worker_is_its_own_one_line(capsys):
    def main(argv):  # a run whose targets are read in a DataLoader worker process
        next(iter(torch.utils.data.DataLoader(_Damaged(), num_workers=1)))
        return 0

    assert run_cli("phrvla-train", main, []) == 2
    err = capsys.readouterr().err
    assert err == "phrvla-train: error: target store s.zarr is damaged: a shard is missing\n"


def test_policy_set_values_are_json_or_strings():
    assert train_cli.parse_overrides(["chunk_size=10", "resize_imgs_with_padding=[64, 64]", "vlm_model_name=a/b"]) == (
        ("chunk_size", 10), ("resize_imgs_with_padding", (64, 64)), ("vlm_model_name", "a/b"),
    )  # fmt: skip


def _pretrained(vlm_dir, path, **kw):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    from phrvla import tiny

    torch.manual_seed(1)
    policy = SmolVLAPolicy(SmolVLAConfig(**{**tiny.smolvla_kwargs(vlm_dir, state_dim=6, cameras=(WRIST,)), **kw}))
    policy.save_pretrained(path)
    return policy


def test_pretrained_policy_is_fine_tuned_on_the_datasets_own_features(tmp_path, siglip_store, vlm_dir, caplog):
    from phrvla.train import prepare, train_step

    # trained on other data: state 6, one camera at 64 px; the fixture dataset has state 4 and two cameras
    base = _pretrained(vlm_dir, tmp_path / "other")
    with caplog.at_level("INFO", logger="phrvla"):
        run = prepare(_cfg(siglip_store, tmp_path / "o", None, vlm_path=None, policy_path=str(tmp_path / "other")))
    action = base.config.output_features["action"].shape[0]
    assert f"saw cameras ['{WRIST}']; it is fine-tuned on the dataset's" in caplog.text
    assert (
        f"saw states of 6 and actions of {action} dimensions; it is fine-tuned on the dataset's 4 and 4" in caplog.text
    )
    features = run.policy.config.input_features
    assert sorted(features) == sorted([WRIST, "observation.images.front", "observation.state"])
    assert features["observation.state"].shape == (4,)  # zero-padded to max_state_dim, as lerobot does
    theirs = base.state_dict()
    assert all(torch.equal(v, theirs[k]) for k, v in run.policy.state_dict().items() if not k.startswith("future_"))
    m = train_step(run, next(iter(run.loader)), 1)
    assert torch.isfinite(torch.tensor([m["loss_vla"], m["loss_align"]])).all()


def test_pretrained_policy_that_cannot_fit_the_dataset_is_refused(tmp_path, siglip_store, vlm_dir, capsys):
    _pretrained(vlm_dir, tmp_path / "small", max_state_dim=3)  # the dataset's states have 4 dimensions
    base = ["--targets", siglip_store, "--output-dir", tmp_path / "o", "--steps", 1]
    rc, err = _cli(capsys, *base, "--policy-path", tmp_path / "small")
    assert rc == 2 and "expects features of states up to 3 and actions up to 8 dimensions, the dataset has 4" in err
    _pretrained(vlm_dir, tmp_path / "fits")
    rc, err = _cli(capsys, *base, "--policy-path", tmp_path / "fits", "--policy-set", "max_state_dim=16")
    assert rc == 2 and f"weights of {tmp_path / 'fits'} do not fit this SmolVLA config (size mismatch" in err
    # a layer more than the checkpoint has: tensors it lacks, none of another size (was: no test reached this check)
    rc, err = _cli(capsys, *base, "--policy-path", tmp_path / "fits", "--policy-set", "num_vlm_layers=3")
    assert rc == 2 and f"weights of {tmp_path / 'fits'} do not fit SmolVLA (model.vlm_with_expert." in err, err
    shutil.copytree(tmp_path / "fits", tmp_path / "no-weights")  # fits, but its weights are gone
    (tmp_path / "no-weights" / "model.safetensors").unlink()
    rc, err = _cli(capsys, *base, "--policy-path", tmp_path / "no-weights")
    assert rc == 2 and f"cannot load the weights of pretrained policy {tmp_path / 'no-weights'}" in err
    shutil.copytree(tmp_path / "fits", tmp_path / "partial")  # fits, but lacks two tensors: random ones, not loaded
    drop_tensors(tmp_path / "partial" / "model.safetensors", "action_out_proj")
    rc, err = _cli(capsys, *base, "--policy-path", tmp_path / "partial")
    assert rc == 2 and "model.safetensors lacks 2 of the policy's tensors (model.action_out_proj.bias, model." in err
    assert not (tmp_path / "o" / "metrics.jsonl").exists()
    # built around the VLM, the same limits (were: a tensor-size traceback at the first step)
    small = _policy_set((*TINY_POLICY, ("max_state_dim", 3)))
    rc, err = _cli(capsys, *base, "--vlm-path", vlm_dir, *small)
    assert rc == 2 and "the dataset's states have 4 and its actions 4 dimensions, SmolVLA's max_state_dim is 3" in err
    assert "e.g. --policy-set max_state_dim=4 --policy-set max_action_dim=" in err
    with pytest.raises(PhrvlaError, match="exactly one of --policy-path"):
        TrainConfig(targets=siglip_store, output_dir=tmp_path, vlm_path="a", policy_path="b")


def test_heldout_r2_against_its_trivial_predictors(tmp_path, siglip_store, vlm_dir, monkeypatch):
    from phrvla.policy.modeling_phrvla import TARGET as T
    from phrvla.train import heldout_r2, prepare

    run = prepare(_cfg(siglip_store, tmp_path / "r2", vlm_dir))  # episode 2 (rows 19-23) is held out
    assert run.heldout is not None and len(run.heldout.dataset) == 5
    batches = [b[T] for b in run.heldout]  # the held-out targets, in loader order
    answers = iter([])

    def fake(batch, noise=None, time=None):
        return next(answers)

    monkeypatch.setattr(run.policy, "predict_future", fake)
    answers = iter(batches)  # a perfect head
    assert heldout_r2(run)["heldout_r2"] == pytest.approx(1.0)
    answers = iter([torch.zeros_like(b) for b in batches])  # predicting no change = the trivial predictor
    r = heldout_r2(run)
    assert r["heldout_r2"] == pytest.approx(0.0, abs=1e-9) and r["heldout_r2_vs_zero"] == r["heldout_r2"]
    assert r["heldout_steps"] == 3 + 3 + 2 + 1 + 0  # frames 0-4 of the 5-frame episode, steps k = 1..3 inside it
    answers = iter([2 * b for b in batches])  # double the motion: SSE equals the zero predictor's
    assert heldout_r2(run)["heldout_r2"] == pytest.approx(0.0, abs=1e-6)


def test_shuffle_targets_pairs_samples_with_other_samples_targets(siglip_store, dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from phrvla.policy.modeling_phrvla import TARGET as T
    from phrvla.targets import PHRDataset, TargetReader, TargetSpec

    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=2))
    lr = LeRobotDataset(REPO_ID, root=dataset_root, episodes=[0, 1])
    shuffled = PHRDataset(lr, reader, shuffle_seed=1)
    rows = shuffled.target_rows.tolist()
    assert sorted(rows) == list(range(19)) and rows != list(range(19))  # a permutation of the same samples
    for i in (0, 5, 18):
        assert torch.equal(shuffled[i][T], reader(rows[i])[0])


def test_vlm_path_loads_the_vlms_weights_not_random_ones(tmp_path, siglip_store, vlm_dir):
    from safetensors.torch import load_file

    from phrvla.train import prepare

    run = prepare(_cfg(siglip_store, tmp_path / "w", vlm_dir, seed=5))  # a seed unlike the VLM builder's
    saved = load_file(vlm_dir / "model.safetensors")
    key = next(k for k in saved if k.endswith("text_model.embed_tokens.weight"))
    ours = next(p for n, p in run.policy.named_parameters() if n.endswith("text_model.embed_tokens.weight"))
    assert torch.equal(ours.float(), saved[key].to(ours.dtype).float())  # lerobot loads the VLM in bf16
    assert not torch.equal(ours.float(), torch.zeros_like(ours.float()))


def test_resume_with_other_target_settings_is_refused(tmp_path, siglip_store, vlm_dir):
    train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1))
    # the settings that differ, by their flags (was: the whole tuple of six, or dict of four, both ways)
    with pytest.raises(PhrvlaError, match="trained with --lambda 0.02, this command asks for --lambda 0.05; use"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, lambda_align=0.05))
    with pytest.raises(PhrvlaError, match="trained with --horizon 3, --stride 1, this command asks for --horizon 2, "
                       "--stride 2; use"):  # fmt: skip
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, horizon=2, stride=2))
    with pytest.raises(PhrvlaError, match=r"trained with global batch 4, this command asks for global batch 2; a "
                       r"resumed run must repeat them \(the global batch is --batch-size x processes\)"):  # fmt: skip
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, batch_size=2))
    with pytest.raises(PhrvlaError, match="asks for --holdout-episodes 0;"):  # held-out episodes would train
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, holdout_episodes=0))
    with pytest.raises(PhrvlaError, match="trained with --seed 0, this command asks for --seed 3;"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, seed=3))
    with pytest.raises(PhrvlaError, match='trained with --target "dynamics", this command asks for --target "absolu'):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, target_type="absolute"))
    with pytest.raises(PhrvlaError, match='trained with --granularity "patch", this command asks for --granularity'):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, granularity="mean"))
    with pytest.raises(PhrvlaError, match="trained with --shuffle-targets false, this command asks for --shuffle-t"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, shuffle_targets=True))
    with pytest.raises(PhrvlaError, match="the checkpoint is at step 1, --steps 1 leaves nothing to run"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1, resume=True))
    # the policy is the checkpoint's: options that would build another one are refused, not silently unused
    other_lr = (*TINY_POLICY, ("optimizer_lr", 1e-3))
    with pytest.raises(PhrvlaError, match="policy has optimizer_lr=0.0001, this command sets --policy-set opti"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, policy_overrides=other_lr))
    with pytest.raises(PhrvlaError, match=f"policy sees {FRONT}, {WRIST}, this command asks for --policy-cameras"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, policy_cameras=(FRONT,)))
    with pytest.raises(PhrvlaError, match="--policy-set: 'no_such_field' is not a SmolVLA/PHR config field"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True,  # was: an AttributeError
                   policy_overrides=(*TINY_POLICY, ("no_such_field", 1))))  # fmt: skip
    # what the first run was given is accepted: a field given twice (the last wins), its own cameras, and the
    # placeholder cameras SmolVLA adds for `empty_cameras` (were: refused as other values and cameras)
    twice = (*TINY_POLICY, ("optimizer_lr", 1e-3), ("optimizer_lr", dict(TINY_POLICY).get("optimizer_lr", 1e-4)))
    cams = (WRIST, FRONT)
    assert train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True, policy_overrides=twice,
                      policy_cameras=cams))[-1]["step"] == 2  # fmt: skip
    empty = (*TINY_POLICY, ("empty_cameras", 1))
    train(_cfg(siglip_store, tmp_path / "empty", vlm_dir, steps=1, policy_overrides=empty, policy_cameras=(FRONT,)))
    resumed = train(
        _cfg(siglip_store, tmp_path / "empty", vlm_dir, steps=2, resume=True, policy_overrides=empty,
             policy_cameras=(FRONT,))
    )  # fmt: skip
    assert [m["step"] for m in resumed] == [2]


def test_a_resume_from_another_start_is_refused_and_a_moved_vlm_is_named(tmp_path, siglip_store, vlm_dir, monkeypatch):
    monkeypatch.chdir(tmp_path)
    vlm = copy_tree(vlm_dir, tmp_path / "vlm")  # the run's own VLM, which is moved away below
    train(_cfg(siglip_store, tmp_path / "run", "vlm", steps=1))  # given relative
    # the policy is the checkpoint's: another starting point would go unused (was: ignored without a word)
    with pytest.raises(
        PhrvlaError, match=re.escape(f"built from --vlm-path {vlm}, this command gives --vlm-path {vlm_dir};")
    ):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True))
    export = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model"  # `last` kept, not resolved
    with pytest.raises(PhrvlaError, match=re.escape(f"gives --policy-path {export}; a resumed run keeps")):
        train(_cfg(siglip_store, tmp_path / "run", vlm, steps=2, resume=True, vlm_path=None, policy_path=str(export)))
    # the same directory by another path (a relative symbolic link) is the same start
    (tmp_path / "link").symlink_to("vlm")
    assert train(_cfg(siglip_store, tmp_path / "run", "link", steps=2, resume=True))[-1]["step"] == 2
    # from another directory by its absolute path: the policy config holds it absolute (was: as given, relative,
    # and the resume looked for ./vlm there)
    monkeypatch.chdir(tmp_path / "run")
    assert train(_cfg(siglip_store, tmp_path / "run", vlm, steps=3, resume=True))[-1]["step"] == 3
    monkeypatch.chdir(tmp_path)
    vlm.rename(tmp_path / "moved")  # the checkpoint reads the VLM's config and tokenizer from where it was
    with pytest.raises(PhrvlaError, match=re.escape(f"built around the VLM {vlm}: no such directory; put it back")):
        train(_cfg(siglip_store, tmp_path / "run", "vlm", steps=4, resume=True))  # was: "checkpoint is damaged"


def test_resume_from_a_checkpoint_of_another_head_is_refused_not_randomly_filled(tmp_path, siglip_store, vlm_dir):
    from safetensors.torch import load_file, save_file

    train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1))
    weights = tmp_path / "run" / "checkpoints" / "last" / "training_state" / "phrvla_policy" / "model.safetensors"
    state = load_file(weights)
    state["future_head.in_proj.weight"] = state.pop("future_head.kv_proj.weight")  # as an older head named it
    save_file(state, weights)
    with pytest.raises(PhrvlaError, match="does not match this phrvla's policy.*start a new --output-dir"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True))


def _policy_set(overrides) -> list[str]:
    return [a for k, v in overrides for a in ("--policy-set", f"{k}={json.dumps(v)}")]


@pytest.mark.slow
def test_two_accelerate_processes_match_one_process_at_the_same_global_batch(tmp_path, siglip_store, vlm_dir):
    common = [
        "--targets", str(siglip_store), "--vlm-path", str(vlm_dir), "--steps", "3", "--horizon", "3",
        "--num-workers", "0", "--no-progress", *_policy_set(TINY_POLICY),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    train_cli_module = ["-m", "phrvla.cli.train"]
    one = subprocess.run(
        [sys.executable, *train_cli_module, *common, "--batch-size", "4", "--output-dir", str(tmp_path / "one")],
        env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert one.returncode == 0, one.stderr[-2000:]
    a = [json.loads(x) for x in (tmp_path / "one" / "metrics.jsonl").read_text().splitlines()]
    p1 = PHRVLAPolicy.from_pretrained(tmp_path / "one" / "checkpoints" / "last" / "training_state" / "phrvla_policy")
    assert "global batch 4 = 4 x 1 processes" in one.stderr and a[0]["loss"] != a[-1]["loss"]  # training moved
    # the command: accelerate's --cpu launcher starts one process, which starts the 2 (phrvla.launch);
    # --multi_gpu starts them itself (torchrun) and runs on CPU too
    launch = [sys.executable, "-m", "accelerate.commands.launch", "--num_processes", "2", "--num_machines", "1"]
    launch += ["--mixed_precision", "no", "--dynamo_backend", "no"]
    for how in ("--cpu", "--multi_gpu"):
        out = tmp_path / how.strip("-")
        two = subprocess.run(
            [*launch, how, *train_cli_module, *common, "--batch-size", "2", "--output-dir", str(out)],
            env=env, capture_output=True, text=True,
        )  # fmt: skip
        assert two.returncode == 0, two.stderr[-2000:]
        assert "global batch 4 = 2 x 2 processes" in two.stderr, how
        assert two.stdout.count("phrvla-train: step 3") == 1  # one process reports
        b = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        assert [m["step"] for m in b] == [1, 2, 3]  # one metrics file, written once
        for x, y in zip(a, b, strict=True):
            for key in ("loss", "loss_vla", "loss_align", "grad_norm", "heldout_r2"):
                if key in x:
                    assert y[key] == pytest.approx(x[key], rel=1e-3, abs=1e-6), (how, x["step"], key)
        p2 = PHRVLAPolicy.from_pretrained(out / "checkpoints" / "last" / "training_state" / "phrvla_policy")
        for (name, w1), w2 in zip(p1.state_dict().items(), p2.state_dict().values(), strict=True):
            # bf16 weights: a one-ulp rounding difference in a few elements is within tolerance
            torch.testing.assert_close(w2.float(), w1.float(), rtol=1e-2, atol=5e-4, msg=lambda m, n=name: f"{n}: {m}")


def test_the_process_count_is_read_from_the_accelerate_command_line():
    from phrvla.launch import requested_processes

    assert requested_processes(["python", "-m", "accelerate.commands.launch", "--cpu", "--num_processes", "3"]) == 3
    assert requested_processes(["accelerate", "launch", "--num-processes=4", "--cpu", "x.py"]) == 4
    assert requested_processes(["accelerate", "launch", "--cpu", "x.py", "--steps", "5"]) is None


def test_accelerate_cpu_launcher_with_an_unknown_process_count_is_refused(
    tmp_path, siglip_store, vlm_dir, monkeypatch, capsys
):
    # what `accelerate launch --cpu --num_processes 2` hands its single process, here with pytest as the launcher
    monkeypatch.setenv("ACCELERATE_USE_CPU", "True")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    rc = run_cli("phrvla-train", train_cli.main, ["--targets", str(siglip_store), "--vlm-path", str(vlm_dir),
                                                  "--output-dir", str(tmp_path / "x"), "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "--multi_gpu --num_processes N" in err[-1] and "Traceback" not in "".join(err)
    assert not (tmp_path / "x").exists()


def test_a_camera_without_the_observation_prefix_is_kept_out_of_the_policy_or_refused(
    tmp_path, siglip_dir, vlm_dir, capsys
):
    from conftest import precompute

    from phrvla import tiny

    root = tmp_path / "ds"  # lerobot records a camera keyed "top"; its processors drop it from every batch
    tiny.make_dataset(root, repo_id=REPO_ID, spec=tiny.SyntheticSpec(cameras={"top": (48, 64), WRIST: (64, 64)}))
    store = tmp_path / "s.zarr"
    args = ["--dataset", REPO_ID, "--root", root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    assert precompute(*args, "--out", store) == 0
    base = ["--targets", store, "--vlm-path", vlm_dir, "--steps", 1, "--batch-size", 2, "--horizon", 3]
    base += [a for k, v in TINY_POLICY for a in ("--policy-set", f"{k}={json.dumps(v)}")]
    rc, err = _cli(capsys, *base, "--output-dir", tmp_path / "a")
    assert rc == 2 and "camera 'top' has no 'observation.' prefix, and lerobot's processors drop such" in err
    assert not (tmp_path / "a").exists()  # was: trained and exported a policy that never saw the camera
    history = train(_cfg(store, tmp_path / "b", vlm_dir, steps=1, cameras=("top",), policy_cameras=(WRIST,)))
    assert history[0]["loss_align"] > 0  # it still supplies targets


def test_the_start_names_the_episodes_used_and_those_left_out(tmp_path, siglip_store, vlm_dir, capsys):
    import zarr

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    zarr.open_array(store / "meta" / "complete", mode="r+")[2] = False  # episode 2 not precomputed (yet)
    base = ["--targets", store, "--vlm-path", vlm_dir, "--batch-size", 2, "--horizon", 3, "--holdout-episodes", 1]
    base += [a for k, v in TINY_POLICY for a in ("--policy-set", f"{k}={json.dumps(v)}")]
    base += ["--output-dir", tmp_path / "run"]
    rc, err = _cli(capsys, *base, "--steps", 1)
    assert rc == 0
    split = "episodes 0 train (7 frames), 1 held out"
    assert f"{split}; episodes 2 (of the dataset's 3) are not complete in {store}, unused" in err
    zarr.open_array(store / "meta" / "complete", mode="r+")[2] = True  # precomputed since
    rc, err = _cli(capsys, *base, "--steps", 2, "--resume")
    assert rc == 0 and "episodes 0 train (7 frames), 1 held out; 2 complete in the store but not in this resumed" in err
    base[base.index("--holdout-episodes") + 1] = 0
    rc, err = _cli(capsys, *base[:-1], tmp_path / "all", "--steps", 1, "--eval-every", 1)
    assert rc == 0 and "--eval-every 1: this run holds no episode out, so there is no R² to report" in err
    base[base.index("--holdout-episodes") + 1] = 1  # a baseline: no head to score (was: said nothing)
    rc, err = _cli(capsys, *base[:-1], tmp_path / "l0", "--steps", 1, "--eval-every", 1, "--lambda", 0)
    assert rc == 0 and "--eval-every 1: --lambda 0 trains no future head, so there is no R² to report" in err
    assert "heldout" not in (tmp_path / "l0" / "metrics.jsonl").read_text()


def test_policy_cameras_keep_a_target_camera_out_of_the_policy(tmp_path, siglip_store, vlm_dir, capsys):
    from conftest import FRONT

    out = tmp_path / "run"
    history = train(_cfg(siglip_store, out, vlm_dir, steps=1, cameras=(WRIST,), policy_cameras=(FRONT,)))
    assert history[0]["loss_align"] > 0  # the wrist camera is still supervised
    pretrained = out / "checkpoints" / "last" / "pretrained_model"
    features = json.loads((pretrained / "config.json").read_text())["input_features"]
    assert sorted(features) == [FRONT, "observation.state"]  # the policy does not see the wrist camera
    policy = SmolVLAPolicy.from_pretrained(pretrained)
    obs = {
        FRONT: torch.rand(1, 3, 48, 64),
        "observation.state": torch.rand(1, 4),
        "observation.language.tokens": torch.randint(0, 20, (1, 5)),
        "observation.language.attention_mask": torch.ones(1, 5, dtype=torch.bool),
    }
    assert policy.predict_action_chunk(obs).shape == (1, 10, 4)  # runs without a wrist image
    rc, err = _cli(capsys, "--targets", siglip_store, "--vlm-path", vlm_dir, "--output-dir", tmp_path / "o",
                   "--policy-cameras", "observation.images.top")  # fmt: skip
    assert rc == 2 and "--policy-cameras: 'observation.images.top' is not a camera of the dataset" in err
    rc, err = _cli(capsys, "--targets", siglip_store, "--vlm-path", vlm_dir, "--output-dir", tmp_path / "o",
                   "--policy-cameras", f"{FRONT},{FRONT}")  # fmt: skip
    assert rc == 2 and f"--policy-cameras names a camera twice: {FRONT}, {FRONT}" in err


def test_lambda_zero_reads_no_targets(tmp_path, siglip_store, vlm_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from phrvla.train import prepare

    plain = prepare(_cfg(siglip_store, tmp_path / "p", vlm_dir, lambda_align=0.0))
    assert type(plain.loader.dataset) is LeRobotDataset and plain.policy.future_head is None
    assert "phr.target" not in next(iter(plain.loader))  # lerobot's samples only: plain SmolVLA training
    phr = prepare(_cfg(siglip_store, tmp_path / "q", vlm_dir))
    assert "phr.target" in next(iter(phr.loader))


def test_cpu_optimizer_is_lerobots_preset_with_the_fused_kernel(vlm_dir):
    from phrvla import tiny
    from phrvla.policy.configuration_phrvla import PHRVLAConfig
    from phrvla.train import build_optimizer

    torch.manual_seed(0)
    policy = PHRVLAPolicy(PHRVLAConfig(**{**tiny.smolvla_kwargs(vlm_dir, chunk_size=10), **dict(TINY_POLICY)}))
    fused = build_optimizer(policy, "cpu")
    lerobots = policy.config.get_optimizer_preset().build(policy.get_optim_params())  # AdamW's Python loop
    assert all(g["fused"] for g in fused.param_groups) and not any(g["fused"] for g in lerobots.param_groups)
    assert fused.param_groups[0]["lr"] == lerobots.param_groups[0]["lr"] == policy.config.optimizer_lr
    params = [p for p in policy.parameters() if p.requires_grad]
    start = [p.detach().clone() for p in params]
    grads = [torch.randn_like(p) for p in params]
    after = []
    for opt in (fused, lerobots):
        with torch.no_grad():
            for p, p0 in zip(params, start, strict=True):
                p.copy_(p0)
        for _ in range(3):
            for p, g in zip(params, grads, strict=True):
                p.grad = g.clone()
            opt.step()
        after.append([p.detach().clone() for p in params])
    moved = max((a - p0).abs().max().item() for a, p0 in zip(after[0], start, strict=True))
    assert moved > 1e-5  # the steps did update the weights
    for a, b in zip(*after, strict=True):  # and both kernels made the same update
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_resuming_a_checkpoint_saved_without_the_fused_kernel_runs_it(tmp_path, siglip_store, vlm_dir):
    from phrvla.train import prepare

    train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1))
    groups = tmp_path / "run" / "checkpoints" / "last" / "training_state" / "optimizer_param_groups.json"
    saved = json.loads(groups.read_text())
    assert all(g["fused"] for g in saved)
    # as written on a GPU, or before phrvla used the fused kernel: lerobot's loader refused it (a TypeError)
    groups.write_text(json.dumps([{**g, "fused": None} for g in saved]))
    run = prepare(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True))
    assert run.start_step == 1 and all(g["fused"] for g in run.optimizer.param_groups)


def test_threads_option_sets_torch_threads_for_training_and_restores_them(tmp_path, siglip_store, vlm_dir, monkeypatch):
    seen = []
    monkeypatch.setattr("phrvla.train.train", lambda cfg: seen.append(torch.get_num_threads()) or [])
    before = torch.get_num_threads()
    argv = ["--targets", str(siglip_store), "--vlm-path", str(vlm_dir), "--output-dir", str(tmp_path)]
    assert train_cli.main([*argv, "--threads", "1"]) == 0
    assert train_cli.main(argv) == 0
    assert seen == [1, before]  # the option's count while training; torch's default without it
    assert torch.get_num_threads() == before
    with pytest.raises(PhrvlaError, match="--threads must be positive"):
        train_cli.main([*argv, "--threads", "0"])


def test_bf16_autocast_trains_near_the_float32_losses(tmp_path, siglip_store, vlm_dir):
    # the GPU's default (bf16 autocast) asked for on CPU: it must engage (other rounding than float32) and
    # stay close to float32; its own process, as accelerate fixes the precision per process
    fp32 = train(_cfg(siglip_store, tmp_path / "fp32", vlm_dir, steps=2, horizon=3))
    argv = [
        "--targets", str(siglip_store), "--vlm-path", str(vlm_dir), "--steps", "2", "--horizon", "3",
        "--batch-size", "4", "--num-workers", "0", "--no-progress", *_policy_set(TINY_POLICY),
        "--mixed-precision", "bf16", "--output-dir", str(tmp_path / "bf16"),
    ]  # fmt: skip
    run = subprocess.run([sys.executable, "-m", "phrvla.cli.train", *argv], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "mixed precision: bf16" in run.stderr
    bf16 = [json.loads(x) for x in (tmp_path / "bf16" / "metrics.jsonl").read_text().splitlines()]
    a, b = fp32[0]["loss_vla"], bf16[0]["loss_vla"]  # step 1: the same weights and batch, only the arithmetic differs
    assert abs(b - a) > 1e-6 * a and b == pytest.approx(a, rel=0.01)  # float32's reorderings differ by ~1e-7
    # the untrained head predicts zeros (its step-1 alignment loss is the same in any precision); step 2's is not
    assert bf16[1]["loss_align"] == pytest.approx(fp32[1]["loss_align"], rel=0.01)
    assert all(torch.isfinite(torch.tensor(m["loss"])) for m in bf16) and bf16[1]["loss"] != bf16[0]["loss"]


def test_another_precision_in_the_same_process_is_refused_in_one_line():
    from phrvla.train import make_accelerator

    make_accelerator("cpu", "no")  # what every in-process run of the tests uses
    with pytest.raises(PhrvlaError, match="'bf16' asked for, but an earlier training in this process set accelerate"):
        make_accelerator("cpu", "bf16")


def test_another_device_in_the_same_process_is_refused_in_one_line(monkeypatch):
    import accelerate.state

    from phrvla.train import make_accelerator

    # accelerate would keep a CPU state on the CPU silently when asked for the GPU (it checks only cpu=True)
    for first, then in (("cpu", "cuda"), ("cuda", "cpu")):
        fixed = {"_mixed_precision": "no", "device": torch.device(first)}  # an earlier training's state
        monkeypatch.setattr(accelerate.state.AcceleratorState, "_shared_state", fixed)
        match = f"device '{then}' asked for, but an earlier training in this process set accelerate to '{first}'"
        with pytest.raises(PhrvlaError, match=match):
            make_accelerator(then, "no")


def test_one_gpu_named_for_several_processes_is_refused_in_one_line(monkeypatch):
    from phrvla.train import make_accelerator

    monkeypatch.setenv("WORLD_SIZE", "2")  # as accelerate launch sets it for each of its processes
    with pytest.raises(PhrvlaError, match="^--device cuda:1 names one GPU, but accelerate launch gives each process"):
        make_accelerator("cuda:1", "no")


def test_a_gpu_index_the_machine_lacks_is_refused_in_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(PhrvlaError, match=r"^--device cuda:2: this machine has 2 GPU\(s\), cuda:0 to cuda:1$"):
        _cfg(tmp_path / "s.zarr", tmp_path / "o", tmp_path, device="cuda:2")  # was: a CUDA traceback at the first step
    assert _cfg(tmp_path / "s.zarr", tmp_path / "o", tmp_path, device="cuda:1").device == "cuda:1"


def test_a_precision_the_device_lacks_is_refused_in_one_line(monkeypatch):
    import accelerate

    from phrvla.train import make_accelerator

    def no_bf16(**kwargs):  # what accelerate says on a GPU without bf16
        raise ValueError("bf16 mixed precision requires PyTorch >= 1.10 and a supported device.")

    monkeypatch.setattr(accelerate, "Accelerator", no_bf16)
    monkeypatch.setattr(accelerate.state.AcceleratorState, "_shared_state", {})  # as in a fresh process
    with pytest.raises(PhrvlaError, match="'bf16' is not available here .*; pass --mixed-precision no"):
        make_accelerator("cuda", "bf16")


def test_loader_workers_and_their_recycled_buffers_train_exactly_as_in_process_reads(tmp_path, siglip_store, vlm_dir):
    # the workers write targets into buffers that each step releases: one refilled too early changes a loss
    # stride 2: float32 differences, which the step reads in the buffer itself (float16 ones it copies to float32)
    for stride in (1, 2):
        runs = [
            train(_cfg(siglip_store, tmp_path / f"s{stride}w{w}", vlm_dir, steps=10, num_workers=w, stride=stride))
            for w in (0, 2)
        ]
        losses = [[(m["loss_vla"], m["loss_align"]) for m in history] for history in runs]
        assert losses[0] == losses[1] and len(set(losses[0])) == 10
    saved = tmp_path / "s2w0" / "checkpoints" / "last" / "training_state" / "phrvla_policy" / "config.json"
    assert json.loads(saved.read_text())["target_stride"] == 2  # the run's policy records the stride it trained at
    assert train(_cfg(siglip_store, tmp_path / "s2w0", vlm_dir, steps=11, stride=2, resume=True))[-1]["step"] == 11
    with pytest.raises(PhrvlaError, match=r"horizon x stride .*12.* frames is longer than the action chunk \(10\)"):
        train(_cfg(siglip_store, tmp_path / "long", vlm_dir, steps=1, horizon=4, stride=3))  # 4 x 3 > chunk of 10


def test_default_target_camera_is_the_wrist_like_one(caplog):
    from phrvla.train import default_target_camera

    assert default_target_camera(["observation.images.front", "observation.images.wrist"]) == "observation.images.wrist"
    assert default_target_camera(["observation.images.top", "observation.images.Gripper"]) == (
        "observation.images.Gripper"
    )
    assert default_target_camera(["observation.images.image", "observation.images.wrist_image"]).endswith("wrist_image")
    assert default_target_camera(["observation.images.top"]) == "observation.images.top" and not caplog.records
    assert default_target_camera(["observation.images.top", "observation.images.side"]) == "observation.images.top"
    assert "no wrist-like camera" in caplog.text and "--camera" in caplog.text


def test_too_few_episodes_to_hold_out_is_said(tmp_path, siglip_store, vlm_dir, caplog):
    from phrvla.train import prepare

    run = prepare(_cfg(siglip_store, tmp_path / "r", vlm_dir, holdout_episodes=3))  # the store has 3 episodes
    assert run.heldout is None and len(run.loader.batch_sampler) == 4
    assert "no held-out R² of the head: --holdout-episodes 3 would leave none of the 3 complete episodes" in caplog.text
    assert "so all of them train" in caplog.text


def test_a_target_array_the_store_lacks_is_refused(tmp_path, siglip_store, vlm_dir, capsys):
    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    shutil.rmtree(store / WRIST / "delta_mean")  # e.g. a store written without mean latents
    base = ["--targets", store, "--vlm-path", vlm_dir, "--output-dir", tmp_path / "o", "--steps", 1]
    rc, err = _cli(capsys, *base, "--camera", WRIST, "--granularity", "mean")
    assert rc == 2 and f"target store {store} is incomplete: missing '{WRIST}/delta_mean'; recreate it with" in err
    assert (store / WRIST / "patch").is_dir()  # nothing else was touched


def test_resume_keeps_the_checkpoints_target_camera(tmp_path, siglip_store, vlm_dir):
    from conftest import FRONT

    train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1, cameras=(FRONT,)))  # not the default camera
    resumed = train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, resume=True))  # no camera given
    assert [m["step"] for m in resumed] == [2]
    saved = json.loads((tmp_path / "run/checkpoints/last/training_state/phrvla_policy/config.json").read_text())
    assert saved["target_cameras"] == [FRONT]


def test_absolute_targets_are_scored_against_the_mean_training_target(tmp_path, siglip_store, vlm_dir, monkeypatch):
    import numpy as np
    import zarr

    from phrvla.policy.modeling_phrvla import TARGET as T
    from phrvla.train import heldout_r2, prepare

    run = prepare(_cfg(siglip_store, tmp_path / "abs", vlm_dir, target_type="absolute", cameras=(WRIST,)))
    # independent mean: the stored latents s_{t+k} of every training frame t (episodes 0-1: rows 0-6, 7-18), k = 1..3
    patch = zarr.open_group(siglip_store, mode="r")[WRIST]["patch"][:].astype(np.float64)
    episodes = ((0, 6), (7, 18))
    rows = [t + k for first, last in episodes for t in range(first, last + 1) for k in (1, 2, 3) if t + k <= last]
    np.testing.assert_allclose(run.target_mean.numpy(), patch[rows].mean(0), rtol=0, atol=1e-5)
    batches = [b[T] for b in run.heldout]
    answers = iter([])
    monkeypatch.setattr(run.policy, "predict_future", lambda batch, noise=None, time=None: next(answers))
    answers = iter([run.target_mean.expand_as(b).clone() for b in batches])  # the trivial predictor of absolutes
    r = heldout_r2(run)
    assert r["heldout_r2"] == r["heldout_r2_vs_mean"] == pytest.approx(0.0, abs=1e-6)
    assert r["heldout_r2_vs_zero"] > 0.5  # the mean latent is far better than predicting zeros
    answers = iter(batches)
    assert heldout_r2(run)["heldout_r2"] == pytest.approx(1.0)


def test_the_export_with_its_saved_processors_acts_as_the_trained_policy(tmp_path, siglip_store, vlm_dir):
    # as lerobot-eval loads a checkpoint: the policy and its processors from pretrained_model/ alone
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from phrvla.policy.modeling_phrvla import TARGET as T
    from phrvla.policy.modeling_phrvla import TARGET_MASK as M
    from phrvla.train import prepare, save, train_step

    run = prepare(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2))
    for step, batch in enumerate(run.loader, start=1):
        train_step(run, batch, step)
    out = save(run, 2) / "pretrained_model"
    config = PreTrainedConfig.from_pretrained(out)
    loaded = SmolVLAPolicy.from_pretrained(out, config=config)
    pre, post = make_pre_post_processors(policy_cfg=config, pretrained_path=str(out))
    lerobot_samples = run.loader.dataset.dataset  # raw samples: unnormalised state, task strings
    raw = torch.utils.data.default_collate([lerobot_samples[i] for i in (0, 9)])
    assert T not in raw and M not in raw
    noise = torch.randn(2, 10, 8)
    run.policy.eval()
    want = run.postprocessor(run.policy.predict_action_chunk(run.preprocessor(dict(raw)), noise=noise))
    got = post(loaded.predict_action_chunk(pre(dict(raw)), noise=noise))
    assert want.shape == (2, 10, 4) and torch.equal(want, got)
    assert not torch.equal(got, loaded.predict_action_chunk(pre(dict(raw)), noise=noise))  # the stats were applied


def test_frames_changed_in_place_are_refused_a_moved_dataset_is_not(
    tmp_path, siglip_store, dataset_root, siglip_dir, vlm_dir, capsys
):
    import zarr
    from conftest import LENGTHS

    from phrvla import tiny

    redone = tmp_path / "redone"  # the same episodes, lengths, tasks and info.json; its videos re-recorded
    tiny.make_dataset(redone, repo_id=REPO_ID, spec=tiny.SyntheticSpec(episode_lengths=LENGTHS, seed=1))
    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    zarr.open_array(store / "meta" / "complete", mode="r+")[2] = False
    base = ["--dataset", REPO_ID, "--encoder", "siglip", "--encoder-path", siglip_dir, "--out", store]
    assert precompute(*base, "--root", redone) == 2  # was: resumed, episode 2's latents from the other frames
    err = capsys.readouterr().err
    assert "was made with other frames of episodes 0, 1: their video or image files have changed since" in err
    # another recording of the same layout, not only re-encoded videos: --overwrite would replace a good store
    elsewhere = f"or {redone} is another recording than the store's dataset ({REPO_ID} at {dataset_root}, still there)"
    assert elsewhere in err
    with pytest.raises(PhrvlaError, match="holds the latents of other frames of episodes 0, 1, 2: their video or") as e:
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1, root=str(redone)))  # was: trained on them
    assert elsewhere + ": then give its --root" in str(e.value)
    assert inspect(siglip_store, "--check", "--root", redone) == 1
    out = capsys.readouterr().out
    assert "episodes 0, 1, 2 were computed from other frames" in out and elsewhere in out
    moved = copy_tree(dataset_root, tmp_path / "moved")  # the same files elsewhere: the same frames
    video = next((moved / "videos" / FRONT).rglob("*.mp4"))
    hidden = video.rename(tmp_path / "hidden.mp4")  # was: lerobot's hub download and its traceback, no file named
    with pytest.raises(PhrvlaError, match=f"dataset {moved} is incomplete: {video.relative_to(moved)} is missing"):
        train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1, root=str(moved)))
    hidden.rename(video)
    assert precompute(*base, "--root", moved) == 0
    assert TargetStore.open(store).complete().all()
    assert inspect(store, "--check", "--root", moved) == 0


def test_episodes_too_short_for_the_stride_are_not_scored_and_a_run_they_leave_no_signal_is_refused(
    tmp_path, siglip_store, vlm_dir, caplog
):
    # held out: episode 2, of 5 frames, holds no step inside itself at stride 5 (was: held-out R² 1.0, from 0 / 0)
    history = train(_cfg(siglip_store, tmp_path / "a", vlm_dir, steps=1, horizon=1, stride=5))
    assert "heldout_r2" not in history[-1] and history[-1]["loss_align"] > 0  # the training samples have steps
    assert "no held-out R² of the head: the held-out episodes 2 have at most 5 frame(s)" in caplog.text
    # no training sample has one (episodes of 7 and 12 frames, stride 12): refused (was: trained on, loss_align 0)
    long_chunk = (*TINY_POLICY, ("chunk_size", 20))
    with pytest.raises(PhrvlaError, match=r"longest training episode has 12 frame\(s\), and --stride 12 needs at le"):
        train(_cfg(siglip_store, tmp_path / "b", vlm_dir, steps=1, horizon=1, stride=12, policy_overrides=long_chunk))


def test_the_frame_sizes_smolvlm_takes_are_those_its_patch_grid_and_pixel_shuffle_take(vlm_dir):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from transformers import AutoConfig

    from phrvla.policy.configuration_phrvla import PHRVLAConfig
    from phrvla.policy_build import check_image_size

    def check(resize, cameras=None):
        features = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *hw)) for k, hw in (cameras or {}).items()}
        config = PHRVLAConfig(vlm_model_name=str(vlm_dir), resize_imgs_with_padding=resize, input_features=features)
        check_image_size(config, AutoConfig.from_pretrained(vlm_dir))

    # the tiny VLM: 16-pixel patches, pixel shuffle by 2; leftover pixels are dropped by the patch convolution
    for fits in ((64, 64), (72, 64), (40, 40), (128, 128)):  # 4 x 4, 4 x 4, 2 x 2, 8 x 8 patches
        check(fits)
    for bad, grid in (((48, 48), "3 x 3"), ((8, 8), "0 x 0"), ((64, 32), "2 x 4")):
        with pytest.raises(PhrvlaError, match=f"make {grid} patches of 16 pixels"):
            check(bad)
    check(None, {WRIST: (64, 64)})  # no resize: each camera at its own size
    with pytest.raises(PhrvlaError, match=f"^{FRONT}: frames of height 48 and width 64 make 3 x 4 patches"):
        check(None, {WRIST: (64, 64), FRONT: (48, 64)})


def test_torchrun_gives_the_failed_process_exit_code_without_a_traceback(capfd):
    import signal
    import threading

    from phrvla.launch import torchrun

    # one write each (print's pieces of two processes interleave on the shared stderr)
    code = "import os, sys; os.write(2, f\"rank {os.environ['RANK']} failed\\n\".encode()); sys.exit(3)"
    before = dict(os.environ), signal.getsignal(signal.SIGINT), threading.current_thread().name
    rc = torchrun(
        ["--nproc_per_node", "2", "--nnodes", "1", "--master_port", "0", "--no-python", sys.executable, "-c", code]
    )
    err = capfd.readouterr().err
    assert rc == 3 and "rank 0 failed" in err and "rank 1 failed" in err
    assert "Traceback" not in err and "ChildFailedError" not in err and "FAILED" not in err
    # torchrun sets OMP_NUM_THREADS=1, signal handlers that raise and the thread's name: all put back
    assert (dict(os.environ), signal.getsignal(signal.SIGINT), threading.current_thread().name) == before


@pytest.mark.slow
def test_bad_input_under_accelerate_launch_quiet_is_one_line_per_process(tmp_path):
    launch = [sys.executable, "-m", "accelerate.commands.launch", "-q", "--num_processes", "2", "--num_machines", "1"]
    launch += ["--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "0"]
    launch += ["--cpu", "-m", "phrvla.cli.train"]
    missing = tmp_path / "missing.zarr"
    r = subprocess.run(
        [*launch, "--targets", str(missing), "--vlm-path", str(tmp_path)], capture_output=True, text=True
    )
    # the line once per process that got to say it (torchrun stops the others once the first has failed; two
    # processes' lines may interleave on stderr), and no other error
    said = r.stderr.count(f"phrvla-train: error: target store {missing} does not exist")
    assert r.returncode != 0 and 1 <= said == r.stderr.count("error:") <= 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]


def test_gradient_accumulation_asked_for_by_the_environment_is_refused(tmp_path, siglip_store, vlm_dir):
    # accelerate reads it from the environment (`accelerate launch --gradient_accumulation_steps 4` sets it) and
    # then divides every loss by it in backward: silently smaller steps and a looser clip
    env = {**os.environ, "ACCELERATE_GRADIENT_ACCUMULATION_STEPS": "4"}
    cmd = [sys.executable, "-m", "phrvla.cli.train", "--targets", str(siglip_store), "--vlm-path", str(vlm_dir)]
    cmd += ["--steps", "1", *_policy_set(TINY_POLICY), "--no-progress"]  # a regression trains one tiny step
    r = subprocess.run([*cmd, "--output-dir", str(tmp_path / "o")], env=env, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith(
        "phrvla-train: error: accelerate asks for gradient accumulation over 4 steps"
    )
    assert not (tmp_path / "o").exists()


def test_a_resume_after_the_datasets_stats_changed_is_refused(tmp_path, siglip_store, dataset_root, vlm_dir):
    # the fingerprint (info.json, episode table) leaves out meta/stats.json: recomputed stats would silently
    # renormalise a resumed run's states and actions
    data = shutil.copytree(dataset_root, tmp_path / "data")
    cfg = _cfg(siglip_store, tmp_path / "run", vlm_dir, steps=2, save_every=1, dataset=REPO_ID, root=data)
    resumed = replace(cfg, steps=3, resume=True)
    train(cfg)
    stats_file = data / "meta" / "stats.json"
    stats = json.loads(stats_file.read_text())
    stats["observation.state"]["mean"] = [m + 1.0 for m in stats["observation.state"]["mean"]]
    stats_file.write_text(json.dumps(stats))
    with pytest.raises(PhrvlaError, match=r"^--resume: the dataset's normalisation stats \(.*stats.json\) are not"):
        train(resumed)
    stats_file.write_text(json.dumps({**stats, "observation.state": json.loads(
        (dataset_root / "meta" / "stats.json").read_text())["observation.state"]}))  # fmt: skip
    assert [m["step"] for m in train(resumed)] == [3]  # the same stats again: it resumes


def test_another_dataset_named_without_a_root_is_read_from_lerobots_cache(
    tmp_path, siglip_store, split_dataset_root, vlm_dir, monkeypatch, capsys
):
    # was: --dataset without --root only relabelled the store's recorded dataset, so training and --check went on
    # with it, whatever the user named
    import lerobot.utils.constants

    cache = tmp_path / "cache"
    shutil.copytree(split_dataset_root, cache / "phrvla" / "split")
    monkeypatch.setattr(lerobot.utils.constants, "HF_LEROBOT_HOME", cache)
    with pytest.raises(PhrvlaError, match=f"was computed from another dataset .* than {cache / 'phrvla' / 'split'}"):
        prepare(_cfg(siglip_store, tmp_path / "o", vlm_dir, dataset="phrvla/split"))
    assert inspect(siglip_store, "--check", "--dataset", "phrvla/split") == 1
    assert "dataset fingerprint differs" in capsys.readouterr().out
    # the recorded repo id alone stays at the recorded root
    assert inspect(siglip_store, "--check", "--dataset", REPO_ID) == 0


def test_a_dataset_without_stats_trains_and_says_so(tmp_path, siglip_store, dataset_root, vlm_dir, caplog):
    # lerobot reads a missing meta/stats.json as no stats, and its normaliser then leaves the values as they are
    data = shutil.copytree(dataset_root, tmp_path / "data")
    (data / "meta" / "stats.json").unlink()
    history = train(_cfg(siglip_store, tmp_path / "run", vlm_dir, steps=1, dataset=REPO_ID, root=data))
    assert [m["step"] for m in history] == [1] and math.isfinite(history[0]["loss"])
    # was: without a word
    assert "has no normalisation stats for observation.state, action (meta/stats.json): SmolVLA trains on them" in (
        caplog.text
    )
    stats = json.loads((Path(dataset_root) / "meta" / "stats.json").read_text())
    kept = {k: v for k, v in stats.items() if not k.startswith("observation.images.")}  # SmolVLA leaves images be
    assert len(kept) < len(stats)
    (data / "meta" / "stats.json").write_text(json.dumps(kept))
    caplog.clear()
    train(_cfg(siglip_store, tmp_path / "run2", vlm_dir, steps=1, dataset=REPO_ID, root=data))
    assert "normalisation stats" not in caplog.text
