"""Pipeline configs: every shipped one parses and names only real options; the runner runs and resumes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import REPO_ID, TINY_POLICY

from phrvla.errors import PhrvlaError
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
policy_set = {policy_set}
seeds = [0]
[[runs]]
name = "phr"
lambda = 0.02
[[runs]]
name = "baseline"
lambda = 0.0
"""


def _policy_set() -> str:
    return (
        "{ " + ", ".join(f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in TINY_POLICY) + " }"
    )


def test_an_unknown_option_is_refused_naming_the_step(tmp_path):
    text = BASE.format(out=tmp_path, repo=REPO_ID, root=tmp_path, siglip="x", vlm="y", policy_set=_policy_set())
    with pytest.raises(PhrvlaError, match=r"step 'train phr-s0': unrecognized arguments: --lamda"):
        load(_write(tmp_path, text.replace("lambda = 0.02", "lamda = 0.02")))
    with pytest.raises(PhrvlaError, match="unknown key 'trian'"):
        load(_write(tmp_path, text.replace("[train]", "[trian]")))


@pytest.mark.slow
def test_the_runner_runs_every_stage_and_a_rerun_skips_what_is_done(
    tmp_path, dataset_root, siglip_dir, vlm_dir, capsys
):
    text = BASE.format(
        out=tmp_path / "out", repo=REPO_ID, root=dataset_root, siglip=siglip_dir, vlm=vlm_dir, policy_set=_policy_set()
    )
    p = load(_write(tmp_path, text))
    assert run(p) is None  # no [eval]: no results table
    out = tmp_path / "out"
    for tag in ("phr-s0", "baseline-s0"):
        metrics = [json.loads(x) for x in (out / "runs" / tag / "metrics.jsonl").read_text().splitlines()]
        assert [m["step"] for m in metrics] == [1, 2]
        assert (metrics[0]["loss_align"] > 0) == (tag == "phr-s0")  # each run got its own lambda
    assert (out / "store-report.html").is_file() and list((out / "plots" / "training").glob("*.png"))
    capsys.readouterr()
    run(load(_write(tmp_path, text)))
    printed = capsys.readouterr().out
    for step in ("precompute targets", "train phr-s0", "train baseline-s0"):
        assert f"skip (done): {step}" in printed


def test_results_put_runs_side_by_side_with_the_spread_over_seeds(tmp_path):
    from phrvla.metaworld.evaluate import summarize, write_results
    from phrvla.pipeline import write_results as pipeline_results

    text = BASE.format(out=tmp_path, repo=REPO_ID, root=tmp_path, siglip="x", vlm="y", policy_set=_policy_set())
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
