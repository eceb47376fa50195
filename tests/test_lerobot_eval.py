"""lerobot-eval's eval_info.json (LIBERO) read into phrvla-eval's results schema and the pipeline's results table."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from phrvla.errors import PhrvlaError
from phrvla.lerobot_eval import read_eval_info
from phrvla.metaworld import TIERS
from phrvla.metaworld.evaluate import compare_tables


def _eval_info(suites: dict[str, list[list[bool]]]) -> dict:
    """An eval_info.json as lerobot 0.4.4's eval_policy_all builds it: per-episode lists per task,
    per_group and overall pc_success (percent) over all the group's / all episodes."""
    per_task, per_group, everything = [], {}, []
    for group, tasks in suites.items():
        pooled = []
        for task_id, successes in enumerate(tasks):
            metrics = {
                "sum_rewards": [float(s) for s in successes],
                "max_rewards": [float(s) for s in successes],
                "successes": list(successes),
                "video_paths": [],
            }
            per_task.append({"task_group": group, "task_id": task_id, "metrics": metrics})
            pooled += successes
        per_group[group] = {"pc_success": 100 * sum(pooled) / len(pooled), "n_episodes": len(pooled), "video_paths": []}
        everything += pooled
    overall = {"pc_success": 100 * sum(everything) / len(everything), "n_episodes": len(everything), "eval_s": 1.0}
    return {"per_task": per_task, "per_group": per_group, "overall": overall}


def _dump(info: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "eval_info.json", "w") as f:  # as lerobot's eval_main writes it
        json.dump(info, f, indent=2)
    return out


def test_rates_per_task_suite_and_average_from_a_hand_built_file(tmp_path):
    T, F = True, False
    # the file lists libero_goal first; LIBERO's suite order puts libero_spatial first in the table
    info = _eval_info({"libero_goal": [[T, F, T, T], [F, F]], "libero_spatial": [[T, T]]})
    out = _dump(info, tmp_path / "eval")
    results = read_eval_info(out)
    assert results == read_eval_info(out / "eval_info.json")  # the directory or the file
    tasks = results["tasks"]
    assert list(tasks) == ["libero_spatial/0", "libero_goal/0", "libero_goal/1"]
    assert tasks["libero_goal/0"]["success_rate"] == 0.75 and tasks["libero_goal/0"]["num_episodes"] == 4
    assert tasks["libero_goal/1"]["success_rate"] == 0.0 and tasks["libero_spatial/0"]["success_rate"] == 1.0
    assert tasks["libero_goal/1"]["tier"] == "libero_goal"
    # a suite is its successes over all its episodes (3 of 6), as lerobot's per_group; not the mean of
    # its tasks (0.375), which it equals only when every task has as many episodes (as lerobot-eval runs)
    goal = results["tiers"]["libero_goal"]
    assert goal == {"success_rate": 0.5, "num_tasks": 2, "num_episodes": 6}
    assert results["tiers"]["libero_spatial"]["success_rate"] == 1.0
    # the average is the mean of the suites, (0.5 + 1.0) / 2; lerobot's pooled 5 of 8 is kept next to it
    assert results["average"]["success_rate"] == 0.75 and results["average"]["num_episodes"] == 8
    assert results["average"]["lerobot_overall"] == {"success_rate": 0.625, "num_episodes": 8}

    lines = compare_tables({"phr": results}).splitlines()
    assert lines[0] == "| | phr |"
    labels = [line.split(" | ")[0] for line in lines[2:6]]
    assert labels == ["| libero_spatial", "| libero_goal", "| **Average**", "| episodes"]
    assert "| libero_goal | 50.0% |" in lines and "| libero_spatial | 100.0% |" in lines
    assert "| **Average** | **75.0%** |" in lines and "| episodes | 8 |" in lines
    assert "| libero_goal/0 (libero_goal) | 75.0% |" in lines and "| libero_goal/1 (libero_goal) | 0.0% |" in lines
    assert "| libero_spatial/0 (libero_spatial) | 100.0% |" in lines


def test_metaworld_runs_are_read_by_task_name_in_tiers(tmp_path):
    """lerobot-eval --env.type=metaworld makes every task a group of its own (task id 0): read as phrvla-eval's
    results (was: `reach-v3/0` in a group `reach-v3`, rows apart from phrvla-eval's, the average over tasks)."""
    from phrvla.metaworld.evaluate import summarize

    T, F = True, False
    info = _eval_info({"reach-v3": [[T, T]], "button-press-v3": [[T, F]], "basketball-v3": [[F, F, F, F]]})
    results = read_eval_info(_dump(info, tmp_path / "eval"))
    easy, medium = ("reach-v3", "button-press-v3"), ("basketball-v3",)
    assert sorted(results["tasks"]) == sorted(easy + medium)
    assert [results["tasks"][t]["tier"] for t in (*easy, *medium)] == ["easy", "easy", "medium"]
    ours = summarize(
        {t: {k: results["tasks"][t][k] for k in ("tier", "success_rate", "num_episodes")} for t in results["tasks"]}
    )
    assert results["tiers"] == ours["tiers"]  # phrvla-eval's: a tier the mean of its tasks
    assert results["tiers"]["easy"]["success_rate"] == 0.75 and results["tiers"]["medium"]["success_rate"] == 0.0
    assert results["average"]["success_rate"] == 0.375  # the mean of the tiers, not of the 3 tasks (0.5)
    assert results["average"]["lerobot_overall"]["success_rate"] == 0.375  # 3 of 8 episodes, lerobot's pooled
    lines = compare_tables({"lerobot-eval": results}).splitlines()
    assert "| Easy | 75.0% |" in lines and "| reach-v3 (Easy) | 100.0% |" in lines


def test_metaworld_tiers_and_prefixed_names_are_read_by_task_name(tmp_path):
    """`--env.task=easy` makes a group `easy` of its tasks by id, `metaworld-reach-v3` a group of one (was: rows
    `easy/0`, `easy/1`, ... apart from phrvla-eval's, and a prefixed name not read as Meta-World)."""
    T, F = True, False
    info = _eval_info({"easy": [[T, T], [F, F], [T, F]], "metaworld-basketball-v3": [[T, F]]})
    results = read_eval_info(_dump(info, tmp_path / "eval"))
    first = TIERS["easy"][:3]
    assert list(results["tasks"]) == [*first, "basketball-v3"]
    assert [results["tasks"][t]["success_rate"] for t in first] == [1.0, 0.0, 0.5]
    assert results["tiers"]["easy"] == {"success_rate": 0.5, "num_tasks": 3, "num_episodes": 6}
    assert results["tiers"]["medium"]["success_rate"] == 0.5 and results["average"]["success_rate"] == 0.5
    # a task given twice (as itself and within its tier) is one row, its episodes pooled
    info = _eval_info({"easy": [[T, T]], first[0]: [[F, F]]})
    results = read_eval_info(_dump(info, tmp_path / "twice"))
    assert list(results["tasks"]) == [first[0]] and results["tasks"][first[0]]["num_episodes"] == 4
    assert results["tasks"][first[0]]["success_rate"] == 0.5
    assert [e["success"] for e in results["tasks"][first[0]]["episodes"]] == [T, T, F, F]
    # a task id past the tier's list is no Meta-World run: read as groups, as LIBERO's
    info = _eval_info({"easy": [[T]] * (len(TIERS["easy"]) + 1)})
    assert "easy/28" in read_eval_info(_dump(info, tmp_path / "beyond"))["tasks"]


def test_scalar_metrics_count_as_lerobot_accumulates_them(tmp_path, monkeypatch):
    """lerobot's eval_policy_all aggregates canned task metrics, one of them scalars (older eval_one)."""
    from lerobot.scripts import lerobot_eval

    scalars = {"sum_rewards": 2.0, "max_rewards": 1.0, "successes": 0.5}
    lists = {"sum_rewards": [1.0, 1.0], "max_rewards": [1.0, 1.0], "successes": [True, True], "video_paths": []}
    canned = {("s", 0): scalars, ("s", 1): lists}
    monkeypatch.setattr(lerobot_eval, "run_one", lambda tg, tid, env, **kw: (tg, tid, canned[tg, tid]))
    info = lerobot_eval.eval_policy_all({"s": {0: None, 1: None}}, None, None, None, None, None, n_episodes=2)
    results = read_eval_info(_dump(info, tmp_path))
    assert results["tasks"]["s/0"]["success_rate"] == 0.5 and results["tasks"]["s/0"]["num_episodes"] == 1
    assert "episodes" not in results["tasks"]["s/0"]  # a scalar is no per-episode record
    # one value 0.5 and two successes pooled: (0.5 + 1 + 1) / 3, which is lerobot's own figure
    assert results["tiers"]["s"]["success_rate"] == pytest.approx(2.5 / 3)
    assert results["tiers"]["s"]["success_rate"] == pytest.approx(info["per_group"]["s"]["pc_success"] / 100)
    assert results["tiers"]["s"]["num_episodes"] == info["per_group"]["s"]["n_episodes"] == 3


@pytest.mark.filterwarnings("ignore:Constant")  # Meta-World's experts warn about their own gains
def test_a_file_written_by_lerobots_own_eval_agrees_with_lerobots_figures(tmp_path, monkeypatch):
    """lerobot's eval_policy_all rolls out real Meta-World envs ({group: {task_id: vec env}}, as lerobot-eval
    builds them) with a stand-in policy while the scripted expert drives, and the file is dumped as eval_main does."""
    import gymnasium as gym
    import torch
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.pretrained import PreTrainedPolicy
    from lerobot.scripts.lerobot_eval import eval_policy_all

    from phrvla.metaworld import env as mw

    class StandIn(PreTrainedPolicy):  # eval_policy wants a PreTrainedPolicy; its actions are overridden below
        config_class, name = ACTConfig, "stand-in"

        def __init__(self):
            super().__init__(ACTConfig())

        def get_optim_params(self):
            return {}

        def reset(self):
            pass

        def forward(self, batch):
            raise NotImplementedError

        def predict_action_chunk(self, batch, **kwargs):
            raise NotImplementedError

        def select_action(self, batch, **kwargs):
            return torch.zeros(batch["observation.state"].shape[0], 4)

    real_step = mw.MetaworldSim.step

    def expert_step(self, action):
        return real_step(self, np.clip(self.expert_policy.get_action(self.raw_obs), -1, 1).astype(np.float32))

    monkeypatch.setattr(mw.MetaworldSim, "step", expert_step)

    def vec(task: str, max_steps: int):
        return gym.vector.SyncVectorEnv([partial(mw.make_env, task, image_size=16, max_steps=max_steps)])

    # reach-v3's expert succeeds from seed 0 within 48 steps but not from seed 1 (tests/test_metaworld.py);
    # nothing succeeds in 3 steps
    # as lerobot builds `--env.task=easy,push-v3` (a tier: its tasks by id; a task: a group of its own), two of the
    # tier's 28 tasks only
    easy = TIERS["easy"].index("reach-v3")
    envs = {"easy": {easy: vec("reach-v3", 48), 0: vec(TIERS["easy"][0], 3)}, "push-v3": {0: vec("push-v3", 3)}}
    same = lambda x: x  # noqa: E731 (no pre/post-processing: the stand-in ignores observations)
    try:
        info = eval_policy_all(envs, StandIn(), same, same, same, same, n_episodes=2, start_seed=0)
    finally:
        for group in envs.values():
            for e in group.values():
                e.close()
    info = json.loads(json.dumps(info))  # what eval_main's json.dump writes is what is read
    results = read_eval_info(_dump(info, tmp_path))

    reach = next(t for t in info["per_task"] if t["task_group"] == "easy" and t["task_id"] == easy)
    assert reach["metrics"]["successes"] == [True, False]  # the data are not all failures
    tasks = results["tasks"]
    assert sorted(tasks) == sorted(["reach-v3", TIERS["easy"][0], "push-v3"])  # by name, as phrvla-eval's
    assert tasks["reach-v3"]["success_rate"] == 0.5 and tasks["reach-v3"]["tier"] == "easy"
    assert tasks["push-v3"]["tier"] == "hard"
    # a tier lerobot evaluated as one group is that group (equal episodes per task); a task named alone is its tier
    for tier, group in (("easy", "easy"), ("hard", "push-v3")):
        theirs = info["per_group"][group]
        assert results["tiers"][tier]["success_rate"] == pytest.approx(theirs["pc_success"] / 100)
        assert results["tiers"][tier]["num_episodes"] == theirs["n_episodes"]
    assert results["tiers"]["easy"]["success_rate"] == 0.25  # 1 success in 4 episodes
    assert results["average"]["success_rate"] == 0.125  # the mean of the tiers
    assert results["average"]["num_episodes"] == info["overall"]["n_episodes"] == 6
    assert results["average"]["lerobot_overall"]["success_rate"] == pytest.approx(info["overall"]["pc_success"] / 100)
    table = compare_tables({"x": results})
    assert "| Easy | 25.0% |" in table and "| reach-v3 (Easy) | 50.0% |" in table and "| Hard | 0.0% |" in table


def _pipeline(tmp_path: Path):
    from phrvla.pipeline import load

    config = tmp_path / "libero.toml"
    config.write_text(f"""
name = "libero-test"
description = "two runs, two seeds, lerobot-eval"
hardware = "test"
output_dir = "{tmp_path}"
[data]
repo_id = "a/b"
root = "{tmp_path}/data"
[precompute]
encoder = "siglip"
encoder_path = "x"
out = "{tmp_path}/store.zarr"
[train]
vlm_path = "tiny"
steps = 2
seeds = [0, 1]
[[runs]]
name = "phr"
lambda = 0.02
[[runs]]
name = "smolvla"
lambda = 0.0
[eval]
command = ["lerobot-eval", "--policy.path={{policy_path}}", "--env.type=libero",
           "--env.task=libero_spatial,libero_object", "--eval.n_episodes=2", "--output_dir={{out}}"]
""")
    return load(config)


def test_the_pipeline_tables_lerobot_eval_runs_side_by_side_with_the_spread_over_seeds(tmp_path, capsys):
    from phrvla import RANDOM_INIT_FLAG
    from phrvla.pipeline import run, write_results

    p = _pipeline(tmp_path)
    evals = {s.name: s for s in p.steps if s.name.startswith("evaluate")}
    assert evals["evaluate phr-s1"].argv[-1] == f"--output_dir={tmp_path / 'eval' / 'phr-s1'}"
    (tmp_path / "eval" / "phr-s0").mkdir(parents=True)  # a crashed lerobot-eval leaves its directory
    assert evals["evaluate phr-s0"].todo() == []  # so the step runs again until eval_info.json is there
    T, F = True, False
    runs = {  # suite rates -> the average, the mean of the two suites
        "phr-s0": {"libero_spatial": [[T, T], [T, F]], "libero_object": [[T, T], [T, T]]},  # .75, 1 -> .875
        "phr-s1": {"libero_spatial": [[T, F], [T, F]], "libero_object": [[T, T], [T, F]]},  # .5, .75 -> .625
        "smolvla-s0": {"libero_spatial": [[F, F], [F, F]], "libero_object": [[F, F], [F, F]]},  # 0, 0 -> 0
        "smolvla-s1": {"libero_spatial": [[T, F], [F, F]], "libero_object": [[T, T], [T, F]]},  # .25, .75 -> .5
    }
    for tag, suites in runs.items():
        _dump(_eval_info(suites), tmp_path / "eval" / tag)
    assert evals["evaluate phr-s0"].todo() is None
    vlm = tmp_path / "models" / "smolvlm-tiny"
    vlm.mkdir(parents=True)
    (vlm / "config.json").write_text(json.dumps({RANDOM_INIT_FLAG: True}))

    p.steps = list(evals.values())  # data, store and checkpoints are not needed: every evaluation is done
    assert run(p) == tmp_path / "results.md"  # run writes the table for lerobot-eval too
    assert "skip (done): evaluate smolvla-s1" in capsys.readouterr().out
    md = write_results(p).read_text()
    lines = md.splitlines()
    assert "| | phr-s0 | phr-s1 | smolvla-s0 | smolvla-s1 |" in lines  # one column per run and seed
    assert "| libero_spatial | 75.0% | 50.0% | 0.0% | 25.0% |" in lines
    assert "| libero_object | 100.0% | 75.0% | 0.0% | 75.0% |" in lines
    assert "| **Average** | **87.5%** | **62.5%** | **0.0%** | **50.0%** |" in lines
    assert "| episodes | 8 | 8 | 8 | 8 |" in lines
    assert "| libero_spatial/1 (libero_spatial) | 50.0% | 50.0% | 0.0% | 0.0% |" in lines
    labels = [line.split(" | ")[0] for line in lines if line.startswith("| ")]
    assert labels[1:5] == ["| libero_spatial", "| libero_object", "| **Average**", "| episodes"]
    # phr: mean(.875, .625) = .75, sample std = .25 / sqrt(2) = .177; smolvla: mean(0, .5) = .25, std .5 / sqrt(2)
    assert "| phr | 0.750 ± 0.177 | 2 |" in lines and "| smolvla | 0.250 ± 0.354 | 2 |" in lines
    assert "WARNING: the VLM is randomly initialised" in md
    assert "lerobot's own overall figure (all episodes pooled): phr-s0 87.5%" in md
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["summary"]["phr"]["mean"] == pytest.approx(0.75)
    assert saved["summary"]["smolvla"]["std"] == pytest.approx(0.5 / 2**0.5)
    assert saved["runs"]["smolvla-s1"]["tasks"]["libero_object/1"]["success_rate"] == 0.5


def test_a_missing_or_malformed_eval_info_is_one_line_naming_the_file(tmp_path):
    from phrvla.pipeline import write_results

    p = _pipeline(tmp_path)
    missing = tmp_path / "eval" / "phr-s0" / "eval_info.json"
    with pytest.raises(PhrvlaError) as e:
        write_results(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{missing} does not exist")
    assert f"lerobot-eval ... --output_dir {missing.parent}" in msg

    evaluate = next(s for s in p.steps if s.name == "evaluate phr-s0")
    no_successes = {"per_task": [{"task_group": "a", "task_id": 0, "metrics": {}}]}
    for text, why in [
        ("{not json", "JSONDecodeError"),
        ('{"per_group": {}}', "no per_task list"),
        (json.dumps(no_successes), "per_task[0] lacks"),
    ]:
        missing.parent.mkdir(parents=True, exist_ok=True)
        missing.write_text(text)
        with pytest.raises(PhrvlaError) as e:
            read_eval_info(missing.parent)
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"{missing} is not lerobot-eval's eval_info.json") and why in msg
        assert evaluate.todo() == []  # so re-running the pipeline evaluates again (was: "skip (done)" for ever)
    _dump(_eval_info({"libero_spatial": [[True, False]]}), missing.parent)
    assert evaluate.todo() is None
