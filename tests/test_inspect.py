"""`phrvla-inspect`: summaries of datasets and stores, and `--check` catching what is wrong."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import FRONT, LENGTHS, REPO_ID, WRIST, copy_tree, inspect


def _json(capsys, *args) -> tuple[int, dict]:
    rc = inspect(*args, "--json")
    return rc, json.loads(capsys.readouterr().out)


def test_dataset_summary(dataset_root, capsys):
    rc, s = _json(capsys, dataset_root)
    assert rc == 0 and s["kind"] == "dataset"
    assert (s["episodes"], s["frames"], s["fps"]) == (3, sum(LENGTHS), 10)
    assert s["episode_length"] == {"min": 5, "max": 12, "mean": round(sum(LENGTHS) / 3, 1)}
    assert s["cameras"][WRIST] == {"height": 64, "width": 64, "stored_as": "video", "codec": "av1"}
    assert s["cameras"][FRONT]["height"] == 48 and s["cameras"][FRONT]["width"] == 64
    assert s["tasks"] == {"move the square (0)": 2, "move the square (1)": 1}
    assert inspect(dataset_root) == 0
    text = capsys.readouterr().out
    assert (
        "episodes 3, frames 24, fps 10" in text and "64x48 (W x H) video av1" in text
    )  # the front camera: 48 high, 64 wide
    rc, s = _json(capsys, REPO_ID, "--root", dataset_root)  # a repo id at --root (was: --root ignored, "not at")
    assert rc == 0 and (s["repo_id"], s["episodes"], s["frames"]) == (REPO_ID, 3, sum(LENGTHS))


def test_store_summary(siglip_store, capsys):
    rc, s = _json(capsys, siglip_store)
    assert rc == 0 and s["kind"] == "store"
    assert s["coverage"] == {
        "episodes_complete": 3, "episodes_total": 3, "frames_filled": 24, "frames_total": 24, "being_written": False,
        "being_read": False,
        "files_lost": 0,
    }  # fmt: skip
    patch = s["cameras"][WRIST]["patch"]
    assert patch["shape"] == [24, 16, 32] and patch["chunks"] == [4, 16, 32] and patch["shards"] == [8, 16, 32]
    assert patch["bytes_raw"] == 24 * 16 * 32 * 2
    on_disk = sum(f.stat().st_size for f in (siglip_store / WRIST / "patch").rglob("*") if f.is_file())
    assert patch["bytes_on_disk"] == on_disk
    assert patch["compression_ratio"] == round(patch["bytes_raw"] / on_disk, 3)
    arrays = [v for c in s["cameras"].values() for v in c.values()]
    targets = sum(v["bytes_on_disk"] for v in arrays)
    assert s["bytes_targets_on_disk"] == targets < s["bytes_on_disk"]  # the whole store holds meta/ too
    assert s["compression_ratio"] == round(sum(v["bytes_raw"] for v in arrays) / targets, 3)
    assert s["encoder"]["random_init"] is True and s["dtype"] == "float16"
    assert inspect(siglip_store) == 0
    assert "WARNING: randomly initialised encoder" in capsys.readouterr().out


def test_check_accepts_a_good_store(siglip_store, capsys):
    rc, s = _json(capsys, siglip_store, "--check")
    assert rc == 0 and s["check"] == {"ok": True, "problems": []}


def test_check_shows_its_progress_unless_told_not_to(siglip_store, capsys):
    assert inspect(siglip_store, "--check") == 0
    assert "segment" in capsys.readouterr().err  # tqdm's bar: check: 100%| ... segment/s
    assert inspect(siglip_store, "--check", "--no-progress") == 0
    out = capsys.readouterr()
    assert "segment" not in out.err and "check: OK" in out.out


def _tampered(tmp_path, siglip_store, edit) -> str:
    store = copy_tree(siglip_store, tmp_path / "bad.zarr")
    edit(zarr.open_group(store, mode="r+"))
    return store


def test_check_finds_a_wrong_delta(tmp_path, siglip_store, capsys):
    def edit(g):
        d = g[WRIST]["delta_patch"][:]
        d[9, 3, 5] += 0.5
        g[WRIST]["delta_patch"][:] = d

    rc, s = _json(capsys, _tampered(tmp_path, siglip_store, edit), "--check")
    assert rc == 1 and s["check"]["problems"] == [f"episode 1, camera {WRIST}: delta_patch is not s[t+1] - s[t]"]


def test_check_finds_a_nonzero_delta_at_an_episode_end(tmp_path, siglip_store, capsys):
    def edit(g):
        d = g[FRONT]["delta_mean"][:]
        d[LENGTHS[0] - 1, 0] = 1e-3
        g[FRONT]["delta_mean"][:] = d

    rc, s = _json(capsys, _tampered(tmp_path, siglip_store, edit), "--check")
    assert rc == 1
    assert f"episode 0, camera {FRONT}: delta_mean is not 0 on the episode's last frame" in s["check"]["problems"]


def test_check_finds_nan_in_a_complete_episode_and_a_wrong_mean(tmp_path, siglip_store, capsys):
    def edit(g):
        p = g[WRIST]["patch"][:]
        p[20, 0, 0] = np.nan
        g[WRIST]["patch"][:] = p
        m = g[FRONT]["mean"][:]
        m[2] += 0.25
        g[FRONT]["mean"][:] = m

    rc, s = _json(capsys, _tampered(tmp_path, siglip_store, edit), "--check")
    assert rc == 1
    assert f"episode 2, camera {WRIST}: non-finite values in patch" in s["check"]["problems"]
    assert f"episode 0, camera {FRONT}: mean is not patch averaged over patches" in s["check"]["problems"]


def test_check_finds_a_wrong_mask_and_a_changed_dataset(tmp_path, siglip_store, dataset_root, capsys):
    def edit(g):
        g["meta"]["delta_valid"][LENGTHS[0] - 1] = True

    store = _tampered(tmp_path, siglip_store, edit)
    changed = copy_tree(dataset_root, tmp_path / "changed")
    info = json.loads((changed / "meta" / "info.json").read_text())
    info["robot_type"] = "another robot"
    (changed / "meta" / "info.json").write_text(json.dumps(info))
    rc, s = _json(capsys, store, "--check", "--root", changed, "--dataset", REPO_ID)
    assert rc == 1
    problems = s["check"]["problems"]
    assert any(p.startswith("dataset fingerprint differs") for p in problems)
    assert "meta/delta_valid does not mark exactly the last frame of every episode invalid" in problems


def test_check_on_a_dataset_and_a_missing_path_are_errors(dataset_root, tmp_path, capsys):
    assert inspect(dataset_root, "--check") == 2
    assert "--check validates a target store" in capsys.readouterr().err
    assert inspect(tmp_path / "nothing") == 2
    assert "does not exist" in capsys.readouterr().err


def _damaged(tmp_path, siglip_store, edit):
    store = copy_tree(siglip_store, tmp_path / "damaged.zarr")
    edit(store)
    return store


def _truncate(path, size=10):
    path.write_bytes(path.read_bytes()[:size])


def _advice(store) -> str:
    return f"; delete the whole store (rm -r {store}) and run phrvla-precompute again, or restore it from a copy"


def test_check_reports_a_truncated_shard_as_a_problem(tmp_path, siglip_store, capsys):
    store = _damaged(tmp_path, siglip_store, lambda s: _truncate(s / WRIST / "patch" / "c" / "1" / "0" / "0"))
    rc, s = _json(capsys, store, "--check")
    assert rc == 1
    assert s["check"]["problems"] == [  # too short for its shard index, which zarr would read as NaN fill
        f"target store {store} is damaged: {WRIST}/patch file c/1/0/0 (rows 8-15) is truncated (10 bytes)"
        + _advice(store)
    ]


def test_check_reports_a_lost_or_corrupt_shard_once_and_readably(tmp_path, siglip_store, capsys):
    def edit(s):
        (s / WRIST / "patch" / "c" / "0" / "0" / "0").unlink()  # rows of episodes 0 and 1
        for k in ("1", "2"):
            (s / FRONT / "delta_mean" / "c" / k / "0").unlink()
        _truncate(s / FRONT / "delta_patch" / "c" / "0" / "0" / "0", 100)  # its index intact in size, not in crc32c

    store = _damaged(tmp_path, siglip_store, edit)
    rc, s = _json(capsys, store, "--check")
    assert rc == 1
    assert s["check"]["problems"] == [
        f"target store {store} is damaged: {WRIST}/patch file c/0/0/0 (rows 0-7) is missing, though it holds rows of "
        "complete episodes" + _advice(store),
        f"target store {store} is damaged: {FRONT}/delta_mean files c/1/0 (rows 8-15), c/2/0 (rows 16-23) are "
        "missing, though they hold rows of complete episodes" + _advice(store),
        f"target store {store} is damaged: {FRONT}/delta_patch file c/0/0/0 (rows 0-7) is truncated or corrupt "
        "(ValueError: Stored and computed checksum do not match)" + _advice(store),
    ]  # was: "non-finite values in patch" per episode, and the corrupt shard once per episode, with raw crc bytes
    assert inspect(store) == 0  # the summary points at --check (was: "3/3 episodes" and nothing else)
    out = capsys.readouterr().out
    assert "WARNING: 3 files holding rows of complete episodes are missing or cut short: run phrvla-inspect" in out


def _broken_json(s):
    (s / WRIST / "mean" / "zarr.json").write_text("{")


def _without(*keys):
    def edit(s):
        meta = json.loads((s / "zarr.json").read_text())
        for key in keys:
            del meta["attributes"][key]
        (s / "zarr.json").write_text(json.dumps(meta))

    return edit


def _attrs(edit):
    """An edit of the root attributes, as a hand edit of zarr.json would make it."""

    def apply(s):
        meta = json.loads((s / "zarr.json").read_text())
        edit(meta["attributes"])
        (s / "zarr.json").write_text(json.dumps(meta))

    return apply


def _array_dtype(s):
    meta = json.loads((s / WRIST / "patch" / "zarr.json").read_text())
    meta["data_type"] = "float32"
    (s / WRIST / "patch" / "zarr.json").write_text(json.dumps(meta))


def _cut_before_the_format(s):
    text = (s / "zarr.json").read_text()
    (s / "zarr.json").write_text(text[: text.index('"phrvla-targets"')])


@pytest.mark.parametrize(
    ("edit", "what"),
    [
        (lambda s: _truncate(s / "meta" / "complete" / "c" / "0", 3), "reading meta/complete failed (RuntimeError: "),
        (_broken_json, "its array metadata cannot be read (JSONDecodeError: "),
        (_without("num_frames"), "its root attributes lack num_frames"),
        (_without("encoder"), "its root attributes lack encoder"),  # was: KeyError: 'encoder'
        (_without("dataset", "encoder"), "its root attributes lack dataset, encoder"),
        # each was a KeyError or TypeError traceback (under --check too, after the check), or a resume with other
        # weights (no weights_sha256 to compare), or a wrong message
        (_attrs(lambda a: a["encoder"].pop("name")), "its root attributes lack encoder.name"),
        (_attrs(lambda a: a["encoder"].pop("weights_sha256")), "its root attributes lack encoder.weights_sha256"),
        (_attrs(lambda a: a["dataset"].pop("fingerprint")), "its root attributes lack dataset.fingerprint"),
        (_attrs(lambda a: a["layout"].pop("shard_rows")), "its root attributes lack layout.shard_rows"),
        (_attrs(lambda a: a.update(dataset=None)), "its root attribute dataset is null, not a table"),
        (_attrs(lambda a: a.update(encoder="siglip")), 'its root attribute encoder is "siglip", not a table'),
        (_attrs(lambda a: a.update(dtype="bfloat16")), 'its dtype "bfloat16" is neither float16 nor float32'),
        (_attrs(lambda a: a.update(format_version="3")), 'its format_version "3" is not a version number'),
        (_array_dtype, f"{WRIST}/patch holds float32, but the store says float16"),
        # a lost chunk of the episode table reads as 0s (was: every episode starting at row 0, trained across
        # episode boundaries; or blamed on changed videos)
        *(
            (lambda s, a=name: (s / "meta" / a / "c" / "0").unlink(), "its episode table (meta/episode_index, ")
            for name in ("first_index", "episode_index")
        ),
        (lambda s: (s / "zarr.json").write_text(""), "its root zarr.json is empty"),  # was: "neither a ... store"
        (_cut_before_the_format, "its root zarr.json has no format 'phrvla-targets' (cut short or overwritten)"),
        (lambda s: (s / "zarr.json").unlink(), "its root zarr.json is missing"),
    ],
)
def test_a_damaged_store_is_one_line_and_a_check_problem(tmp_path, siglip_store, edit, what, capsys):
    store = _damaged(tmp_path, siglip_store, edit)
    assert inspect(store) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith(f"phrvla-inspect: error: target store {store} is damaged: {what}")
    assert inspect(store, "--check") == 1
    out = capsys.readouterr().out
    assert out.startswith(f"check: 1 problem\n  - target store {store} is damaged: {what}")


def test_check_says_how_many_episodes_it_checked_and_finds_lost_completion_flags(tmp_path, siglip_store, capsys):
    assert inspect(siglip_store, "--check") == 0
    assert "check: OK (3 of 3 episodes complete; only complete episodes are checked)" in capsys.readouterr().out
    store = _damaged(tmp_path, siglip_store, lambda s: (s / "meta" / "complete" / "c" / "0").unlink())
    rc, s = _json(capsys, store, "--check")
    assert rc == 1 and s["coverage"]["episodes_complete"] == 0
    assert s["check"]["problems"] == [
        "meta/complete has lost its chunk file: every episode reads as incomplete, complete ones included; "
        "re-run phrvla-precompute to recompute them"
    ]


def test_a_reader_that_stops_early_ends_the_output_quietly(siglip_store):
    read, write = os.pipe()
    os.close(read)  # as `phrvla-inspect STORE | head -1` once head has its line: every write fails
    cli = Path(sys.executable).parent / "phrvla-inspect"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # a pipe's stdout is buffered then
    for unbuffered in ({}, {"PYTHONUNBUFFERED": "1"}):
        proc = subprocess.run(
            [cli, siglip_store], stdout=write, stderr=subprocess.PIPE, text=True, timeout=120, env=env | unbuffered
        )
        assert proc.returncode == 141 and proc.stderr == ""  # was: a BrokenPipeError traceback, or exit 120
    os.close(write)


def test_a_mistyped_path_that_reads_like_a_repo_id_says_it_is_no_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert inspect("runs/nonexist") == 2
    assert "runs/nonexist is no path here, and as a dataset repo id: dataset 'runs/nonexist' is not at" in (
        capsys.readouterr().err
    )  # was: only the hub's refusal, as if a dataset had been meant
    for missing in ("stores/nothere.zarr", "./runs/nonexist"):  # no repo id: never looked up on the hub
        assert inspect(missing) == 2
        assert f"error: {missing} does not exist; pass a target store" in capsys.readouterr().err


def test_a_store_whose_dataset_moved_says_so_in_its_summary(tmp_path, siglip_store, capsys):
    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    meta = json.loads((store / "zarr.json").read_text())
    meta["attributes"]["dataset"]["root"] = str(tmp_path / "gone")  # recorded where it no longer is
    (store / "zarr.json").write_text(json.dumps(meta))
    assert inspect(store) == 0
    assert f"at {tmp_path / 'gone'} (not there any more: pass --root with its new place)" in capsys.readouterr().out
    assert inspect(siglip_store) == 0 and "not there any more" not in capsys.readouterr().out


def test_a_broken_pipe_other_than_stdout_is_not_hidden():
    from phrvla.errors import run_cli

    def main(argv):  # e.g. a worker's pipe or a socket: stdout itself is fine
        raise BrokenPipeError(32, "Broken pipe")

    with pytest.raises(BrokenPipeError):
        run_cli("phrvla-inspect", main, [])
