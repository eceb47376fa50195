"""One experiment from one declarative TOML config: data, precompute, train, evaluate, results table.

A config (`pipelines/*.toml`) has the sections below; every key of `precompute`, `train`, a
`[[runs]]` entry and `eval` is the long option of the matching CLI (`--batch-size` -> `batch_size`),
checked against that CLI's own parser when the config is loaded, so a config cannot name an
option that does not exist.

    base                                 another config (relative path) this one extends: its sections are
                                         merged key by key, `runs` and `eval` are replaced
    name, description, hardware          what the experiment is and what it is sized for
    [data]       repo_id, root; for Meta-World data not on disk yet: record = {phrvla-make-metaworld options}
    [precompute] phrvla-precompute options (encoder, encoder_path, cameras, ...) and out, the store
    [train]      phrvla-train options shared by every run; seeds = [..] runs each run once per seed
    [[runs]]     name + the options that differ (lambda, camera, granularity, target, ...)
    [eval]       phrvla-eval options (Meta-World), or command = ["lerobot-eval", ...] with {policy_path}
                 and {out} placeholders for benchmarks phrvla-eval does not run (LIBERO)

`encoder_path = "tiny"` / `vlm_path = "tiny"` build random-weight models locally (no hub; the
store, logs and results say they are untrained). Outputs go under `output_dir` (default
`outputs/<name>`): `runs/<run>-s<seed>/` (training), `eval/<run>-s<seed>/`, `results.md`/`.json`,
`plots/` and `store-report.html` (phrvla-inspect). The results table reads phrvla-eval's
`results.json` of each run and seed, or lerobot-eval's `eval_info.json` when `[eval] command` runs it
(`phrvla.lerobot_eval`).

A step is done (skipped) only when its output is there and is what the config asks for now: a complete
store of this dataset, encoder, cameras and dtype; a run whose last checkpoint is at `steps` with the
config's settings (short of them: trained on with `--resume`); an evaluation written after the checkpoint
it evaluates. An output made with other settings stops the pipeline, naming the setting (docs/pipelines.md).
"""

from __future__ import annotations

import difflib
import functools
import io
import json
import logging
import os
import re
import shlex
import shutil
import statistics
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from phrvla.errors import PhrvlaError

log = logging.getLogger(__name__)
TINY = "tiny"
_NOT_BUILT: set[str] = set()  # the tiny models of this (dry) run not built yet
_REPLACED: dict[str, str] = {}  # the stores this run's precompute step replaces (overwrite = true) -> why
# what a lambda = 0 run (plain SmolVLA, no head) records but never uses
HEAD_ONLY = ("target_granularity", "target_type", "target_horizon", "target_stride", "target_cameras",
             "target_num_patches", "target_dim", "head_width", "head_num_heads")  # fmt: skip
# what a checkpoint records (`RUN_SETTINGS`, the PHR config) -> the [train] key that sets it
CONFIG_NAMES = {
    "global_batch": "batch_size",
    "lambda_align": "lambda",
    "target_granularity": "granularity",
    "target_type": "target",
    "target_horizon": "horizon",
    "target_stride": "stride",
    "target_cameras": "camera",
    "vlm_model_name": "vlm_path",
}
FROM_STORE = ("target_num_patches", "target_dim")  # what the store, not the config, gives a run
# phrvla-train options the pipeline gives each run itself
PIPELINE_SETS = {"targets", "output_dir", "resume", "dataset", "root"}
PIPELINE_SETS_HELP = (
    "targets: [precompute] out; output_dir: the output directory's runs/; resume: when a run is short of its steps; "
    "dataset and root: [data]; a run's seeds: [train] seeds"
)
# options of the other steps that the pipeline gives them itself, by section, with where they come from
SECTION_SETS = {
    "[precompute]": ({"dataset", "root"}, "dataset and root: [data]"),
    "[data] record": ({"out", "repo_id"}, "out: [data] root; repo_id: [data] repo_id"),
    "[eval]": ({"policy_path", "out"}, "policy_path: each run's last checkpoint; out: the output directory's eval/"),
}
EVAL_PLACEHOLDERS = {  # what an [eval] command must place
    "policy_path": 'each run\'s checkpoint, e.g. "--policy.path={policy_path}"',
    "out": 'the run\'s evaluation directory, e.g. "--output_dir={out}"',
}
SECTIONS = {"base", "name", "description", "hardware", "output_dir", "data", "precompute", "train", "runs", "eval"}
EXTERNAL_EVALUATORS = ("lerobot-eval",)  # [eval] command = [...] may run these
SHAPES = {"name": str, "description": str, "hardware": str, "output_dir": str, "data": dict, "precompute": dict,
          "train": dict, "runs": list, "eval": dict}  # fmt: skip
DATA_KEYS = {"repo_id": str, "root": str, "record": dict}
DATA_HELP = {"repo_id": "the dataset's LeRobot repo id", "root": "the dataset directory"}
KINDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "an array",
         dict: "a table"}  # fmt: skip
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # run and experiment names become directory names


@dataclass
class Pipeline:
    """A loaded, checked config."""

    path: Path
    name: str
    description: str
    hardware: str
    output_dir: Path
    data: dict
    precompute: dict
    train: dict
    runs: list[dict]
    seeds: list[int]
    eval: dict
    steps: list[Step] = field(default_factory=list)

    @property
    def store(self) -> Path:
        return Path(self.precompute["out"])


@dataclass
class Step:
    name: str  # e.g. "train phr-s0"
    cli: str  # the console script
    argv: list[str]
    # None when its output is there and is what the config asks for (skipped), else the arguments to add
    # (["--resume"] continues a run); raises when the output was made with other settings
    todo: Callable[[], list[str] | None] = list
    after: str = ""  # the step whose running makes this one run too (an evaluation after its run's training)
    stamp: Path | None = None  # written with the command once it succeeds, for `todo` to compare (evaluations)


STAMP = ".phrvla-step.json"  # an evaluation directory's record of the command that wrote it


def _options(section: dict, skip: Sequence[str] = ()) -> list[str]:
    """`{batch_size: 8, overwrite: true, cameras: [a, b]}` -> `--batch-size 8 --overwrite --cameras a,b`."""
    argv = []
    for key, value in section.items():
        if key in skip:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is False or value is None:
            continue
        elif isinstance(value, dict):  # policy_set = {chunk_size = 10}: repeated FIELD=VALUE
            for k, v in value.items():
                argv += [flag, f"{k}={json.dumps(v)}"]
        else:
            argv += [flag, ",".join(map(str, value)) if isinstance(value, list) else str(value)]
    return argv


def _parser(cli: str):
    from phrvla.cli import eval as eval_cli
    from phrvla.cli import inspect, make_metaworld, precompute, train

    return {
        "phrvla-inspect": inspect,
        "phrvla-make-metaworld": make_metaworld,
        "phrvla-precompute": precompute,
        "phrvla-train": train,
        "phrvla-eval": eval_cli,
    }[cli]


def _check_argv(cli: str, argv: list[str], where: str) -> None:
    """Parses argv with the CLI's own parser: unknown options and bad values stop here."""
    import contextlib
    import io

    parser = _parser(cli).build_parser()
    known = [o for o in parser._option_string_actions if o.startswith("--")]
    for flag in argv:  # before parsing: argparse names a missing required option first, not a misspelt one
        if re.fullmatch(r"--[a-z0-9-]+", flag) and flag not in known:
            close = difflib.get_close_matches(flag, known, n=1)
            hint = f"; did you mean {close[0]} (`{close[0][2:].replace('-', '_')}`)?" if close else ""
            raise PhrvlaError(f"{where}: unrecognized arguments: {flag} ({cli} has no such option{hint})")
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = parser.parse_args(argv)
    except SystemExit as e:
        msg = err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "invalid options"
        raise PhrvlaError(f"{where}: {msg.split(': error: ')[-1]} (an option of {cli})") from e
    if cli == "phrvla-train":  # its values too, before any step runs (was: found when that run started)
        _check_train_values(args, where)
    if cli == "phrvla-eval":  # (were found after every training run had finished)
        from phrvla.metaworld import resolve_tasks
        from phrvla.metaworld.evaluate import check_settings

        try:
            tasks = resolve_tasks(args.tasks, args.tier)
            check_settings(tasks, args.episodes, args.batch_size, args.image_size, args.max_steps, args.seed)
        except PhrvlaError as e:
            raise PhrvlaError(f"{where}: {e}") from e


def _check_train_values(args, where: str) -> None:
    """The values phrvla-train checks before it reads anything: its `TrainConfig`, the target settings and the
    `--policy-set` fields; `--device cuda` is checked as written, not against this machine."""
    from phrvla.cli.train import config_from_args
    from phrvla.errors import check_device
    from phrvla.policy_build import policy_overrides
    from phrvla.targets import TargetSpec

    try:
        check_device(args.device)
        cfg = config_from_args(args, device="cpu")
        TargetSpec(cfg.cameras or ("",), cfg.granularity, cfg.target_type, cfg.horizon, cfg.stride)
        chunk = policy_overrides(cfg).get("chunk_size", _chunk_size(cfg.policy_path))
    except PhrvlaError as e:
        raise PhrvlaError(f"{where}: {e}") from e
    if isinstance(chunk, int) and cfg.horizon * cfg.stride > chunk:  # as PHRVLAConfig judges it (was: at the run)
        raise PhrvlaError(
            f"{where}: horizon x stride = {cfg.horizon * cfg.stride} frames is longer than the action chunk "
            f"({chunk}); lower horizon or stride, or raise policy_set chunk_size"
        )


def _chunk_size(policy_path: str | None) -> int | None:
    """The action chunk a run gets without `policy_set chunk_size`: SmolVLA's default, or the pretrained policy's
    where its config is on disk (None: not known before the run)."""
    from phrvla.policy.configuration_phrvla import PHRVLAConfig

    if policy_path is None:
        return PHRVLAConfig.__dataclass_fields__["chunk_size"].default
    try:
        return json.loads((Path(policy_path) / "config.json").read_text()).get("chunk_size")
    except (OSError, ValueError, AttributeError):
        return None  # a hub id, or a config the run itself will refuse


def _store_cameras(p: Pipeline) -> tuple[list[str] | None, str]:
    """The cameras the store will hold, and where that is read: [precompute] `cameras`, else those of the store a
    precompute would resume (`default_cameras`), else the dataset's where it is on disk; None when not known yet."""
    from phrvla.store import TargetStore, is_store

    cameras = p.precompute.get("cameras")
    if isinstance(cameras, str):
        cameras = [c.strip() for c in cameras.split(",")]
    if cameras is not None:
        return cameras, "[precompute] cameras"
    info = Path(p.data["root"]) / "meta" / "info.json"
    try:
        if is_store(p.store) and not p.precompute.get("overwrite"):
            return TargetStore.open(p.store).cameras, f"the store {p.store} (a precompute resumes them)"
        if info.is_file():  # recorded already, or given
            features = json.loads(info.read_text())["features"]
            return [k for k, f in features.items() if f.get("dtype") in ("video", "image")], "the dataset"
    except (OSError, ValueError, KeyError, TypeError, AttributeError, PhrvlaError):
        pass  # phrvla-precompute names what is wrong with them
    return None, ""


def _check_camera(opts: dict, held: tuple[list[str] | None, str], where: str) -> None:
    """A run's target camera is one the store will hold (`held`: `_store_cameras`; was: found when that run
    started, after the steps before it)."""
    camera = opts.get("camera")
    names = camera if isinstance(camera, list) else [camera]  # a list is passed on joined, as phrvla-train reads it
    cameras, source = held
    missing = [c for c in names if c and c != "multicam" and cameras is not None and c not in cameras]
    if missing:
        raise PhrvlaError(
            f"{where}: camera {missing[0]} is not among the cameras of {source} ({', '.join(cameras)}), so not in "
            "the store; pick one of them or multicam"
        )


def _read(path: Path, depth: int = 0) -> dict:
    """The config's TOML, with its `base` chain merged in."""
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise PhrvlaError(f"cannot read pipeline config {path}: {e}") from e
    if "base" not in doc:
        return doc
    if depth > 8:
        raise PhrvlaError(f"pipeline config {path}: `base` chain too deep (a cycle?)")
    base = doc.pop("base")
    _expect(base, str, f"pipeline config {path}: `base`", " (the path of the config this one extends)")
    if not (path.parent / base).is_file():
        raise PhrvlaError(f"pipeline config {path}: its `base` {path.parent / base} does not exist")
    base = _read(path.parent / base, depth + 1)
    return _merged(base, {k: v for k, v in doc.items() if k != "eval"}) | (
        {"eval": doc["eval"]} if "eval" in doc else {}
    )


def _merged(base: dict, child: dict) -> dict:
    """`base` with `child`'s keys, tables merged key by key at every depth (a run's `policy_set` adds to the base's)."""
    out = dict(base)
    for key, value in child.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def _kind(value) -> str:
    """What a TOML value is, in the words of the messages."""
    return next((w for t, w in KINDS.items() if isinstance(value, t)), type(value).__name__)


def _expect(value, kind: type, what: str, example: str = "") -> None:
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise PhrvlaError(f"{what} must be {KINDS[kind]}{example}, got {_kind(value)}")


def _check_name(name, what: str) -> None:
    """A name that becomes one directory: never a path out of the outputs."""
    _expect(name, str, what)
    if not SAFE_NAME.fullmatch(name):
        raise PhrvlaError(
            f"{what} '{name}' must be a plain directory name (letters, digits, '.', '_', '-', not starting with '.')"
        )


def _check_shape(doc: dict, where: str) -> None:
    """Section types and required keys, before anything reads them."""
    for key, kind in SHAPES.items():
        if key in doc:
            _expect(doc[key], kind, f"{where}: `{key}`", " of tables ([[runs]] entries)" if key == "runs" else "")
    _check_name(doc["name"], f"{where}: `name`")
    data = doc["data"]
    unknown = sorted(set(data) - set(DATA_KEYS))
    if unknown:
        raise PhrvlaError(f"{where}: unknown key `data.{unknown[0]}`; [data] keys are {', '.join(DATA_KEYS)}")
    for key, kind in DATA_KEYS.items():
        if key != "record" and key not in data:
            raise PhrvlaError(f"{where}: [data] needs `{key}` ({DATA_HELP[key]})")
        if key in data:
            _expect(data[key], kind, f"{where}: `data.{key}`")
    if "out" not in doc["precompute"]:
        raise PhrvlaError(f"{where}: [precompute] needs `out` (the target store directory, e.g. stores/NAME.zarr)")
    _expect(doc["precompute"]["out"], str, f"{where}: `precompute.out`")
    if not doc["runs"]:
        raise PhrvlaError(f"{where}: `runs` is empty; add a [[runs]] entry per run")
    for i, r in enumerate(doc["runs"]):
        _expect(r, dict, f"{where}: runs[{i}]", " (a [[runs]] entry)")
        if "name" not in r:
            raise PhrvlaError(f"{where}: runs[{i}] needs a `name`")
        _check_name(r["name"], f"{where}: run name")
    # the options the pipeline gives each step itself, refused where a section sets them too (was: silently
    # overridden, or given twice on the step's command line with the config's value winning: argparse keeps the last)
    evaluated = {} if "command" in doc.get("eval", {}) else doc.get("eval", {})  # a command's options are its own
    sections = [
        (doc["train"], "[train]", PIPELINE_SETS, PIPELINE_SETS_HELP),
        *((r, f"run '{r['name']}'", PIPELINE_SETS | {"seed", "seeds"}, PIPELINE_SETS_HELP) for r in doc["runs"]),
        (doc["precompute"], "[precompute]", *SECTION_SETS["[precompute]"]),
        (data.get("record", {}), "[data] record", *SECTION_SETS["[data] record"]),
        (evaluated, "[eval]", *SECTION_SETS["[eval]"]),
    ]
    for section, what, keys, help_ in sections:
        given = sorted({k.replace("-", "_") for k in section} & keys)
        if given:
            raise PhrvlaError(f"{where}: {what} sets `{given[0]}`, which the pipeline sets itself ({help_}); remove it")
    episodes = doc["precompute"].get("episodes")
    if episodes is not None and not (
        isinstance(episodes, (str, list)) or (isinstance(episodes, int) and not isinstance(episodes, bool))
    ):
        raise PhrvlaError(
            f'{where}: `precompute.episodes` must be a string like "0-9,15", an integer or an array of them, '
            f"got {_kind(episodes)}"
        )
    names = [r["name"] for r in doc["runs"]]
    twice = next((n for n in names if names.count(n) > 1), None)
    if twice is not None:
        raise PhrvlaError(f"{where}: two [[runs]] entries are named '{twice}'; every run needs a distinct name")
    command = doc.get("eval", {}).get("command")
    if command is not None:
        _expect(
            command,
            list,
            f"{where}: `eval.command`",
            ' of strings, e.g. ["lerobot-eval", "--policy.path={policy_path}"]',
        )
        if not command or command[0] not in EXTERNAL_EVALUATORS:
            raise PhrvlaError(f"{where}: `eval.command` must start with one of {', '.join(EXTERNAL_EVALUATORS)}")
        for arg in command:
            try:
                str(arg).format(policy_path="", out="")
            except (KeyError, IndexError, ValueError) as e:
                raise PhrvlaError(
                    f"{where}: `eval.command` argument '{arg}': unknown placeholder or stray brace ({e}); the "
                    "placeholders are {policy_path} and {out}, write {{ and }} for literal braces"
                ) from e
        for name, example in EVAL_PLACEHOLDERS.items():  # was: every run scoring one policy, or results never found
            if not any(f"{{{name}}}" in str(a) for a in command):
                raise PhrvlaError(f"{where}: `eval.command` never uses {{{name}}}; it must place {example}")
        others = sorted(set(doc["eval"]) - {"command"})
        if others:  # was: silently ignored
            raise PhrvlaError(
                f"{where}: [eval] has `command` and `{others[0]}`; with a command, its evaluator's options go in "
                "the command itself"
            )


def _seeds(train: dict, where: str) -> list[int]:
    """`seeds = [..]` (or one `seed`), taken out of the [train] options: distinct integers."""
    if "seed" in train and "seeds" in train:
        raise PhrvlaError(f"{where}: [train] has both `seed` and `seeds`; keep `seeds`")
    seeds = train.pop("seeds", [train.pop("seed", 0)])
    good = isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    if not good:
        raise PhrvlaError(f"{where}: `train.seeds` must be a non-empty array of integers, e.g. [0, 1, 2]")
    twice = next((s for s in seeds if seeds.count(s) > 1), None)
    if twice is not None:
        raise PhrvlaError(f"{where}: `train.seeds` lists seed {twice} twice; give each seed once")
    return seeds


def load(path: str | Path) -> Pipeline:
    """Reads and checks a pipeline config (every option against its CLI's parser)."""
    path = Path(path)
    doc = _read(path)
    where = f"pipeline config {path}"
    unknown = sorted(set(doc) - SECTIONS)
    missing = [k for k in ("name", "hardware", "data", "precompute", "train", "runs") if k not in doc]
    if unknown or missing:
        what = f"unknown key '{unknown[0]}'" if unknown else f"missing '{missing[0]}'"
        raise PhrvlaError(f"{where}: {what}; keys are {', '.join(sorted(SECTIONS))}")
    _check_shape(doc, where)
    train = dict(doc["train"])
    seeds = _seeds(train, where)
    p = Pipeline(
        path=path,
        name=doc["name"],
        description=doc.get("description", ""),
        hardware=doc["hardware"],
        output_dir=Path(doc.get("output_dir", f"outputs/{doc['name']}")),
        data=doc["data"],
        precompute=dict(doc["precompute"]),
        train=train,
        runs=[dict(r) for r in doc["runs"]],
        seeds=seeds,
        eval=dict(doc.get("eval", {})),
    )
    p.steps = plan(p)
    return p


def _check_policy_set(fields: object, where: str) -> None:
    """`policy_set` names PHRVLAConfig fields (the dataclass's, no model is built); phrvla-train checks the values."""
    import dataclasses
    import difflib

    from phrvla.policy.configuration_phrvla import PHRVLAConfig

    _expect(fields, dict, f"{where}: `policy_set`", " like { chunk_size = 10 }")
    known = [f.name for f in dataclasses.fields(PHRVLAConfig) if f.init]
    for name in fields:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"did you mean '{close[0]}'?" if close else "see phrvla/policy/configuration_phrvla.py"
            raise PhrvlaError(f"{where}: `policy_set` field '{name}' is not a SmolVLA/PHR config field; {hint}")


def plan(p: Pipeline) -> list[Step]:
    """The commands the config runs, in order, each checked against its CLI."""
    out = p.output_dir
    models = out / "models"
    root = Path(p.data["root"])
    steps = []
    if "record" in p.data:
        argv = [*_options(p.data["record"]), "--out", str(root), "--repo-id", p.data["repo_id"]]
        todo = partial(_record_todo, root, argv, _where(p, "record demonstrations"))
        steps.append(Step("record demonstrations", "phrvla-make-metaworld", argv, todo))
    pre = dict(p.precompute)
    if pre.get("encoder_path") == TINY:
        pre["encoder_path"] = str(models / f"{pre.get('encoder', 'siglip')}-tiny")
    argv = ["--dataset", p.data["repo_id"], "--root", str(root), *_options(pre)]
    name = "precompute targets"
    steps.append(Step(name, "phrvla-precompute", argv, partial(_precompute_todo, argv, _where(p, name))))
    # the dataset where [data] says it is now (the store records where it was when the targets were made)
    data = ["--dataset", p.data["repo_id"], "--root", str(root)]
    held = _store_cameras(p)  # once: every run's target camera is checked against them
    for run in p.runs:
        for seed in p.seeds:
            tag = f"{run['name']}-s{seed}"
            # a run's policy_set adds to [train]'s, field by field (was: replaced it, dropping chunk size and the rest)
            opts = _merged(p.train, {k: v for k, v in run.items() if k != "name"}) | {"seed": seed}
            if opts.get("vlm_path") == TINY:
                opts["vlm_path"] = str(models / "smolvlm-tiny")
            run_dir = out / "runs" / tag
            argv = ["--targets", str(p.store), *data, *_options(opts), "--output-dir", str(run_dir)]
            train = f"train {tag}"
            if "policy_set" in opts:
                _check_policy_set(opts["policy_set"], _where(p, train))
            _check_camera(opts, held, _where(p, train))
            todo = partial(_train_todo, argv, _where(p, train), _episodes_arg(p.precompute))
            steps.append(Step(train, "phrvla-train", argv, todo))
            policy = run_dir / "checkpoints" / "last" / "pretrained_model"
            res = out / "eval" / tag
            if "command" in p.eval:
                cli, *argv = [str(a).format(policy_path=policy, out=res) for a in p.eval["command"]]
                result = res / "eval_info.json"  # written at the very end: a crashed evaluation runs again
            elif p.eval:
                cli, argv = "phrvla-eval", ["--policy-path", str(policy), *_options(p.eval), "--out", str(res)]
                result = res / "results.json"
            else:
                continue
            stamp = res / STAMP
            todo = partial(_eval_todo, result, policy / "config.json", _reader(p), stamp, [cli, *argv])
            steps.append(Step(f"evaluate {tag}", cli, argv, todo, after=train, stamp=stamp))
    plots = out / "plots"
    run_dirs = [str(out / "runs" / f"{r['name']}-s{seed}") for r in p.runs for seed in p.seeds]
    steps.append(Step("plot the store", "phrvla-inspect", [str(p.store), "--plot", str(plots / "store"), "--html",
                                                           str(out / "store-report.html"), *data]))  # fmt: skip
    steps.append(Step("plot training", "phrvla-inspect", [*run_dirs, "--plot", str(plots / "training")]))
    for s in steps:
        if s.cli not in EXTERNAL_EVALUATORS:  # lerobot-eval's options are its own (documented next to the config)
            _check_argv(s.cli, s.argv, _where(p, s.name))
        else:  # found now, not after the first run has trained
            try:
                external_command(s.cli)
            except PhrvlaError as e:
                raise PhrvlaError(f"{_where(p, s.name)}: {e}") from e
    return steps


def external_command(cli: str) -> str:
    """The executable of an external evaluator: on PATH, else beside this Python (a venv's bin/, which `make demo`
    and `.venv/bin/phrvla-pipeline` do not put on PATH)."""
    import sys

    beside = Path(sys.executable).parent / cli
    found = shutil.which(cli) or (str(beside) if os.access(beside, os.X_OK) else None)
    if found is None:
        raise PhrvlaError(f"{cli} is neither on PATH nor in {beside.parent}; install lerobot in this environment")
    return found


def _episodes_arg(precompute: dict) -> str | None:
    """`[precompute] episodes` as phrvla-precompute's --episodes gets it (a list comma-joined, a number as text)."""
    value = precompute.get("episodes")
    return None if value is None else _options({"episodes": value})[1]


def _where(p: Pipeline, step: str) -> str:
    return f"pipeline config {p.path}, step '{step}'"


def _record_todo(root: Path, argv: list[str], where: str) -> list[str] | None:
    """None (done) once the recording is whole: its bookkeeping is written last, and phrvla-make-metaworld renames
    the dataset into place after it. [] otherwise (an interrupted recording is started over). A recording made
    with other settings (tasks, episodes, seed, image size, steps) is refused, not reused."""
    from phrvla.metaworld import SIDECAR  # not .record: no mujoco import for a dry run

    if not (root / SIDECAR).is_file():
        return []
    from phrvla.cli.make_metaworld import build_parser, settings  # no mujoco import: a dry run stays light

    asked = json.loads(json.dumps(settings(build_parser().parse_args(argv))))  # as the sidecar holds them (lists)
    recorded = json.loads((root / SIDECAR).read_text())["config"]
    for key, value in asked.items():
        if recorded.get(key) != value:
            raise PhrvlaError(
                f"{where}: {root} was recorded with {key} {json.dumps(recorded.get(key))}, the config asks for "
                f"{json.dumps(value)}; delete {root} to record it again, or restore the config"
            )
    return None


def _precompute_todo(argv: list[str], where: str) -> list[str] | None:
    """None (done) when the store is complete for the selected episodes and made as `argv` asks; [] runs
    phrvla-precompute, which resumes an incomplete store, or with `overwrite = true` replaces another one."""
    from phrvla.dataset import LeRobotSource
    from phrvla.store import TargetStore, is_store

    args = _parser("phrvla-precompute").build_parser().parse_args(argv)
    if not is_store(args.out) or not (args.root / "meta" / "info.json").is_file():
        return []  # nothing made yet (or the dataset is recorded first)
    store = TargetStore.open(args.out)
    src = LeRobotSource(args.dataset, args.root)
    try:
        why = _store_mismatch(store, src, args)
        episodes = src.select_episodes(args.episodes)
    finally:
        src.close()
    if why and not args.overwrite:
        raise PhrvlaError(
            f"{where}: {args.out} was made with {why}; delete it, or set overwrite = true in [precompute] to replace it"
        )
    if why:
        _REPLACED[str(args.out)] = why  # the runs trained on it are refused before it is replaced
    position = {e.index: i for i, e in enumerate(store.episodes())}
    complete = store.complete()
    return [] if why or not all(complete[position[e.index]] for e in episodes) else None


def _store_mismatch(store, src, args) -> str | None:
    """How the store differs from what phrvla-precompute `args` would make: dataset, cameras, dtype and layout as
    phrvla-precompute judges them, then the encoder's name and weights (a local checkpoint by the sha256 of its
    weight files, a hub one by its id: no encoder is loaded); None when it does not."""
    from phrvla.cli.precompute import config_from_args
    from phrvla.encoders import ENCODERS
    from phrvla.encoders.base import config_sha256, weights_sha256
    from phrvla.precompute import _identity_mismatch, default_cameras

    cfg = config_from_args(args)  # as phrvla-precompute would run
    cameras = src.select_cameras(default_cameras(cfg, src, None if cfg.overwrite else store))  # as it would run
    why = _identity_mismatch(store, src, cameras, cfg)
    enc = store.attrs["encoder"]
    if why or enc["name"] != args.encoder:
        return why or f"encoder {enc['name']}, the config asks for {args.encoder}"
    path = args.encoder_path or ENCODERS[args.encoder].default_checkpoint
    if path in _NOT_BUILT:  # a tiny encoder a dry run has not built: its weights are compared by the real run
        return None
    if Path(path).is_dir() and weights_sha256(Path(path)) != enc["weights_sha256"]:
        return f"other encoder weights (from {enc['checkpoint']}) than those in {path}"
    if Path(path).is_dir() and "config_sha256" in enc and config_sha256(Path(path)) != enc["config_sha256"]:
        return f"other encoder configs (from {enc['checkpoint']}) than those in {path}"
    if not Path(path).is_dir() and path != enc["checkpoint"]:
        return f"encoder weights from {enc['checkpoint']}, the config asks for {path}"
    return None


def _train_todo(argv: list[str], where: str, episodes: str | None = None) -> list[str] | None:
    """None (done) when the run's last checkpoint is at `--steps` with the settings of `argv`; ["--resume"] when it
    is short of `--steps`; [] (a new run) when the run has no checkpoint. Other settings stop the pipeline.
    `episodes`: the precompute step's selection (None: all), complete in the store once that step has run."""
    args = _parser("phrvla-train").build_parser().parse_args(argv)
    from phrvla.resume import last_checkpoint

    last = last_checkpoint(args.output_dir)
    if last is None:  # no run yet, or one whose first save was cut (the trainer starts over); a removed or dangling
        return []  # checkpoints/last beside complete checkpoints is refused by the trainer, with the ln -sfn to fix it
    state = last / "training_state"
    try:
        step, why = _run_mismatch(args, state, episodes)
    except PhrvlaError as e:  # e.g. the dataset it compares the run with is not where [data] says
        raise PhrvlaError(f"{where}: {e}") from e
    except (OSError, ValueError, KeyError) as e:
        raise PhrvlaError(
            f"{where}: the last checkpoint of {args.output_dir} is missing or damaged ({type(e).__name__}); point "
            f"{args.output_dir / 'checkpoints' / 'last'} at an earlier checkpoint, or delete {args.output_dir} to "
            "train it again"
        ) from e
    if why:
        raise PhrvlaError(
            f"{where}: {args.output_dir} was trained with {why}; delete {args.output_dir} to train it again, or "
            "restore the config"
        )
    return None if step == args.steps else ["--resume"]


def _run_mismatch(args, state: Path, episodes: str | None = None) -> tuple[int, str | None]:
    """The step of the checkpoint in `state` and the first setting it was trained with that `args` (phrvla-train's)
    change (None when none): what the trainer records of the run (`RUN_SETTINGS`, the PHR policy config)."""
    from datetime import datetime

    from lerobot.utils.constants import TRAINING_STEP
    from lerobot.utils.train_utils import load_training_step

    from phrvla.cli.train import parse_overrides
    from phrvla.errors import listed
    from phrvla.policy_build import local_path
    from phrvla.resume import PHR_STATE_DIR, RUN_SETTINGS, same_start
    from phrvla.store import TargetStore, is_store
    from phrvla.train import default_target_camera

    step = load_training_step(state)
    if str(args.targets) in _REPLACED:  # the precompute step would replace the targets it trained on
        return step, (
            f"the targets of {args.targets} as it is, which [precompute] overwrite = true replaces (it was made with "
            f"{_REPLACED[str(args.targets)]})"
        )
    recorded = json.loads((state / PHR_STATE_DIR / "config.json").read_text())
    if (state / RUN_SETTINGS).is_file():  # absent from checkpoints older than it
        recorded |= json.loads((state / RUN_SETTINGS).read_text())
    asked = {
        "global_batch": args.batch_size,  # the pipeline trains in one process
        "seed": args.seed,
        "holdout_episodes": args.holdout_episodes,
        "shuffle_targets": args.shuffle_targets,
        "lambda_align": args.lambda_align,
        "target_granularity": args.granularity,
        "target_type": args.target,
        "target_horizon": args.horizon,
        "target_stride": args.stride,
    }
    if args.vlm_path:
        asked["vlm_model_name"] = local_path(args.vlm_path)  # as phrvla-train records it
        if recorded.get("vlm_model_name") == args.vlm_path:  # recorded as given, before session 12
            recorded["vlm_model_name"] = asked["vlm_model_name"]
    if args.camera and args.camera != "multicam":
        asked["target_cameras"] = [args.camera]
    store = TargetStore.open(args.targets) if is_store(args.targets) else None
    if store is not None:
        asked |= {"target_num_patches": store.attrs["num_patches"], "target_dim": store.attrs["dim"]}
        if args.camera == "multicam":
            asked["target_cameras"] = store.cameras
        elif not args.camera:  # the trainer's default, as a run started now would take it
            asked["target_cameras"] = [default_target_camera(store.cameras, warn=False)]
    seen = sorted(
        k for k, f in recorded["input_features"].items()
        if f["type"] == "VISUAL" and not k.startswith("observation.images.empty_camera_")  # SmolVLA's placeholders
    )  # fmt: skip
    if args.policy_cameras:
        asked["policy_cameras"] = sorted(c.strip() for c in args.policy_cameras.split(",") if c.strip())  # as the CLI
        recorded["policy_cameras"] = seen
    elif store is not None:  # without it the policy sees every camera of the dataset
        asked["policy_cameras"], recorded["policy_cameras"] = sorted(_dataset(args, store).cameras), seen
    if store is not None and "train_episodes" in recorded:  # the episodes a run started now would train on
        complete = {e.index for e, done in zip(store.episodes(), store.complete(), strict=True) if done}
        complete |= {e.index for e in _dataset(args, store).select_episodes(episodes)}  # once precompute has run
        used = sorted(recorded["train_episodes"] + recorded["heldout_episodes"])
        if used != sorted(complete):
            return step, (
                f"episodes {listed(used)} of {args.targets}, which holds {listed(sorted(complete))} once complete"
            )
    if "start" in recorded and not same_start(recorded["start"], args):  # --vlm-path / --policy-path
        key, theirs = next((k, v) for k, v in recorded["start"].items() if v is not None)
        given = ("vlm_path", args.vlm_path) if args.vlm_path is not None else ("policy_path", args.policy_path)
        return step, (  # by absolute path, as phrvla-train records it: a copy elsewhere is another start
            f"{key} {theirs}, the config gives {given[0]} {local_path(given[1])} (another directory, even with the "
            "same files: the checkpoint reads its VLM from the one it was built around)"
        )
    asked |= {k: list(v) if isinstance(v, tuple) else v for k, v in parse_overrides(args.policy_set)}  # as JSON
    if args.lambda_align == 0 and recorded.get("lambda_align") == 0:  # no head, no targets read: none of them count
        for key in (*HEAD_ONLY, "shuffle_targets"):
            asked.pop(key, None)
    for key, value in asked.items():
        if key in recorded and recorded[key] != value:
            if key in FROM_STORE:
                return step, f"{key} {recorded[key]}, the targets of {args.targets} have {value} now"
            name = CONFIG_NAMES.get(key, key)  # as the config writes it
            old, new = (_as_written(key, v) for v in (recorded[key], value))
            return step, f"{name} = {old}, the config asks for {name} = {new}"
    if store is not None:  # the rest of the policy config, e.g. a policy_set field removed from the config
        fresh = _new_run_config(args, store, tuple(asked.get("target_cameras", recorded["target_cameras"])))
        ignored = {"device", *(HEAD_ONLY if "target_granularity" not in asked else ())}
        if fresh is not None and fresh["head_width"] is None:  # its VLM's config not readable here: not resolved
            ignored.add("head_width")
        for key, value in (fresh or {}).items():  # the fields the config sets are equal (above)
            if key not in ignored and key in recorded and recorded[key] != value:
                old, new = json.dumps(recorded[key]), json.dumps(value)
                return step, f"{key} = {old}, where a run started with this config gets {key} = {new} (policy_set)"
    if step > args.steps:
        return step, f"{step} steps, the config asks for steps = {args.steps}"
    made = store.attrs.get("created") if store is not None else None  # the store was made (again) then
    if made and datetime.fromisoformat(made).timestamp() > (state / TRAINING_STEP).stat().st_mtime:
        return step, f"the targets of an earlier {args.targets} (made again at {store.attrs['created']})"
    return step, None


def _new_run_config(args, store, cameras: tuple[str, ...]) -> dict | None:
    """The policy config a run started now with phrvla-train `args` would get, as its config.json writes it; None
    where it cannot be told here (a `policy_path` whose config cannot be read: a hub id not cached)."""
    import draccus

    from phrvla.cli.train import config_from_args
    from phrvla.policy_build import as_built, policy_config

    cfg = config_from_args(args, device="cpu")
    quiet = logging.getLogger("phrvla.policy_build")  # its notes are the trainer's, for a run it starts
    level = quiet.level
    quiet.setLevel(logging.WARNING)
    try:
        base = _pretrained_config(cfg.policy_path) if cfg.policy_path is not None else None
        config = policy_config(cfg, store, _dataset(args, store).meta, cameras, base)
        try:
            vlm = _vlm_config(config.vlm_model_name)
        except PhrvlaError:  # not readable here (a hub id not cached): the head width is not compared
            vlm = None
        config = as_built(config, vlm)
    except PhrvlaError:
        return None
    finally:
        quiet.setLevel(level)
    out = io.StringIO()
    with draccus.config_type("json"):
        draccus.dump(config, out)
    return json.loads(out.getvalue())


def _as_written(key: str, value) -> str:
    """A recorded value as the config writes it: target cameras as `camera` takes them (one key, or multicam)."""
    if key == "target_cameras" and isinstance(value, list):
        return json.dumps(value[0]) if len(value) == 1 else f'"multicam" ({", ".join(value)})'
    return json.dumps(value)


@functools.cache
def _pretrained_config(path: str):
    """A `policy_path`'s config, read once per pipeline run (a hub id: one look-up; `run` clears it)."""
    from phrvla.policy_build import pretrained_config

    return pretrained_config(path)


@functools.cache
def _vlm_config(name: str):
    """A VLM's config, read once per pipeline run (a hub id: one look-up; `run` clears it)."""
    from phrvla.policy_build import check_vlm

    return check_vlm(name, "vlm_path")


@functools.cache
def _source(recorded: str, repo_id: str | None, root: str | None):
    """The dataset of a store as phrvla-train opens it (`store_source`; `recorded`: the store's `dataset` attribute
    as JSON), read once per pipeline run (every run and seed compares with it; `run` clears it)."""
    from phrvla.dataset import store_source

    return store_source(json.loads(recorded), repo_id, root)


def _dataset(args, store):
    root = str(args.root) if args.root is not None else None
    return _source(json.dumps(store.attrs["dataset"], sort_keys=True), args.dataset, root)


def _eval_todo(
    result: Path, policy_config: Path, read: Callable[[Path], dict], stamp: Path, command: list[str]
) -> list[str] | None:
    """None (done) when the result is there, reads (`read`: the results step's reader), was written by this
    `command` (its `stamp`, where it has one), and is not older than the checkpoint it evaluates (by modification
    time). So a run trained on, or again, is evaluated again (`Step.after` covers a dry run, before the training),
    and so is one whose result file is malformed (cut short) or whose evaluation settings changed."""
    if not result.is_file():
        return []
    if stamp.is_file():  # results of pipelines before session 12 have none: taken as they are
        try:
            written = json.loads(stamp.read_text())["command"]
        except (OSError, ValueError, KeyError, TypeError):  # cut short
            written = None
        if written != command:
            return []
    try:
        read(result.parent)
    except PhrvlaError:
        return []
    stale = policy_config.is_file() and policy_config.stat().st_mtime > result.stat().st_mtime
    return [] if stale else None


def _vlm_paths(p: Pipeline) -> list:
    """The `vlm_path` each run trains with ([train]'s, or a run's own; None for a `policy_path` run), once each."""
    return list(dict.fromkeys(r.get("vlm_path", p.train.get("vlm_path")) for r in p.runs))


def _tiny_models(p: Pipeline) -> dict[Path, Callable[[Path], object]]:
    """The random-weight models the config asks for (`"tiny"`) and not built yet: path -> builder."""
    from phrvla import tiny

    models, todo = p.output_dir / "models", {}
    if p.precompute.get("encoder_path") == TINY:
        enc = p.precompute.get("encoder", "siglip")
        build = tiny.build_siglip if enc == "siglip" else tiny.build_vjepa2
        todo[models / f"{enc}-tiny"] = lambda where: build(where, **(tiny.DEMO_SIGLIP if enc == "siglip" else {}))
    if TINY in _vlm_paths(p):
        todo[models / "smolvlm-tiny"] = tiny.build_smolvlm
    return {path: build for path, build in todo.items() if not (path / "config.json").is_file()}


def _build_tiny_models(p: Pipeline) -> None:
    for path, build in _tiny_models(p).items():
        log.warning("building %s with RANDOM weights at %s (no hub needed; the outputs say so)", path.name, path)
        _built_whole(path, build)


def _built_whole(path: Path, build: Callable[[Path], object]) -> None:
    """`build(dir)` into a hidden sibling, then renamed to `path`: a build cut short (Ctrl-C) leaves no `path` that
    looks complete, and the next run builds it again (before session 13 it found config.json and went on)."""
    staging = path.with_name(f".{path.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    build(staging)
    shutil.rmtree(path, ignore_errors=True)  # what an older phrvla's cut build left there (no config.json)
    os.replace(staging, path)


def run(p: Pipeline, *, dry_run: bool = False) -> Path | None:
    """Runs every step not done yet (each in-process, through its CLI), then writes the results table."""
    from phrvla.errors import run_cli

    if not dry_run:
        _build_tiny_models(p)
    _NOT_BUILT.clear()  # a dry run builds nothing: a store made with such a model is compared once it is built
    _NOT_BUILT.update(str(path) for path in _tiny_models(p))
    _source.cache_clear()  # read again for this run: a dataset may have been recorded or replaced since
    _pretrained_config.cache_clear()
    _vlm_config.cache_clear()
    _REPLACED.clear()
    for vlm in _vlm_paths(p):  # a VLM no run could load (was: found by the first run, after recording and precompute)
        if vlm is not None and vlm != TINY:
            try:
                _vlm_config(str(vlm))
            except PhrvlaError as e:
                raise PhrvlaError(f"pipeline {p.name}: {e}") from e
    # a store or run the config changed is refused before any step runs: a precompute would extend or replace the
    # store a run trained on, and restoring the config could not undo that (the precompute steps first: they say
    # which stores they replace). The main loop asks each step again: a recording may have changed its answer
    record = next((s for s in p.steps if s.cli == "phrvla-make-metaworld"), None)
    # a dataset to record first: the steps after it are asked once it is there (was: refused, the dataset missing
    # that the recording would make); a dry run cannot ask them
    recording = record is not None and record.todo() is not None
    if not recording:
        for s in p.steps:
            if s.cli in ("phrvla-precompute", "phrvla-train"):
                s.todo()
    ran = set()  # the steps run (or, in a dry run, that would run)
    for s in p.steps:
        unknown = dry_run and recording and s is not record
        extra = [] if unknown else s.todo()
        if extra is None and s.after not in ran:
            print(f"pipeline {p.name}: skip (done): {s.name}")
            continue
        ran.add(s.name)
        argv = [*s.argv, *(extra or [])]
        how = " (or skip: decided once the dataset is recorded)" if unknown else " (resuming)" if extra else ""
        print(f"pipeline {p.name}: {s.name}{how}\n  $ {shlex.join([s.cli, *argv])}", flush=True)
        if dry_run:
            continue
        if s.cli in EXTERNAL_EVALUATORS:
            import subprocess

            try:
                rc = subprocess.run([external_command(s.cli), *argv]).returncode
            except OSError as e:  # was: a traceback (e.g. no lerobot-eval on PATH under `make demo`)
                raise PhrvlaError(f"pipeline {p.name}: step '{s.name}': cannot run {s.cli}: {e}") from e
        else:
            rc = run_cli(s.cli, _parser(s.cli).main, argv, f"re-run phrvla-pipeline {p.path} to resume")
        if rc == 130:  # the step was interrupted (its own line said so): the pipeline is too
            raise KeyboardInterrupt
        if rc != 0:
            raise PhrvlaError(f"pipeline {p.name}: step '{s.name}' failed (exit {rc}); fix it and re-run to resume")
        if s.stamp is not None:
            s.stamp.parent.mkdir(parents=True, exist_ok=True)
            s.stamp.write_text(json.dumps({"command": [s.cli, *s.argv]}) + "\n")
    if not p.eval:
        print(f"pipeline {p.name}: no [eval] in the config: no evaluation and no results table", flush=True)
    if dry_run or not p.eval:
        return None
    return write_results(p)


def _untrained(p: Pipeline) -> list[str]:
    """Which of the run's models are random-weight ones (the store's encoder, the VLM)."""
    from phrvla import is_random_init
    from phrvla.store import TargetStore, is_store

    out = []
    if is_store(p.store) and TargetStore.open(p.store).attrs["encoder"].get("random_init"):
        out.append("the target encoder is")
    for vlm in _vlm_paths(p):
        if vlm and is_random_init(p.output_dir / "models" / "smolvlm-tiny" if vlm == TINY else Path(str(vlm))):
            out.append("the VLM is")
            break
    return out


def _reader(p: Pipeline) -> Callable[[Path], dict]:
    """What reads one run's evaluation: phrvla-eval's results.json, or lerobot-eval's eval_info.json."""
    from phrvla.lerobot_eval import read_eval_info
    from phrvla.metaworld.evaluate import read_results

    if "command" not in p.eval:
        return read_results
    return {"lerobot-eval": read_eval_info}[p.eval["command"][0]]  # plan() admits EXTERNAL_EVALUATORS only


def _how_averaged(p: Pipeline, results: dict[str, dict]) -> list[str]:
    """For lerobot-eval results: where the figures come from and how the average is formed."""
    if "command" not in p.eval:
        return []  # Meta-World: the table as phrvla-eval writes it
    from phrvla.metaworld import TIERS
    from phrvla.metaworld.evaluate import _pct

    pooled = ", ".join(f"{k} {_pct(r['average']['lerobot_overall']['success_rate'])}" for k, r in results.items())
    if results and all(set(r["tiers"]) <= set(TIERS) for r in results.values()):  # read as Meta-World's
        how = (
            "a task is its success over its episodes, a difficulty tier the mean of its tasks, the average the mean "
            "of the tiers (as phrvla-eval forms them)"
        )
    else:
        how = (
            "a suite is its success over all its episodes (lerobot's `per_group` `pc_success`), the average the mean "
            "of the suites, as the paper averages them"
        )
    return [
        f"Success rates from lerobot-eval's `eval_info.json`: {how}. lerobot's own overall figure (all episodes "
        f"pooled): {pooled}.",
        "",
    ]


def write_results(p: Pipeline) -> Path:
    """results.md / results.json: the runs side by side (one column per run and seed) plus mean ± std."""
    from phrvla.metaworld.evaluate import compare_tables

    read = _reader(p)
    results = {f"{r['name']}-s{s}": read(p.output_dir / "eval" / f"{r['name']}-s{s}") for r in p.runs for s in p.seeds}
    summary = {}
    for r in p.runs:
        avgs = [results[f"{r['name']}-s{s}"]["average"]["success_rate"] for s in p.seeds]
        known = None not in avgs  # a run without a success rate (no episode) is not counted as 0 %
        summary[r["name"]] = {
            "mean": statistics.fmean(avgs) if known else None,
            "std": statistics.stdev(avgs) if known and len(avgs) > 1 else None,  # one seed: no spread to tell
            "seeds": p.seeds,
        }
    lines = [
        f"# {p.name}: results",
        "",
        p.description,
        "",
        f"Sized for: {p.hardware}. Config: `{p.path}`.",
        "",
        *(
            f"**WARNING: {w} randomly initialised (built locally for the demo/tests): these success rates say "
            "nothing about PHR-VLA.**\n"
            for w in _untrained(p)
        ),
        "",
        *_how_averaged(p, results),
        compare_tables(results),
        "",
        "| run | average success (mean ± std over seeds) | seeds |",
        "|---|---|---|",
        *(
            f"| {k} | {v['mean']:.3f} ± {v['std']:.3f} | {len(v['seeds'])} |"
            if v["std"] is not None
            else f"| {k} | {v['mean']:.3f} (one seed: no spread) | 1 |"
            if v["mean"] is not None
            else f"| {k} | – (a seed has no success rate) | {len(v['seeds'])} |"
            for k, v in summary.items()
        ),
    ]
    (p.output_dir / "results.json").write_text(json.dumps({"runs": results, "summary": summary}, indent=2))
    out = p.output_dir / "results.md"
    out.write_text("\n".join(lines) + "\n")
    return out
