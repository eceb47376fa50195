"""Pipeline configs: every shipped one parses and names only real options; the runner runs and resumes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from datetime import UTC, datetime
from functools import partial
from pathlib import Path

import pytest
from conftest import FRONT, REPO_ID, TINY_POLICY, WRIST, tree_digest

from phrvla.cli import pipeline as pipeline_cli
from phrvla.errors import PhrvlaError, run_cli
from phrvla.pipeline import load, run

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
CONFIGS = sorted(PIPELINES.glob("*.toml"))


def test_the_paper_experiments_are_all_shipped():
    names = {p.stem for p in CONFIGS}
    assert {"demo", "libero-main", "libero-baseline", "metaworld-main", "metaworld-baseline"} <= names
    assert {
        "ablation-camera",
        "ablation-granularity",
        "ablation-target",
        "ablation-lambda",
        "ablation-encoder",
    } <= names


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_every_shipped_config_parses_with_real_options(config):
    p = load(config)  # every step's argv goes through its CLI's own argparse parser
    assert p.hardware and p.name == config.stem
    trains = [s for s in p.steps if s.cli == "phrvla-train"]
    assert len(trains) == len(p.runs) * len(p.seeds)
    assert {s.cli for s in p.steps} >= {"phrvla-precompute", "phrvla-train", "phrvla-inspect"}
    assert any(s.cli in ("phrvla-eval", "lerobot-eval") for s in p.steps)  # every experiment is evaluated


def test_a_base_config_is_extended_key_by_key():
    main, camera = load(PIPELINES / "libero-main.toml"), load(PIPELINES / "ablation-camera.toml")
    assert camera.train == main.train and camera.seeds == main.seeds  # inherited
    assert [r["name"] for r in camera.runs] == ["wrist", "third-person", "multicam"]  # replaced
    argv = next(s.argv for s in camera.steps if s.name == "train multicam-s0")
    assert argv[argv.index("--camera") + 1] == "multicam" and argv[argv.index("--lambda") + 1] == "0.02"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "exp.toml"
    path.write_text(text)
    return path


BASE = """
name = "exp"
hardware = "test"
output_dir = "{out}"
[data]
repo_id = "{repo}"
root = "{root}"
[precompute]
encoder = "siglip"
encoder_path = "{siglip}"
out = "{out}/store.zarr"
[train]
vlm_path = "{vlm}"
steps = 2
batch_size = 2
num_workers = 0
horizon = 3
no_progress = true
save_every = 1
policy_set = {policy_set}
seeds = [0]
[[runs]]
name = "phr"
lambda = 0.02
[[runs]]
name = "baseline"
lambda = 0.0
"""


SIGLIP = 'encoder = "siglip"'


def _policy_set() -> str:
    # a string field too (SmolVLA's default): the pipeline passes it on as FIELD=VALUE, not as JSON
    fields = (*TINY_POLICY, ("attention_mode", "cross_attn"))
    return "{ " + ", ".join(f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in fields) + " }"


def test_an_unknown_option_is_refused_naming_the_step(tmp_path):
    text = BASE.format(out=tmp_path, repo=REPO_ID, root=tmp_path, siglip="x", vlm="y", policy_set=_policy_set())
    with pytest.raises(PhrvlaError, match=r"step 'train phr-s0': unrecognized arguments: --lamda"):
        load(_write(tmp_path, text.replace("lambda = 0.02", "lamda = 0.02")))
    for key, short in (("lambda = 0.02", "lam = 0.02"), ("horizon = 3", "hor = 3")):  # were --lambda, --horizon
        given = "--" + short.split(" = ")[0]
        with pytest.raises(PhrvlaError, match=f"unrecognized arguments: {given} "):
            load(_write(tmp_path, text.replace(key, short)))
    with pytest.raises(PhrvlaError, match="unknown key 'trian'"):
        load(_write(tmp_path, text.replace("[train]", "[trian]")))
    # a required option misspelt: named as such (was: "the following arguments are required: --encoder")
    hint = r"phrvla-precompute has no such option; did you mean --encoder \(`encoder`\)\?"
    with pytest.raises(PhrvlaError, match=rf"step 'precompute targets': unrecognized arguments: --encodr \({hint}"):
        load(_write(tmp_path, text.replace(SIGLIP, SIGLIP.replace("encoder", "encodr"))))


RUNS = '[[runs]]\nname = "phr"\nlambda = 0.02\n'
DATA = '[data]\nrepo_id = "{repo}"\nroot = "{root}"\n'.format(repo=REPO_ID, root="/data")


@pytest.mark.parametrize(
    "old, new, why",
    [  # each was a traceback, or accepted
        ('root = "/data"\n', "", "[data] needs `root` (the dataset directory)"),
        (f'repo_id = "{REPO_ID}"\n', "", "[data] needs `repo_id` (the dataset's LeRobot repo id)"),
        (DATA, 'data = "x"\n', "`data` must be a table, got a string"),
        ('root = "/data"', "root = 5", "`data.root` must be a string, got an integer"),
        ('root = "/data"', 'root = "/data"\nrecord = "yes"', "`data.record` must be a table, got a string"),
        ('root = "/data"', 'root = "/data"\nrevision = "v1"', "unknown key `data.revision`; [data] keys are"),
        ('out = "/o/store.zarr"\n', "", "[precompute] needs `out` (the target store directory"),
        ("[train]", "[[train]]", "`train` must be a table, got an array"),
        ("seeds = [0]", "seeds = 0", "`train.seeds` must be a non-empty array of integers, e.g. [0, 1, 2]"),
        ("seeds = [0]", "seeds = []", "`train.seeds` must be a non-empty array of integers"),
        ("seeds = [0]", "seeds = [0, 0]", "`train.seeds` lists seed 0 twice; give each seed once"),
        ('output_dir = "/o"', "output_dir = 5", "`output_dir` must be a string, got an integer"),
        ('name = "exp"', 'base = 3\nname = "exp"', "`base` must be a string (the path of the config this one extends)"),
        ('name = "exp"', 'base = "nope.toml"\nname = "exp"', "its `base` "),  # was: "cannot read pipeline config nope"
        (RUNS + "[[runs]]", '[runs]\nname = "phr"\n[runs.other]',
         "`runs` must be an array of tables ([[runs]] entries), got a table"),
        ('name = "phr"', 'name = "../x"', "run name '../x' must be a plain directory name"),
        ('name = "phr"', 'name = "../../etc"', "run name '../../etc' must be a plain directory name"),
        ('name = "phr"', "name = 3", "run name must be a string, got an integer"),
        ('name = "exp"', 'name = "a/b"', "`name` 'a/b' must be a plain directory name"),
        ("policy_set = {", "policy_set = 5 #", "`policy_set` must be a table like { chunk_size = 10 }"),
        ("chunk_size = 10", "chunk_sise = 10", "`policy_set` field 'chunk_sise' is not a SmolVLA/PHR config field; "
                                               "did you mean 'chunk_size'?"),
        ("batch_size = 2", "batch_size = 0", "step 'train phr-s0': --batch-size must be positive, got 0"),
        ("horizon = 3", 'horizon = 3\ngranularity = "avg"', "--granularity must be one of patch, mean, got 'avg'"),
        ("num_workers = 0", 'num_workers = 0\ndevice = "gpu"', "--device must be cpu, cuda or cuda:N, got 'gpu'"),
        ("num_workers = 0", "num_workers = 0\nthreads = 0", "step 'train phr-s0': --threads must be positive, got 0"),
        ("chunk_size = 10", 'chunk_size = "ten"', "--policy-set chunk_size: expects an integer, got \"ten\""),
        ("chunk_size = 10", "chunk_size = 10, optimizer_lr = -1.0",  # was: torch's ValueError, once precompute ran
         "step 'train phr-s0': --policy-set: optimizer_lr must be a finite number > 0, got -1.0"),
        ("horizon = 3", "horizon = 11", "step 'train phr-s0': horizon x stride = 11 frames is longer than the action "
                                        "chunk (10); lower horizon or stride"),  # was: found when the run started
        ('store.zarr"\n[train]\n', f'store.zarr"\ncameras = ["{FRONT}"]\n[train]\ncamera = "{WRIST}"\n',
         f"step 'train phr-s0': camera {WRIST} is not among the cameras of [precompute] cameras ({FRONT})"),
        ("steps = 2", 'steps = 2\ntargets = "x.zarr"', "[train] sets `targets`, which the pipeline sets itself"),
        ("steps = 2", "steps = 2\nresume = true", "[train] sets `resume`, which the pipeline sets itself"),
        ('name = "phr"', 'name = "phr"\nseed = 3', "run 'phr' sets `seed`, which the pipeline sets itself"),
        ('name = "phr"', 'name = "phr"\noutput_dir = "/x"', "run 'phr' sets `output_dir`, which the pipeline sets"),
        (RUNS, RUNS + "[eval]\ncommand = []\n", "`eval.command` must start with one of lerobot-eval"),
        (RUNS, RUNS + '[eval]\ntasks = ["fly-v3"]\n',  # these two: found once every run had trained
         "step 'evaluate phr-s0': unknown Meta-World task 'fly-v3'"),
        (RUNS, RUNS + '[eval]\ntasks = ["reach-v3"]\nepisodes = 0\n',
         "step 'evaluate phr-s0': --episodes 0 and --batch-size 1 must be >= 1"),
        (RUNS, RUNS + '[eval]\ncommand = "lerobot-eval"\n', "`eval.command` must be an array of strings"),
        # options the pipeline gives the other steps (were: given twice, the config's winning: every run evaluated
        # one checkpoint, or precompute reading another dataset than training)
        (RUNS, RUNS + '[eval]\ntasks = ["reach-v3"]\npolicy_path = "/x"\n',
         "[eval] sets `policy_path`, which the pipeline sets itself (policy_path: each run's last checkpoint"),
        (RUNS, RUNS + '[eval]\ntasks = ["reach-v3"]\nout = "/x"\n', "[eval] sets `out`, which the pipeline sets"),
        ('store.zarr"\n', 'store.zarr"\nroot = "/elsewhere"\n', "[precompute] sets `root`, which the pipeline sets "
                                                              "itself (dataset and root: [data])"),
        ('root = "/data"', 'root = "/data"\nrecord = { tasks = ["reach-v3"], out = "/x" }',
         "[data] record sets `out`, which the pipeline sets itself (out: [data] root"),
        ("steps = 2", 'steps = 2\noutput-dir = "/x"', "[train] sets `output_dir`, which the pipeline sets itself"),
        (RUNS, RUNS + '[eval]\ncommand = ["lerobot-eval", "--output_dir={out}"]\n',  # was: one policy for every run
         "`eval.command` never uses {policy_path}; it must place each run's checkpoint"),
        (RUNS, RUNS + '[eval]\ncommand = ["lerobot-eval", "--policy.path={policy_path}"]\n',  # was: results never found
         "`eval.command` never uses {out}; it must place the run's evaluation directory"),
        (RUNS, RUNS + '[eval]\ncommand = ["lerobot-eval", "--policy.path={policy_path}", "--output_dir={out}"]\n'
         "episodes = 10\n", "[eval] has `command` and `episodes`; with a command, its evaluator's options go in"),
        ('store.zarr"\n', 'store.zarr"\nepisodes = false\n',  # was: an IndexError
         '`precompute.episodes` must be a string like "0-9,15", an integer or an array of them, got true or false'),
        (RUNS, RUNS + '[eval]\ncommand = ["lerobot-eval", "--x={policy}"]\n',
         "`eval.command` argument '--x={policy}': unknown placeholder or stray brace ('policy'); the placeholders are "
         "{policy_path} and {out}"),
    ],
)  # fmt: skip
def test_a_config_of_the_wrong_shape_is_one_line_naming_the_key(tmp_path, capsys, old, new, why):
    text = BASE.format(out="/o", repo=REPO_ID, root="/data", siglip="x", vlm="y", policy_set=_policy_set())
    assert old in text
    rc, printed, err = _cli(capsys, _write(tmp_path, text.replace(old, new, 1)), "--dry-run")
    line = _error(rc, err)
    assert line.startswith(f"phrvla-pipeline: error: pipeline config {tmp_path / 'exp.toml'}") and why in line
    assert printed == ""  # refused before any step


def test_a_config_that_is_not_utf8_is_one_line(tmp_path, capsys):
    config = tmp_path / "exp.toml"
    config.write_bytes('name = "exp"  # café\n'.encode("latin-1"))  # was: a UnicodeDecodeError traceback
    rc, printed, err = _cli(capsys, config, "--dry-run")
    assert f"cannot read pipeline config {config}: 'utf-8' codec can't decode" in _error(rc, err)


def test_a_runs_policy_set_adds_to_the_train_sections(tmp_path):
    text = BASE.format(out="/o", repo=REPO_ID, root="/data", siglip="x", vlm="y", policy_set=_policy_set())
    own = 'name = "phr"\nlambda = 0.02\npolicy_set = { chunk_size = 8, freeze_vision_encoder = false }\n'
    p = load(_write(tmp_path, text.replace('name = "phr"\nlambda = 0.02\n', own)))

    def fields(step: str) -> set[str]:
        argv = next(s.argv for s in p.steps if s.name == step)
        return {argv[i + 1] for i, a in enumerate(argv) if a == "--policy-set"}

    phr, baseline = fields("train phr-s0"), fields("train baseline-s0")
    assert {"chunk_size=8", "freeze_vision_encoder=false"} <= phr and "chunk_size=10" in baseline
    # every other [train] field is kept (was: the run's table replaced [train]'s: chunk 50, 512 px images)
    assert phr - {"chunk_size=8", "freeze_vision_encoder=false"} == baseline - {"chunk_size=10"}
    assert len(baseline) == len(_policy_set().split(" = ")) - 1


def test_an_external_evaluator_is_found_beside_this_python_or_refused_when_loaded(tmp_path, monkeypatch):
    from phrvla.pipeline import external_command

    command = '[eval]\ncommand = ["lerobot-eval", "--policy.path={policy_path}", "--output_dir={out}"]\n'
    text = BASE.format(out="/o", repo=REPO_ID, root="/data", siglip="x", vlm="y", policy_set=_policy_set()) + command
    monkeypatch.setenv("PATH", str(tmp_path))  # as `.venv/bin/phrvla-pipeline` runs without the venv on PATH
    beside = Path(sys.executable).parent / "lerobot-eval"
    assert external_command("lerobot-eval") == str(beside)  # was: a FileNotFoundError traceback, after training
    assert [s.cli for s in load(_write(tmp_path, text)).steps].count("lerobot-eval") == 2
    monkeypatch.setattr(sys, "executable", str(tmp_path / "bin" / "python"))
    with pytest.raises(PhrvlaError, match=r"step 'evaluate phr-s0': lerobot-eval is neither on PATH nor in "):
        load(_write(tmp_path, text))  # before any step runs


def test_a_target_camera_the_store_will_not_hold_is_refused_before_any_step(
    tmp_path, capsys, dataset_root, siglip_dir, vlm_dir
):
    from conftest import precompute

    text = BASE.format(
        out=tmp_path, repo=REPO_ID, root=dataset_root, siglip=siglip_dir, vlm=vlm_dir, policy_set=_policy_set()
    )
    listed = text.replace("horizon = 3", f'horizon = 3\ncamera = ["{WRIST}"]')  # a list of one: as phrvla-train
    assert _cli(capsys, _write(tmp_path, listed), "--dry-run")[0] == 0  # was: refused, the list not in the cameras
    store = tmp_path / "store.zarr"  # made from the front camera alone: a precompute without `cameras` resumes it
    args = ["--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir, "--cameras", FRONT]
    assert precompute(*args, "--out", store) == 0
    rc, printed, err = _cli(capsys, _write(tmp_path, listed), "--dry-run")
    line = _error(rc, err)
    assert f"camera {WRIST} is not among the cameras of the store {store} (a precompute resumes them)" in line


def test_a_target_camera_the_dataset_lacks_is_refused_before_any_step(tmp_path, capsys, dataset_root):
    text = BASE.format(out=tmp_path, repo=REPO_ID, root=dataset_root, siglip="x", vlm="y", policy_set=_policy_set())
    text = text.replace("horizon = 3", 'horizon = 3\ncamera = "observation.images.top"')
    rc, printed, err = _cli(capsys, _write(tmp_path, text), "--dry-run")
    line = _error(rc, err)
    assert f"camera observation.images.top is not among the cameras of the dataset ({WRIST}, {FRONT})" in line
    assert printed == ""  # no plan printed: was refused only when the run started, after precomputing the store
    for empty in ('""', "[]"):  # e.g. a value left blank (was: the default camera, or a finished run skipped)
        blank = text.replace('camera = "observation.images.top"', f"camera = {empty}")
        rc, printed, err = _cli(capsys, _write(tmp_path, blank), "--dry-run")
        assert "step 'train phr-s0': --camera is empty; give a camera key of the store, or multicam" in _error(rc, err)


def test_a_vlm_no_run_could_load_is_refused_before_any_step(tmp_path, capsys, dataset_root):
    empty = tmp_path / "empty-vlm"
    empty.mkdir()
    for vlm, why in ((tmp_path / "no-such-vlm", "no such directory"), (empty, "the directory has no config")):
        text = BASE.format(out=tmp_path, repo=REPO_ID, root=dataset_root, siglip="x", vlm=vlm, policy_set="{}")
        for args in (("--dry-run",), ()):
            rc, printed, err = _cli(capsys, _write(tmp_path, text), *args)
            line = _error(rc, err)
            assert line.startswith(f"phrvla-pipeline: error: pipeline exp: vlm_path {vlm}: ") and why in line
            assert printed.startswith("pipeline exp: (sized for: test)\n")  # no description (was: two spaces)
            assert "skip" not in printed and "$ phrvla-" not in printed  # no step listed or run (was: the runs failed
            assert not (tmp_path / "store.zarr").exists()  # one by one, after the recording and the precompute)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, dataset_root, siglip_dir, vlm_dir) -> Path:
    """BASE run once (a checkpoint every step): its output directory, to copy."""
    out = tmp_path_factory.mktemp("trained") / "out"
    text = BASE.format(
        out=out, repo=REPO_ID, root=dataset_root, siglip=siglip_dir, vlm=vlm_dir, policy_set=_policy_set()
    )
    assert run(load(_write(out.parent, text))) is None  # no [eval]: no results table
    return out


@pytest.fixture
def rerun(trained, tmp_path, dataset_root, siglip_dir, vlm_dir):
    """A function writing BASE with (old, new) text replacements for a copy of `trained`'s outputs (its `.out`)."""
    out = tmp_path / "out"
    shutil.copytree(trained, out, symlinks=True)  # checkpoints/last stays a link, file times are kept

    def config(*edits: tuple[str, str]) -> Path:
        text = BASE.format(
            out=out, repo=REPO_ID, root=dataset_root, siglip=siglip_dir, vlm=vlm_dir, policy_set=_policy_set()
        )
        for old, new in edits:
            assert old in text
            text = text.replace(old, new)
        return _write(tmp_path, text)

    config.out = out
    return config


def _cli(capsys, config: Path, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = run_cli("phrvla-pipeline", pipeline_cli.main, [str(config), *args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _error(rc: int, err: str) -> str:
    """The pipeline's one line of a refusal, its last words (a step's own output may come before)."""
    lines = [line for line in err.splitlines() if line.startswith("phrvla-pipeline")]
    assert rc == 2 and len(lines) == 1 and err.strip().endswith(lines[0]), err
    assert lines[0].startswith("phrvla-pipeline: error: ") and "Traceback" not in err
    return lines[0]


@pytest.mark.slow
def test_the_runner_runs_every_stage_and_a_rerun_skips_what_is_done(trained, rerun, capsys):
    for tag in ("phr-s0", "baseline-s0"):
        metrics = [json.loads(x) for x in (trained / "runs" / tag / "metrics.jsonl").read_text().splitlines()]
        assert [m["step"] for m in metrics] == [1, 2]
        assert (metrics[0]["loss_align"] > 0) == (tag == "phr-s0")  # each run got its own lambda
    assert (trained / "store-report.html").is_file() and list((trained / "plots" / "training").glob("*.png"))
    rc, printed, _ = _cli(capsys, rerun())
    assert rc == 0
    for step in ("precompute targets", "train phr-s0", "train baseline-s0"):
        assert f"skip (done): {step}" in printed
    assert printed.endswith("pipeline exp: no [eval] in the config: no evaluation and no results table\n")
    assert not (rerun.out / "results.md").exists()
    # a policy_set field removed whose value is the trainer's own (SmolVLA's default) changes nothing
    rc, printed, _ = _cli(capsys, rerun((', attention_mode = "cross_attn"', "")))
    assert rc == 0 and "skip (done): train phr-s0" in printed


@pytest.mark.slow
@pytest.mark.parametrize(
    "old, new, step, why",
    [
        ("lambda = 0.02", "lambda = 0.5", "train phr-s0", "lambda = 0.02, the config asks for lambda = 0.5"),
        ("horizon = 3", "horizon = 4", "train phr-s0", "horizon = 3, the config asks for horizon = 4"),
        ("batch_size = 2", "batch_size = 1", "train phr-s0", "batch_size = 2, the config asks for batch_size = 1"),
        ("chunk_size = 10", "chunk_size = 20", "train phr-s0", "chunk_size = 10, the config asks for chunk_size = 20"),
        ("\nsteps = 2", "\nsteps = 1", "train phr-s0", "2 steps, the config asks for steps = 1"),
        # a policy_set field removed: a run started now would get the trainer's value (was: "skip (done)")
        ("head_num_heads = 2, ", "", "train phr-s0",
         "head_num_heads = 2, where a run started with this config gets head_num_heads = 4 (policy_set)"),
        ("num_workers = 0", 'num_workers = 0\npolicy_cameras = ["observation.images.front"]', "train phr-s0",
         'policy_cameras = ["observation.images.front", "observation.images.wrist"], the config asks for '
         'policy_cameras = ["observation.images.front"]'),
        (SIGLIP, 'encoder = "vjepa2"', "precompute targets", "encoder siglip, the config asks for vjepa2"),
        (SIGLIP, SIGLIP + '\ndtype = "float32"', "precompute targets", "dtype float16, this run asks for float32"),
        ('encoder_path = "', 'encoder_path = "google/siglip-base-patch16-224"  # "', "precompute targets",
         "the config asks for google/siglip-base-patch16-224"),
        (SIGLIP, SIGLIP + '\ncameras = ["observation.images.wrist"]', "precompute targets",
         "cameras observation.images.wrist, observation.images.front, this run asks for observation.images.wrist"),
    ],
)  # fmt: skip
def test_outputs_made_with_other_settings_are_refused_not_reused(rerun, capsys, old, new, step, why):
    rc, printed, err = _cli(capsys, rerun((old, new)))  # was: "skip (done)" and the old results reported
    line = _error(rc, err)
    assert f"step '{step}': " in line and why in line
    assert "delete" in line and ("overwrite = true" in line) == (step == "precompute targets")
    assert f"pipeline exp: {step}\n" not in printed  # nothing ran
    last = rerun.out / "runs" / "phr-s0" / "checkpoints" / "last"
    assert json.loads((last / "training_state" / "training_step.json").read_text())["step"] == 2  # kept


@pytest.mark.slow
def test_a_run_is_compared_on_the_config_its_build_completed(tmp_path, dataset_root, siglip_dir, vlm_dir, capsys):
    # the head width left to the trainer (resolved from the expert's width) and SmolVLA's placeholder cameras
    # (`empty_cameras`) are added to the config as the policy is built (was: such runs refused on every rerun)
    kept = [(k, v) for k, v in TINY_POLICY if k != "head_width"]
    policy_set = "{ " + ", ".join(f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in kept)
    text = BASE.format(
        out=tmp_path / "out", repo=REPO_ID, root=dataset_root, siglip=siglip_dir, vlm=vlm_dir,
        policy_set=policy_set + ", empty_cameras = 1 }",
    ).replace("\nsteps = 2", "\nsteps = 1")  # fmt: skip
    config = _write(tmp_path, text)
    assert _cli(capsys, config)[0] == 0
    recorded = json.loads((tmp_path / "out" / "runs" / "phr-s0" / "checkpoints" / "last" / "training_state" /
                           "phrvla_policy" / "config.json").read_text())  # fmt: skip
    assert recorded["head_width"] is not None and "observation.images.empty_camera_0" in recorded["input_features"]
    rc, printed, err = _cli(capsys, config)
    assert rc == 0, err[-2000:]
    assert "skip (done): train phr-s0" in printed and "skip (done): train baseline-s0" in printed


@pytest.mark.slow
@pytest.mark.parametrize("head", [("head_num_heads = 2, ", ""), ("head_num_heads = 2", "head_num_heads = 4")])
def test_a_baseline_is_not_refused_over_settings_only_the_head_uses(rerun, capsys, head):
    # lambda = 0 trains plain SmolVLA: no head, no targets read (was: "trained with target_horizon 3, the config
    # asks for 4; delete ... to train it again"); the head's policy_set fields, removed or changed, are unused too
    # (was: refused, and the trainer refused the resume over a --policy-set head_num_heads)
    edits = (RUNS, ""), ("horizon = 3", 'horizon = 2\ngranularity = "mean"'), ("\nsteps = 2", "\nsteps = 3")
    rc, printed, err = _cli(capsys, rerun(*edits, head))
    assert rc == 0, err[-2000:]
    assert "pipeline exp: train baseline-s0 (resuming)" in printed  # and the trainer resumes it
    metrics = rerun.out / "runs" / "baseline-s0" / "metrics.jsonl"
    assert [json.loads(x)["step"] for x in metrics.read_text().splitlines()] == [1, 2, 3]


@pytest.mark.slow
def test_a_run_on_other_episodes_or_cameras_than_the_defaults_give_now_is_refused(rerun, capsys):
    state = rerun.out / "runs" / "phr-s0" / "checkpoints" / "last" / "training_state"
    config, record = state / "phrvla_policy" / "config.json", state / "phrvla_run.json"
    original = {f: f.read_text() for f in (config, record)}

    def refused(edit, why):
        for f, text in original.items():
            f.write_text(text)
        f, change = edit
        f.write_text(json.dumps(change(json.loads(original[f]))))
        line = _error(*_cli(capsys, rerun())[::2])  # was: "skip (done): train phr-s0"
        assert "step 'train phr-s0': " in line and why in line

    # a precompute resume completed more episodes than the run trained on (here: it trained on fewer)
    store = rerun.out / "store.zarr"
    refused(
        (record, lambda r: {**r, "train_episodes": [0]}), f"episodes 0, 2 of {store}, which holds 0, 1, 2 once complete"
    )
    # trained on another camera than the default (the wrist-like one), or seeing fewer cameras than all
    refused((config, lambda c: {**c, "target_cameras": [FRONT]}),
            f'camera = "{FRONT}", the config asks for camera = "{WRIST}"')  # fmt: skip
    # started from another VLM or pretrained policy than the config names now (was: "skip (done)")
    refused((record, lambda r: {**r, "start": {"vlm_path": "/elsewhere/smolvlm", "policy_path": None}}),
            "vlm_path /elsewhere/smolvlm, the config gives vlm_path ")  # fmt: skip
    # trained with policy_set load_vlm_weights = false (a random backbone), which the config leaves out now: a
    # --vlm-path run loads the VLM's weights (was: "skip (done)", and a raised `steps` resumed it)
    refused((config, lambda c: {**c, "load_vlm_weights": False}),
            "load_vlm_weights = false, where a run started with this config gets load_vlm_weights = true")  # fmt: skip
    wrist_only = lambda c: {**c, "input_features": {k: v for k, v in c["input_features"].items() if k != FRONT}}  # noqa: E731
    refused(
        (config, wrist_only),
        f'policy_cameras = ["{WRIST}"], the config asks for policy_cameras = ["{FRONT}", "{WRIST}"]',
    )


def _eval_results(out: Path, tags=("phr-s0", "baseline-s0")) -> None:
    """What phrvla-eval writes for each run."""
    from phrvla.metaworld.evaluate import summarize, write_results

    for tag in tags:
        per_task = {"reach-v3": {"success_rate": 0.5, "num_episodes": 2, "tier": "easy"}}
        write_results(summarize(per_task), out / "eval" / tag)


EVAL = '[eval]\ntasks = ["reach-v3"]\nepisodes = 2\n'


@pytest.mark.slow
def test_an_interrupted_run_is_resumed_and_evaluated_again(rerun, capsys):
    out = rerun.out
    _eval_results(out)  # both runs evaluated after their checkpoints at step 2
    last = out / "runs" / "phr-s0" / "checkpoints" / "last"
    last.unlink()
    shutil.rmtree(last.parent / "000002")
    last.symlink_to("000001")  # phr-s0 stopped after its checkpoint at step 1 (--save-every)
    with_eval = ("lambda = 0.0\n", "lambda = 0.0\n" + EVAL)
    rc, printed, _ = _cli(capsys, rerun(with_eval), "--dry-run")
    assert rc == 0 and "pipeline exp: train phr-s0 (resuming)\n" in printed and " --resume\n" in printed
    assert "pipeline exp: evaluate phr-s0\n" in printed  # after its training, whatever is on disk now
    assert "skip (done): train baseline-s0" in printed and "skip (done): evaluate baseline-s0" in printed

    rc, printed, _ = _cli(capsys, rerun())  # was: "skip (done): train phr-s0", training never finished
    assert rc == 0 and "pipeline exp: train phr-s0 (resuming)\n" in printed
    state = last / "training_state"
    assert last.resolve().name == "000002" and json.loads((state / "training_step.json").read_text())["step"] == 2
    metrics = [json.loads(x) for x in (out / "runs" / "phr-s0" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == [1, 2]

    rc, printed, _ = _cli(capsys, rerun(with_eval), "--dry-run")  # its evaluation predates the new checkpoint
    assert rc == 0 and "skip (done): train phr-s0" in printed and "pipeline exp: evaluate phr-s0\n" in printed
    assert "skip (done): evaluate baseline-s0" in printed
    rc, printed, _ = _cli(capsys, rerun(("\nsteps = 2", "\nsteps = 3")), "--dry-run")  # more steps: trained on
    assert rc == 0 and "train phr-s0 (resuming)" in printed and "train baseline-s0 (resuming)" in printed


@pytest.mark.slow
def test_a_run_whose_first_save_was_cut_is_trained_again_as_the_trainer_would(rerun, capsys):
    ckpts = rerun.out / "runs" / "phr-s0" / "checkpoints"
    (ckpts / "last").unlink()  # lerobot links checkpoints/last once a save is complete
    shutil.rmtree(ckpts / "000002")
    (ckpts / "000001" / "training_state" / "phrvla_run.json").unlink()  # the save's last file: 000001 was cut too
    rc, printed, _ = _cli(capsys, rerun(), "--dry-run")  # was: refused, "the last checkpoint ... is damaged"
    assert rc == 0 and "pipeline exp: train phr-s0\n" in printed and "skip (done): train baseline-s0" in printed
    rc, printed, _ = _cli(capsys, rerun())
    assert rc == 0 and json.loads((ckpts / "last" / "training_state" / "training_step.json").read_text())["step"] == 2


@pytest.mark.slow
def test_a_dataset_the_config_records_is_not_required_before_its_recording(rerun, tmp_path, dataset_root, capsys):
    gone = tmp_path / "gone"
    record = f'root = "{gone}"\nrecord = {{ tasks = ["reach-v3"], episodes_per_task = 1 }}'
    rc, printed, err = _cli(capsys, rerun((f'root = "{dataset_root}"', record)), "--dry-run")
    assert rc == 0, err  # was: refused, "dataset root ... does not exist", so the recording never ran
    steps = [line for line in printed.splitlines() if line.startswith("pipeline exp: ")]
    assert steps[1] == "pipeline exp: record demonstrations"  # after the "sized for" line
    assert "pipeline exp: train phr-s0 (or skip: decided once the dataset is recorded)" in steps
    # with no recording to make it, the refusal names the step it comes from (was: no step, a CLI flag's advice)
    rc, _, err = _cli(capsys, rerun((f'root = "{dataset_root}"', f'root = "{gone}"')), "--dry-run")
    line = _error(rc, err)
    assert "step 'train phr-s0': " in line and f"{gone} does not exist" in line


@pytest.mark.slow
def test_runs_trained_on_a_store_made_again_are_refused(rerun, capsys):
    out = rerun.out
    state = out / "runs" / "phr-s0" / "checkpoints" / "last" / "training_state" / "training_step.json"
    os.utime(state, (state.stat().st_mtime - 10,) * 2)  # trained a while before the store is made again
    import zarr  # and a while after the store it trained on was made

    attrs = zarr.open_group(out / "store.zarr", mode="r+").attrs
    attrs["created"] = datetime.fromtimestamp(state.stat().st_mtime - 10, UTC).isoformat(timespec="seconds")
    assert _cli(capsys, rerun())[0] == 0  # the store it trained on
    # phrvla-precompute made it again by hand since: a run trained on the earlier store is refused
    attrs["created"] = datetime.now(UTC).isoformat(timespec="seconds")
    rc, printed, err = _cli(capsys, rerun())  # was: "skip (done)" for every step, the old store kept
    assert f"step 'train phr-s0': {out / 'runs' / 'phr-s0'} was trained with the targets of an earlier" in _error(
        rc, err
    )
    # a config whose precompute step would replace the store: refused before it does, in a dry run too (was: the
    # store was replaced first, then the runs refused, so restoring the config could not bring their targets back)
    attrs["created"] = datetime.fromtimestamp(state.stat().st_mtime - 20, UTC).isoformat(timespec="seconds")
    before = tree_digest(out / "store.zarr")
    new_store = (SIGLIP, SIGLIP + '\ncameras = ["observation.images.wrist"]\noverwrite = true')
    for dry in ((), ("--dry-run",)):
        rc, printed, err = _cli(capsys, rerun(new_store), *dry)
        line = _error(rc, err)
        assert "precompute targets" not in printed and "skip (done)" not in printed
        assert (
            f"step 'train phr-s0': {out / 'runs' / 'phr-s0'} was trained with the targets of {out / 'store.zarr'}"
            in line
        )
        assert "as it is, which [precompute] overwrite = true replaces (it was made with cameras" in line
    assert tree_digest(out / "store.zarr") == before


def test_results_put_runs_side_by_side_with_the_spread_over_seeds(tmp_path, dataset_root, vlm_dir):
    from phrvla.metaworld.evaluate import summarize, write_results
    from phrvla.pipeline import write_results as pipeline_results

    text = BASE.format(out=tmp_path, repo=REPO_ID, root=tmp_path, siglip="x", vlm=vlm_dir, policy_set=_policy_set())
    text = text.replace("seeds = [0]", "seeds = [0, 1]") + '[eval]\ntasks = ["reach-v3"]\nepisodes = 2\n'
    p = load(_write(tmp_path, text))
    rates = {"phr-s0": 1.0, "phr-s1": 0.5, "baseline-s0": 0.0, "baseline-s1": 0.5}
    for tag, rate in rates.items():  # what phrvla-eval writes for each run and seed
        per_task = {"reach-v3": {"success_rate": rate, "num_episodes": 2, "tier": "easy"}}
        write_results(summarize(per_task), tmp_path / "eval" / tag)
    md = pipeline_results(p).read_text()
    summary = json.loads((tmp_path / "results.json").read_text())["summary"]
    assert summary["phr"]["mean"] == pytest.approx(0.75) and summary["baseline"]["mean"] == pytest.approx(0.25)
    assert summary["phr"]["std"] == pytest.approx(0.353553, rel=1e-5)  # sample std of (1.0, 0.5)
    assert "| phr | 0.750 ± 0.354 | 2 |" in md
    header = next(line for line in md.splitlines() if "phr-s0" in line)
    assert all(tag in header for tag in rates)  # one column per run and seed
    evaluate = next(s for s in p.steps if s.name == "evaluate phr-s0")
    assert evaluate.todo() is None  # no stamp (results of an older pipeline): taken as they are
    # the runner stamps an evaluation with its command; other [eval] settings evaluate again (was: "skip (done)")
    quick = replace(evaluate, cli="phrvla-inspect", argv=[str(dataset_root)], todo=list)  # a step that succeeds
    p.steps, p.eval = [quick], {}
    assert run(p) is None and json.loads(evaluate.stamp.read_text()) == {
        "command": ["phrvla-inspect", str(dataset_root)]
    }
    assert evaluate.todo() == []  # written by another command
    evaluate.stamp.write_text(json.dumps({"command": ["phrvla-eval", *evaluate.argv]}))
    assert evaluate.todo() is None
    other = load(_write(tmp_path, text.replace("episodes = 2", "episodes = 3")))
    assert next(s for s in other.steps if s.name == "evaluate phr-s0").todo() == []
    results = tmp_path / "eval" / "phr-s0" / "results.json"
    results.write_text(results.read_text()[:40])  # cut short (a full disk): evaluated again, and the table says so
    assert evaluate.todo() == []
    with pytest.raises(PhrvlaError, match=f"^{results} is not phrvla-eval's results.json \\(JSONDecodeError: .*again$"):
        pipeline_results(p)  # was: a JSONDecodeError traceback


def test_a_runs_own_tiny_vlm_is_built_commands_are_shell_quoted_and_an_interrupt_stops_the_pipeline(
    tmp_path, monkeypatch, capsys, vlm_dir
):
    import shlex

    from phrvla import pipeline as pl
    from phrvla import tiny

    text = BASE.format(out=tmp_path, repo=REPO_ID, root=tmp_path, siglip="x", vlm=vlm_dir, policy_set=_policy_set())
    text = text.replace('[[runs]]\nname = "phr"\n', '[[runs]]\nname = "phr"\nvlm_path = "tiny"\n')
    p = load(_write(tmp_path, text))
    built = []
    monkeypatch.setattr(tiny, "build_smolvlm", lambda where: (built.append(where), where.mkdir(parents=True)))
    pl._build_tiny_models(p)  # only a run names it (was: never built, and its training failed)
    assert built == [tmp_path / "models" / ".smolvlm-tiny.partial"]  # built aside, then renamed into place
    assert (tmp_path / "models" / "smolvlm-tiny").is_dir() and not built[0].exists()
    rc, printed, _ = _cli(capsys, _write(tmp_path, text), "--dry-run")
    commands = [line.removeprefix("  $ ") for line in printed.splitlines() if line.startswith("  $ ")]
    train = next(c for c in commands if c.startswith("phrvla-train"))
    assert "resize_imgs_with_padding=[64, 64]" in shlex.split(train)  # pasted into a shell, one argument again
    # a step interrupted (its CLI exits 130 after saying so): the pipeline stops as interrupted, not failed
    p.steps = [pl.Step("train phr-s0", "phrvla-train", [])]
    monkeypatch.setattr(pl, "_parser", lambda cli: type("M", (), {"main": staticmethod(lambda argv: 130)}))
    with pytest.raises(KeyboardInterrupt):
        pl.run(p)


def test_one_seed_gives_a_mean_and_no_spread(tmp_path):
    from phrvla.metaworld.evaluate import summarize, write_results
    from phrvla.pipeline import write_results as pipeline_results

    text = BASE.format(out=tmp_path, repo=REPO_ID, root=tmp_path, siglip="x", vlm="y", policy_set=_policy_set())
    p = load(_write(tmp_path, text + '[eval]\ntasks = ["reach-v3"]\nepisodes = 2\n'))
    for tag, rate in {"phr-s0": 1.0, "baseline-s0": 0.5}.items():
        write_results(
            summarize({"reach-v3": {"success_rate": rate, "num_episodes": 2, "tier": "easy"}}), tmp_path / "eval" / tag
        )
    md = pipeline_results(p).read_text()
    assert "| phr | 1.000 (one seed: no spread) | 1 |" in md  # was: "1.000 ± 0.000", a spread never measured
    assert json.loads((tmp_path / "results.json").read_text())["summary"]["baseline"]["std"] is None


def test_a_recording_is_done_only_once_its_bookkeeping_is_written(tmp_path):
    from phrvla.metaworld.record import SIDECAR
    from phrvla.pipeline import _record_todo

    root = tmp_path / "data"
    argv = ["--tasks", "reach-v3", "--episodes-per-task", "3", "--out", str(root), "--repo-id", "local/x"]
    todo = partial(_record_todo, root, argv, "step 'record'")
    assert todo() == []
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")  # lerobot writes it first: a recording cut after it
    assert todo() == []  # was: "skip (done)", and the steps after it ran on a partial dataset
    config = {
        "out": str(root),
        "repo_id": "local/x",
        "tasks": ["reach-v3"],
        "num_episodes_per_task": 3,
        "seed": 0,
        "image_size": 128,
        "max_steps": 500,
        "keep_failed": False,
    }  # fmt: skip  (the CLI's defaults)
    (root / SIDECAR).write_text(json.dumps({"config": config}))  # written last, before the dataset is renamed in
    assert todo() is None
    more = partial(_record_todo, root, [*argv, "--episodes-per-task", "5"], "step 'record'")
    with pytest.raises(PhrvlaError, match="step 'record': .* was recorded with num_episodes_per_task 3, the con"):
        more()  # was: "skip (done)" and the 3-episode recording used
    # and without importing Meta-World's simulator (a dry run on a machine without OSMesa or EGL)
    check = "import sys; from pathlib import Path; from phrvla.pipeline import _record_todo; "
    check += f"_record_todo(Path({str(root)!r}), {argv!r}, 'w'); "
    check += "sys.exit('mujoco' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", check], timeout=120).returncode == 0


def test_a_tiny_model_build_cut_short_is_built_again(tmp_path):
    from phrvla.pipeline import _built_whole

    def interrupted(where: Path):
        where.mkdir(parents=True)
        (where / "config.json").write_text("{}")  # what save_pretrained writes first
        raise KeyboardInterrupt  # before the weights

    path = tmp_path / "models" / "smolvlm-tiny"
    with pytest.raises(KeyboardInterrupt):
        _built_whole(path, interrupted)
    assert not path.exists()  # was: config.json in place, so the next run skipped the build and failed on it
    _built_whole(path, lambda where: (where.mkdir(parents=True), (where / "model.safetensors").write_text("w")))
    assert sorted(p.name for p in path.iterdir()) == ["model.safetensors"]  # the leftover is gone too


@pytest.mark.slow
def test_a_changed_episode_selection_is_refused_before_the_store_grows_and_a_moved_dataset_is_followed(
    tmp_path, dataset_root, siglip_dir, vlm_dir, capsys
):
    from phrvla.store import TargetStore

    data = shutil.copytree(dataset_root, tmp_path / "data")
    out = tmp_path / "out"
    text = BASE.format(out=out, repo=REPO_ID, root=data, siglip=siglip_dir, vlm=vlm_dir, policy_set=_policy_set())
    text = text.replace("[precompute]\n", "[precompute]\nepisodes = [0, 1]\n")  # a list, as TOML users write it
    text = text.replace('[[runs]]\nname = "baseline"\nlambda = 0.0\n', "")
    assert _cli(capsys, _write(tmp_path, text))[0] == 0
    rc, printed, _ = _cli(capsys, _write(tmp_path, text))  # was: AttributeError ('list' has no 'strip')
    assert rc == 0 and "skip (done): train phr-s0" in printed
    # more episodes: the run trained on 0, 1 is refused before the precompute extends the store (was: extended
    # first, so restoring the config could not help)
    line = _error(*_cli(capsys, _write(tmp_path, text.replace("episodes = [0, 1]", 'episodes = "0-2"')))[::2])
    assert "step 'train phr-s0': " in line and "restore the config" in line
    assert TargetStore.open(out / "store.zarr").complete().tolist() == [True, True, False]
    # the dataset moved and [data] root follows it: the runs find it there (was: "not at ... any more" for every run)
    data.rename(tmp_path / "moved")
    rc, printed, err = _cli(capsys, _write(tmp_path, text.replace(str(data), str(tmp_path / "moved"))))
    assert rc == 0 and "skip (done): train phr-s0" in printed, err[-2000:]


def test_a_base_configs_nested_tables_are_extended_too(tmp_path):
    text = BASE.format(out=tmp_path, repo=REPO_ID, root=tmp_path, siglip="x", vlm="y", policy_set=_policy_set())
    (tmp_path / "base.toml").write_text(text)
    child = _write(tmp_path, 'base = "base.toml"\nname = "child"\n[train]\npolicy_set = { chunk_size = 8 }\n')
    policy_set = load(child).train["policy_set"]  # was: the child's table alone, the base's fields dropped
    assert policy_set == {**dict(TINY_POLICY), "attention_mode": "cross_attn", "chunk_size": 8} | {
        k: list(v) for k, v in TINY_POLICY if isinstance(v, tuple)
    }


def test_a_dry_run_does_not_refuse_a_store_over_tiny_models_it_has_not_built(tmp_path, dataset_root, capsys, vlm_dir):
    from conftest import precompute

    from phrvla import tiny

    # the store was made by another experiment's tiny encoder (its own output directory)
    encoder = tiny.build_siglip(tmp_path / "a" / "models" / "siglip-tiny", **tiny.DEMO_SIGLIP)
    store = tmp_path / "store.zarr"
    args = ["--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", encoder]
    assert precompute(*args, "--out", store) == 0
    text = BASE.format(out=tmp_path / "b", repo=REPO_ID, root=dataset_root, siglip="tiny", vlm=vlm_dir, policy_set="{}")
    text = text.replace(f'out = "{tmp_path / "b"}/store.zarr"', f'out = "{store}"')
    rc, printed, err = _cli(capsys, _write(tmp_path, text), "--dry-run")
    # was: "made with encoder weights from .../a/models/siglip-tiny, the config asks for .../b/models/siglip-tiny";
    # the real run builds the same tiny encoder first and finds the same weights
    assert rc == 0 and "skip (done): precompute targets" in printed, err[-1500:]
    assert not (tmp_path / "b" / "models").exists()  # a dry run builds nothing
