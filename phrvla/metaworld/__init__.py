"""Meta-World: scripted-expert demonstrations (`record`) and closed-loop evaluation (`evaluate`).

Both use `env.MetaworldSim`, lerobot's own Meta-World environment at a chosen render size.
"""

SIDECAR = "meta/phrvla_record.json"  # a recording's per-attempt bookkeeping, next to lerobot's own metadata


def add_task_arguments(parser) -> None:
    """`--tasks a,b` or `--tier NAME` (exactly one), as `env.resolve_tasks` reads them; no mujoco import."""
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--tasks", help="comma-separated Meta-World tasks, e.g. reach-v3,push-v3")
    which.add_argument("--tier", help="a difficulty tier: easy, medium, hard or very_hard")
