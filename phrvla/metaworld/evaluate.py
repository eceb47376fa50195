"""Closed-loop evaluation of an exported SmolVLA checkpoint on Meta-World (`phrvla-eval`).

The policy and its saved pre/post processors are loaded as lerobot-eval loads them, and every task
runs through lerobot's own `eval_policy` (rollout, success = any success before the episode ends)
in a `gym.vector.SyncVectorEnv` of `MetaworldSim` environments. Episode i of every task is reset with
seed `seed + i`, and the global RNGs are reset with lerobot's `set_seed(seed)` before each task, so a
task's result does not depend on which other tasks are evaluated.

Results follow the paper's Meta-World table: success per task, per difficulty tier (the mean of its
tasks), and the average (the mean of the evaluated tiers, as the paper averages its four tiers).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from phrvla.errors import PhrvlaError, check_device_present, first_line
from phrvla.metaworld import tier_means
from phrvla.metaworld.env import (
    IMAGE_KEY,
    MAX_STEPS,
    STATE_KEY,
    TIER_NAMES,
    TIERS,
    check_image_size,
    check_max_steps,
    check_seed,
    make_env,
    tier_of,
)
from phrvla.paths import enclosing_data, writable_dir

log = logging.getLogger("phrvla.metaworld")
ENV_INPUTS = (IMAGE_KEY, STATE_KEY)  # what lerobot's Meta-World env gives a policy
ENV_DIM = 4  # its state (hand x, y, z, gripper) and action (dx, dy, dz, gripper) widths
PROCESSORS = ("policy_preprocessor.json", "policy_postprocessor.json")  # what phrvla-train and lerobot export


@dataclass
class EvalConfig:
    """What `phrvla-eval` evaluates."""

    policy_path: Path  # an exported checkpoint: OUTPUT_DIR/checkpoints/last/pretrained_model
    out: Path  # results directory (results.json, results.md)
    tasks: tuple[str, ...]  # Meta-World task names
    num_episodes: int = 10  # episodes per task
    seed: int = 1000  # episode i is reset with seed + i (keep it apart from the recording's seeds)
    image_size: int | None = None  # render size; None: the checkpoint's camera size (SmolVLA resizes it itself)
    max_steps: int = MAX_STEPS  # steps per episode (lerobot-eval: 500)
    device: str = "cpu"
    batch_size: int = 1  # environments stepped together (lerobot-eval's --eval.batch_size)
    progress: bool = True

    def __post_init__(self):
        self.policy_path, self.out = Path(self.policy_path), Path(self.out)
        if not (self.policy_path / "config.json").is_file():
            raise PhrvlaError(
                f"--policy-path {self.policy_path}: no config.json there; "
                "point it at an exported checkpoint, e.g. OUTPUT_DIR/checkpoints/last/pretrained_model"
            )
        check_settings(self.tasks, self.num_episodes, self.batch_size, self.image_size, self.max_steps, self.seed)
        if self.device != "mps":  # Apple's GPU: lerobot and safetensors take it too
            check_device_present(self.device)  # was: safetensors' or torch's traceback once the policy loaded
        inside = enclosing_data(self.out, itself=True)  # results written into a dataset or a store
        if inside:
            raise PhrvlaError(f"--out {self.out} is inside {inside}; choose a directory outside it")


def check_settings(
    tasks: list[str], num_episodes: int, batch_size: int, image_size: int, max_steps: int, seed: int
) -> None:
    """The evaluation's values, without its checkpoint (a pipeline checks them before the checkpoint exists)."""
    if not tasks:
        raise PhrvlaError("no tasks to evaluate; give --tasks or --tier")
    if num_episodes < 1 or batch_size < 1:
        raise PhrvlaError(f"--episodes {num_episodes} and --batch-size {batch_size} must be >= 1")
    if image_size is not None:
        check_image_size(image_size)
    check_max_steps(max_steps)
    check_seed(seed)  # was: numpy's ValueError once the policy had loaded


def load_policy(path: Path, device: str):
    """The SmolVLA of an exported checkpoint and its saved processors, as lerobot-eval builds them."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from safetensors import SafetensorError

    from phrvla.policy.loading import WEIGHTS, load_smolvla

    try:
        kind = json.loads((path / "config.json").read_text()).get("type")
    except (OSError, ValueError, AttributeError):
        kind = None
    if kind == "phrvla":  # lerobot alone does not know the type: say where the exported SmolVLA is
        raise PhrvlaError(
            f"{path} is a phrvla training state (future head included); evaluate the exported SmolVLA, "
            "OUTPUT_DIR/checkpoints/<step>/pretrained_model"
        )
    try:
        config = PreTrainedConfig.from_pretrained(path)
    except Exception as e:
        what = first_line(e)[:160]  # some dump a whole config
        raise PhrvlaError(
            f"cannot load a policy config from {path} ({type(e).__name__}: {what}); point --policy-path at an "
            "exported SmolVLA, e.g. OUTPUT_DIR/checkpoints/last/pretrained_model"
        ) from e
    if config.type != "smolvla":
        raise PhrvlaError(f"{path} holds a '{config.type}' policy; evaluate the exported SmolVLA (pretrained_model/)")
    extra = sorted(set(config.input_features) - set(ENV_INPUTS))
    if extra or IMAGE_KEY not in config.input_features:
        raise PhrvlaError(
            f"{path} expects inputs {sorted(config.input_features)}, but the Meta-World env gives only "
            f"{', '.join(ENV_INPUTS)}; train on {IMAGE_KEY} and {STATE_KEY} only (the gripper camera is a target)"
        )
    widths = {
        what: tuple(getattr(features.get(key), "shape", ()))
        for what, features, key in (
            ("state", config.input_features, STATE_KEY),
            ("action", config.output_features, "action"),
        )
    }
    if any(shape != (ENV_DIM,) for shape in widths.values()):
        seen = ", ".join(f"{what} {list(shape)}" for what, shape in widths.items())
        raise PhrvlaError(
            f"{path} was trained on {seen}, but the Meta-World env gives a state of {ENV_DIM} and takes actions of "
            f"{ENV_DIM} (hand position, gripper); evaluate a policy trained on Meta-World data (phrvla-make-metaworld)"
        )
    for name in PROCESSORS:
        if not (path / name).is_file():
            raise PhrvlaError(f"{path} has no {name}; export it with its processors (phrvla-train does)")
    if not (path / WEIGHTS).is_file():
        raise PhrvlaError(f"{path} has no {WEIGHTS}: the checkpoint lacks its weights; copy it whole")
    config.device = device
    try:
        policy = load_smolvla(path, config)  # its own weights file cut short: one line from there
    # e.g. the VLM it is built around cannot be found (hub offline, moved), or its weights are damaged
    except (OSError, ValueError, SafetensorError) as e:
        why = f"{type(e).__name__}: {first_line(e)[:160]}"
        vlm = config.vlm_model_name
        hint = (
            f"its config says load_vlm_weights: true (as lerobot/smolvla_base's does), so lerobot reads the VLM's "
            f"weights and processor from {vlm} before the checkpoint's own: make that hub id reachable or cached, or "
            "point vlm_model_name at a local copy"
            if config.load_vlm_weights
            else f"lerobot reads the VLM's processor from {vlm}: make it reachable"
        )
        raise PhrvlaError(f"cannot load the policy in {path} ({why}); {hint}") from e
    try:
        pre, post = make_pre_post_processors(
            policy_cfg=config,
            pretrained_path=str(path),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
    except (OSError, ValueError, SafetensorError) as e:  # a processor file cut short, or one of its state files lost
        raise PhrvlaError(  # (was: a JSONDecodeError traceback, or huggingface_hub's error about the hub)
            f"cannot load the processors saved in {path} ({type(e).__name__}: {first_line(e)[:160]}); the "
            f"checkpoint's {' / '.join(PROCESSORS)} or the state files they name are damaged or missing: copy the "
            "checkpoint whole again"
        ) from e
    return policy, pre, post


def random_init_parts(config) -> str | None:
    """What is untrained, as the start of a sentence ("its VLM (DIR) is"), when the checkpoint's policy was built
    around a VLM that `phrvla.tiny` made untrained (its config says so); else None. The checkpoint's own weights were
    trained from there, and cannot be told apart."""
    from phrvla import is_random_init

    vlm = Path(config.vlm_model_name or "")
    try:
        flagged = is_random_init(vlm)
    except (OSError, ValueError, AttributeError):
        flagged = False
    return f"its VLM ({vlm}) is" if flagged else None


def evaluate(cfg: EvalConfig) -> dict:
    """Evaluates the checkpoint on every task; writes `results.json` and `results.md`; returns the results."""
    import contextlib
    from unittest import mock

    import gymnasium as gym
    import lerobot.scripts.lerobot_eval as lerobot_eval
    import torch
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    start = time.perf_counter()
    writable_dir(cfg.out, "--out", create=False)  # before the rollouts, whose results would otherwise be lost
    policy, pre, post = load_policy(cfg.policy_path, cfg.device)
    shape = tuple(policy.config.input_features[IMAGE_KEY].shape)  # (3, H, W), as recorded
    square = len(shape) == 3 and shape[0] == 3 and shape[1] == shape[2]
    if cfg.image_size is None and not square:  # was: its last number taken as the size
        raise PhrvlaError(
            f"{cfg.policy_path} records {IMAGE_KEY} frames of shape {list(shape)}; Meta-World renders square RGB "
            "frames (3, H, H): evaluate a policy trained on phrvla-make-metaworld data"
        )
    trained_at = shape[-1] if square else None
    image_size = cfg.image_size or trained_at
    if cfg.image_size is None and not 16 <= trained_at <= 480:  # was: blamed on an --image-size never given
        raise PhrvlaError(
            f"the policy was trained on {trained_at} px frames, which Meta-World cannot render here; pass --image-size "
            "16 to 480"
        )
    check_image_size(image_size)
    if trained_at is not None and image_size != trained_at:
        log.warning(
            "rendering at %d px, but the policy was trained on %d px frames: SmolVLA resizes them, but the detail it "
            "sees differs from training (leave --image-size out to render at %d)", image_size, trained_at, trained_at
        )  # fmt: skip
    untrained = random_init_parts(policy.config)
    if untrained:
        log.warning("WARNING: %s randomly initialised: the success rates say nothing about the method", untrained)
    env_pre, env_post = make_env_pre_post_processors(MetaworldEnvConfig(task=",".join(cfg.tasks)), policy.config)
    per_task = {}
    # lerobot's rollout bars switch off only inside SLURM: --no-progress tells eval_policy it is there
    bars = contextlib.nullcontext() if cfg.progress else mock.patch.object(lerobot_eval, "inside_slurm", lambda: True)
    for task in tqdm(cfg.tasks, desc="tasks", disable=not cfg.progress or len(cfg.tasks) == 1):
        factory = partial(make_env, task, image_size=image_size, max_steps=cfg.max_steps)
        envs = gym.vector.SyncVectorEnv([factory] * cfg.batch_size)
        set_seed(cfg.seed)
        try:
            with torch.no_grad(), bars:
                info = eval_policy(
                    envs, policy, env_pre, env_post, pre, post, n_episodes=cfg.num_episodes, start_seed=cfg.seed
                )
        finally:
            envs.close()
        episodes = [{"seed": e["seed"], "success": bool(e["success"])} for e in info["per_episode"]]
        per_task[task] = {
            "tier": tier_of(task),
            "success_rate": sum(e["success"] for e in episodes) / len(episodes),
            "num_episodes": len(episodes),
            "episodes": episodes,
        }
        log.info("%s: success %.0f%% of %d episodes", task, 100 * per_task[task]["success_rate"], len(episodes))
    results = summarize(per_task)
    results["settings"] = {
        "policy_path": str(cfg.policy_path),
        "episodes_per_task": cfg.num_episodes,
        "seed": cfg.seed,
        "image_size": image_size,
        "max_steps": cfg.max_steps,
        "device": cfg.device,
        "batch_size": cfg.batch_size,
        "seconds": round(time.perf_counter() - start, 1),
    }
    if untrained:
        results["settings"]["random_init"] = untrained
    write_results(results, cfg.out)
    return results


def summarize(per_task: dict[str, dict]) -> dict:
    """Adds the per-tier means and the average (the mean of the tiers present) to per-task results."""
    tiers = tier_means(per_task)
    average = {
        "success_rate": sum(t["success_rate"] for t in tiers.values()) / len(tiers),
        "num_tasks": len(per_task),
        "num_episodes": sum(r["num_episodes"] for r in per_task.values()),
    }
    return {"tasks": per_task, "tiers": tiers, "average": average}


def _pct(rate: float | None) -> str:
    return "–" if rate is None or math.isnan(rate) else f"{100 * rate:.1f}%"


def results_table(results: dict) -> str:
    """The Markdown results of one run: the paper's tier table, then one row per task."""
    return compare_tables({"success": results})


def compare_tables(results: dict[str, dict]) -> str:
    """One Markdown table of several evaluated runs side by side (a column per run, e.g. PHR vs λ = 0).

    Args:
        results: run name -> the dict `evaluate` returned (or read from its results.json).

    Returns:
        Markdown: a row per tier present in any run, the average, the episodes, then a row per task.
        A run without a task or tier shows "–". Groups that are not Meta-World tiers (LIBERO suites,
        from `phrvla.lerobot_eval`) follow the tiers in first-seen order, shown by their own name,
        and so does a task's group label.
    """
    names = list(results)
    groups = list(dict.fromkeys(g for r in results.values() for g in r["tiers"]))
    tiers = [t for t in TIERS if t in groups] + [g for g in groups if g not in TIERS]
    tasks = list(dict.fromkeys(task for r in results.values() for task in r["tasks"]))
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]

    def row(label: str, cells: list[str]) -> None:
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    for tier in tiers:
        row(TIER_NAMES.get(tier, tier), [_pct(r["tiers"].get(tier, {}).get("success_rate")) for r in results.values()])
    row("**Average**", [f"**{_pct(r['average']['success_rate'])}**" for r in results.values()])
    row("episodes", [str(r["average"]["num_episodes"]) for r in results.values()])
    for task in tasks:
        cells = [_pct(r["tasks"][task]["success_rate"]) if task in r["tasks"] else "–" for r in results.values()]
        group = _group_of(task, results)
        row(f"{task} ({TIER_NAMES.get(group, group)})" if group else task, cells)
    return "\n".join(lines) + "\n"


def _group_of(task: str, results: dict[str, dict]) -> str | None:
    """A Meta-World task's tier; any other task's group as the first run that has it recorded it."""
    return tier_of(task) or next(
        (r["tasks"][task].get("tier") for r in results.values() if r["tasks"].get(task, {}).get("tier")), None
    )


def write_results(results: dict, out: Path) -> None:
    """Writes `results.json` and `results.md` (the table plus the settings) to `out`."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    s = results.get("settings", {})
    head = ", ".join(f"{k} {v}" for k, v in s.items() if k not in ("policy_path", "random_init"))
    md = f"# Meta-World closed-loop evaluation\n\nPolicy: `{s.get('policy_path')}`; {head}.\n\n"
    if s.get("random_init"):
        md += f"**WARNING: {s['random_init']} randomly initialised: these rates say nothing about the method.**\n\n"
    md += "Success rate; a tier is the mean of its tasks, the average the mean of the tiers.\n\n"
    (out / "results.md").write_text(md + results_table(results))


def read_results(out: str | Path) -> dict:
    """The results a run wrote to `out/results.json` (for `compare_tables`)."""
    path = Path(out) / "results.json"
    if not path.is_file():
        raise PhrvlaError(f"{path} does not exist; run phrvla-eval --out {out} first")
    try:
        results = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:  # e.g. cut short by a full disk
        why = f"{type(e).__name__}: {first_line(e)}"
    else:
        missing = [k for k in ("tasks", "tiers", "average") if not isinstance(results, dict) or k not in results]
        why = f"no {missing[0]}" if missing else _shape_problem(results)
        if why is None:
            return results
    raise PhrvlaError(f"{path} is not phrvla-eval's results.json ({why}); run phrvla-eval --out {out} again")


def _shape_problem(results: dict) -> str | None:
    """What in a results.json the results table could not read (was: a KeyError or TypeError traceback in the
    pipeline's results step), or a success rate outside 0..1; None when it reads."""
    for name in ("tasks", "tiers"):
        if not isinstance(results[name], dict):
            return f"{name} is not an object"
    rows = [(f"{name}.{k}", v) for name in ("tasks", "tiers") for k, v in results[name].items()]
    for where, row in [*rows, ("average", results["average"])]:
        if not isinstance(row, dict):
            return f"{where} is not an object"
        rate, count = row.get("success_rate"), row.get("num_episodes")
        if rate is not None and not (isinstance(rate, int | float) and not isinstance(rate, bool) and 0 <= rate <= 1):
            return f"{where}.success_rate {json.dumps(rate)} is not a fraction in 0..1"
        if not isinstance(count, int) or isinstance(count, bool):
            return f"{where}.num_episodes {json.dumps(count)} is not an integer"
    return None
