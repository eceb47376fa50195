"""Results of `lerobot-eval` (LIBERO; Meta-World too) in the schema of `phrvla-eval`'s results.json.

lerobot 0.4.4's `lerobot-eval --output_dir DIR` writes `DIR/eval_info.json` (`eval_main` dumps what
`eval_policy_all` returns):

    per_task   [{"task_group": "libero_spatial", "task_id": 0,
                 "metrics": {"sum_rewards": [...], "max_rewards": [...], "successes": [true, false, ...],
                             "video_paths": [...]}}, ...]          one entry per task, lists per episode
    per_group  {"libero_spatial": {"pc_success": 86.7, "n_episodes": 300, ...}, ...}   percent
    overall    {"pc_success": ..., "n_episodes": ..., ...}      every episode pooled

`read_eval_info` turns that into `{"tasks", "tiers", "average"}` as `phrvla.metaworld.evaluate.summarize`
builds them, so `compare_tables` puts LIBERO runs side by side like Meta-World ones:

- a task is named `<group>/<task_id>` (e.g. `libero_spatial/0`); its success rate is the mean of its
  episodes' successes, as a fraction;
- a group (a LIBERO suite) is the success over all its episodes, which is lerobot's own
  `per_group.pc_success` / 100 (checked against the file); lerobot-eval runs the same number of
  episodes for every task, so this is also the mean of the suite's tasks;
- the average is the mean of the groups, as the paper averages its four suites (with equal episodes
  per suite it equals lerobot's `overall.pc_success`, which is kept next to it as `lerobot_overall`).

Meta-World runs (`--env.type=metaworld`), where lerobot 0.4.4 makes every task named in `--env.task` a group of
its own and a tier named there (`easy`) a group of its tasks by id, are read as phrvla-eval writes them: a task by
its name (`reach-v3`) in its difficulty tier, a tier the mean of its tasks.

A metric value may be a per-episode list (what lerobot 0.4.4's `eval_one` writes) or a scalar; a
scalar counts as one value, as lerobot's own `_accumulate_to` counts it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from phrvla.errors import PhrvlaError
from phrvla.metaworld import TIERS, tier_means, tier_of  # the task lists only: no simulator import

FILENAME = "eval_info.json"
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")  # table order


def _values(value) -> list[float]:
    """A metric as lerobot's `_accumulate_to` accumulates it: a list is extended, a scalar appended."""
    if value is None:
        return []
    return [float(v) for v in value] if isinstance(value, list) else [float(value)]


def _mean(xs: list[float]) -> float | None:
    """`np.nanmean` as lerobot aggregates; None (not NaN: results.json stays valid JSON) when empty."""
    xs = [x for x in xs if not math.isnan(x)]
    return sum(xs) / len(xs) if xs else None


def _rate(pc) -> float | None:
    """A lerobot `pc_success` (percent, possibly NaN) as a fraction; None when absent or not a number."""
    try:
        pc = float(pc)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(pc) else pc / 100


def _metaworld_task(group: str, task_id: int) -> str | None:
    """The Meta-World task of lerobot-eval's (group, task id), as lerobot's `create_metaworld_envs` builds them: a
    tier (`easy`) lists its tasks by id, any other group is one task (id 0), `metaworld-` prefix or not; None for
    an entry that is not Meta-World."""
    group = group.removeprefix("metaworld-")
    if group in TIERS:
        return TIERS[group][task_id] if 0 <= task_id < len(TIERS[group]) else None
    return group if tier_of(group) and task_id == 0 else None


def _as_metaworld(entries: list[tuple[str, int, list[float], list | None]]) -> tuple[dict, dict] | None:
    """lerobot-eval's Meta-World results (`reach-v3/0`, or `easy/3` with `--env.task=easy`) as phrvla-eval writes
    them: a task by its name in its difficulty tier (episodes of a task given twice pooled), a tier the mean of its
    tasks (so that both evaluators' runs share rows in one table, and the average is the mean of the tiers, as the
    paper's). None when some entry is not a Meta-World task."""
    names = [_metaworld_task(group, task_id) for group, task_id, _, _ in entries]
    if None in names:
        return None
    pooled: dict[str, tuple[list[float], list | None]] = {}
    for name, (_, _, successes, episodes) in zip(names, entries, strict=True):
        before, listed = pooled.get(name, ([], []))
        pooled[name] = (before + successes, None if episodes is None or listed is None else listed + episodes)
    named = {}
    for tier in TIERS:  # rows in lerobot's tier order, tasks as listed within each
        for name, (successes, episodes) in pooled.items():
            if tier_of(name) == tier:
                named[name] = {"tier": tier, "success_rate": _mean(successes), "num_episodes": len(successes)}
                if episodes is not None:
                    named[name]["episodes"] = [{"success": bool(e)} for e in episodes]
    return named, tier_means(named)


def read_eval_info(path: str | Path) -> dict:
    """The results of one lerobot-eval run, in phrvla-eval's results.json schema.

    Args:
        path: `eval_info.json` or the `--output_dir` lerobot-eval wrote it to.

    Returns:
        `{"tasks": {"<group>/<id>": {"tier", "task_id", "success_rate", "num_episodes", "episodes"}},
        "tiers": {group: {"success_rate", "num_tasks", "num_episodes"}}, "average": {"success_rate",
        "num_tasks", "num_episodes", "lerobot_overall"}, "settings": {...}}`; rates are fractions.

    Raises:
        PhrvlaError: the file is missing or is not lerobot-eval's eval_info.json.
    """
    path = Path(path)
    if not (path.is_file() or path.name == FILENAME):
        path = path / FILENAME
    run = f"run the evaluate step (lerobot-eval ... --output_dir {path.parent})"
    if not path.is_file():
        raise PhrvlaError(f"{path} does not exist; {run} first")

    def bad(what: str) -> PhrvlaError:
        return PhrvlaError(f"{path} is not lerobot-eval's eval_info.json ({what}); {run} again")

    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise bad(f"{type(e).__name__}: {e}".splitlines()[0]) from e
    if not isinstance(info, dict) or not isinstance(info.get("per_task"), list) or not info["per_task"]:
        raise bad("no per_task list")

    entries = []
    for i, entry in enumerate(info["per_task"]):
        try:
            group, task_id, metrics = str(entry["task_group"]), int(entry["task_id"]), entry["metrics"]
            raw = metrics["successes"]
            successes = _values(raw)
        except (KeyError, TypeError, ValueError) as e:
            raise bad(f"per_task[{i}] lacks task_group, task_id or metrics.successes ({type(e).__name__})") from e
        entries.append((group, task_id, successes, raw if isinstance(raw, list) else None))

    seen = list(dict.fromkeys(e[0] for e in entries))
    order = [g for g in LIBERO_SUITES if g in seen] + [g for g in seen if g not in LIBERO_SUITES]
    entries.sort(key=lambda e: (order.index(e[0]), e[1]))
    tasks = {}
    for group, task_id, successes, episodes in entries:
        name = f"{group}/{task_id}"
        if name in tasks:
            raise bad(f"task {name} appears twice")
        tasks[name] = {
            "tier": group,
            "task_id": task_id,
            "success_rate": _mean(successes),
            "num_episodes": len(successes),
        }
        if episodes is not None:  # per-episode successes (lerobot 0.4.4); a scalar is already a task's mean
            tasks[name]["episodes"] = [{"success": bool(e)} for e in episodes]

    per_group = info.get("per_group") if isinstance(info.get("per_group"), dict) else {}
    tiers = {}
    for group in order:
        pooled = [s for e in entries if e[0] == group for s in e[2]]
        rate = _mean(pooled)
        lerobot = per_group.get(group)
        theirs = _rate(lerobot.get("pc_success")) if isinstance(lerobot, dict) else None
        if rate is not None and theirs is not None and abs(rate - theirs) > 1e-6:
            raise bad(f"per_group {group} pc_success {100 * theirs:.2f} disagrees with its per_task successes")
        tiers[group] = {
            "success_rate": rate,
            "num_tasks": sum(e[0] == group for e in entries),
            "num_episodes": len(pooled),
        }

    metaworld = _as_metaworld(entries)
    if metaworld is not None:
        tasks, tiers = metaworld
    rates = [t["success_rate"] for t in tiers.values() if t["success_rate"] is not None]
    overall = info.get("overall") if isinstance(info.get("overall"), dict) else {}
    average = {
        "success_rate": sum(rates) / len(rates) if rates else None,  # the mean of the groups (suites)
        "num_tasks": len(tasks),
        "num_episodes": sum(t["num_episodes"] for t in tasks.values()),
        "lerobot_overall": {  # lerobot's own figure: every episode pooled
            "success_rate": _rate(overall.get("pc_success")),
            "num_episodes": overall.get("n_episodes"),
        },
    }
    settings = {"evaluator": "lerobot-eval", "eval_info": str(path)}
    return {"tasks": tasks, "tiers": tiers, "average": average, "settings": settings}
