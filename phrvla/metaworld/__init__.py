"""Meta-World: scripted-expert demonstrations (`record`) and closed-loop evaluation (`evaluate`).

Both use `env.MetaworldSim`, lerobot's own Meta-World environment at a chosen render size.
"""

import json
from importlib.util import find_spec
from pathlib import Path

from phrvla.errors import PhrvlaError

SIDECAR = "meta/phrvla_record.json"  # a recording's per-attempt bookkeeping, next to lerobot's own metadata
# lerobot's own task table, read as lerobot.envs.metaworld reads it, without importing that module (mujoco, torch):
# a pipeline's dry run compares recordings with it
_TABLE = json.loads((Path(find_spec("lerobot").origin).parent / "envs" / "metaworld_config.json").read_text())
TASK_DESCRIPTIONS: dict[str, str] = _TABLE["TASK_DESCRIPTIONS"]
TIERS = {tier: tuple(tasks) for tier, tasks in _TABLE["DIFFICULTY_TO_TASKS"].items()}  # easy, medium, hard, very_hard


def tier_of(task: str) -> str | None:
    """The difficulty tier lerobot assigns to a task; None for a name that is no Meta-World task."""
    return next((tier for tier, tasks in TIERS.items() if task in tasks), None)


def tier_means(per_task: dict[str, dict]) -> dict[str, dict]:
    """Per difficulty tier present, in lerobot's tier order: the mean of its tasks' success rates (None where none
    has one), its task and episode counts. `per_task`: {task: {"tier", "success_rate", "num_episodes"}}."""
    tiers = {}
    for tier in TIERS:
        rows = [r for r in per_task.values() if r["tier"] == tier]
        rates = [r["success_rate"] for r in rows if r["success_rate"] is not None]
        if rows:
            tiers[tier] = {
                "success_rate": sum(rates) / len(rates) if rates else None,
                "num_tasks": len(rows),
                "num_episodes": sum(r["num_episodes"] for r in rows),
            }
    return tiers


def add_task_arguments(parser) -> None:
    """`--tasks a,b` or `--tier NAME` (exactly one), as `resolve_tasks` reads them; no mujoco import."""
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--tasks", help="comma-separated Meta-World tasks, e.g. reach-v3,push-v3")
    which.add_argument("--tier", help="a difficulty tier: easy, medium, hard or very_hard")


def resolve_tasks(tasks: str | None, tier: str | None) -> tuple[str, ...]:
    """The task list of `--tasks a,b` or `--tier NAME` (exactly one of them), checked against lerobot's list."""
    if (tasks is None) == (tier is None):
        raise PhrvlaError(
            "give exactly one of --tasks (e.g. reach-v3,push-v3) or --tier (easy, medium, hard, very_hard)"
        )
    if tier is not None:
        if tier not in TIERS:
            raise PhrvlaError(f"unknown tier '{tier}'; use one of {', '.join(TIERS)}")
        return TIERS[tier]
    names = tuple(t.strip().removeprefix("metaworld-") for t in tasks.split(",") if t.strip())
    unknown = [t for t in names if t not in TASK_DESCRIPTIONS]
    if unknown or not names:
        raise PhrvlaError(
            f"unknown Meta-World task {', '.join(map(repr, unknown)) or repr(tasks)}; "
            f"tasks look like reach-v3 (the 50 names are in lerobot/envs/metaworld_config.json)"
        )
    return tuple(dict.fromkeys(names))
