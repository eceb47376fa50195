"""One experiment from one declarative TOML config: data, precompute, train, evaluate, results table.

A config (`pipelines/*.toml`) has the sections below; every key of `precompute`, `train`, a
`[[runs]]` entry and `eval` is the long option of the matching CLI (`--batch-size` -> `batch_size`),
checked against that CLI's own parser when the config is loaded, so a config cannot name an
option that does not exist.

    base                                 another config (relative path) this one extends: its sections are
                                         merged key by key, `runs` and `eval` are replaced
    name, description, hardware          what the experiment is and what it is sized for
    [data]       repo_id, root; for Meta-World data not on disk yet: record = {phrvla-make-metaworld options}
    [precompute] phrvla-precompute options (encoder, encoder_path, cameras, ...); skipped when the store is complete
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
"""

from __future__ import annotations

import json
import logging
import statistics
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from phrvla.errors import PhrvlaError

log = logging.getLogger(__name__)
TINY = "tiny"
SECTIONS = {"base", "name", "description", "hardware", "output_dir", "data", "precompute", "train", "runs", "eval"}
EXTERNAL_EVALUATORS = ("lerobot-eval",)  # [eval] command = [...] may run these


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
    skip: Callable[[], bool] = lambda: False  # True when its output is already there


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

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            _parser(cli).build_parser().parse_args(argv)
    except SystemExit as e:
        msg = err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "invalid options"
        raise PhrvlaError(f"{where}: {msg.split(': error: ')[-1]} (an option of {cli})") from e


def _read(path: Path, depth: int = 0) -> dict:
    """The config's TOML, with its `base` chain merged in."""
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise PhrvlaError(f"cannot read pipeline config {path}: {e}") from e
    if "base" not in doc:
        return doc
    if depth > 8:
        raise PhrvlaError(f"pipeline config {path}: `base` chain too deep (a cycle?)")
    base = _read(path.parent / doc.pop("base"), depth + 1)
    for key, value in doc.items():
        merge = isinstance(value, dict) and isinstance(base.get(key), dict) and key != "eval"
        base[key] = {**base[key], **value} if merge else value
    return base


def load(path: str | Path) -> Pipeline:
    """Reads and checks a pipeline config (every option against its CLI's parser)."""
    path = Path(path)
    doc = _read(path)
    unknown = sorted(set(doc) - SECTIONS)
    missing = [k for k in ("name", "hardware", "data", "precompute", "train", "runs") if k not in doc]
    if unknown or missing:
        what = f"unknown key '{unknown[0]}'" if unknown else f"missing '{missing[0]}'"
        raise PhrvlaError(f"pipeline config {path}: {what}; keys are {', '.join(sorted(SECTIONS))}")
    train = dict(doc["train"])
    seeds = train.pop("seeds", [train.pop("seed", 0)])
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
        seeds=list(seeds),
        eval=dict(doc.get("eval", {})),
    )
    if len({r.get("name") for r in p.runs}) != len(p.runs) or any("name" not in r for r in p.runs):
        raise PhrvlaError(f"pipeline config {path}: every [[runs]] entry needs a distinct name")
    p.steps = plan(p)
    return p


def plan(p: Pipeline) -> list[Step]:
    """The commands the config runs, in order, each checked against its CLI."""
    out = p.output_dir
    models = out / "models"
    root = Path(p.data["root"])
    steps = []
    if "record" in p.data:
        argv = [*_options(p.data["record"]), "--out", str(root), "--repo-id", p.data["repo_id"]]
        steps.append(Step("record demonstrations", "phrvla-make-metaworld", argv, lambda: (root / "meta").is_dir()))
    pre = dict(p.precompute)
    if pre.get("encoder_path") == TINY:
        pre["encoder_path"] = str(models / f"{pre.get('encoder', 'siglip')}-tiny")
    argv = ["--dataset", p.data["repo_id"], "--root", str(root), *_options(pre)]
    steps.append(Step("precompute targets", "phrvla-precompute", argv, lambda: _store_done(p)))
    for run in p.runs:
        for seed in p.seeds:
            tag = f"{run['name']}-s{seed}"
            opts = {**p.train, **{k: v for k, v in run.items() if k != "name"}, "seed": seed}
            if opts.get("vlm_path") == TINY:
                opts["vlm_path"] = str(models / "smolvlm-tiny")
            run_dir = out / "runs" / tag
            argv = ["--targets", str(p.store), *_options(opts), "--output-dir", str(run_dir)]
            done = run_dir / "checkpoints" / "last" / "pretrained_model"
            steps.append(Step(f"train {tag}", "phrvla-train", argv, lambda d=done: (d / "config.json").is_file()))
            res = out / "eval" / tag
            if "command" in p.eval:
                cmd = [str(a).format(policy_path=done, out=res) for a in p.eval["command"]]
                info = res / "eval_info.json"  # written at the very end: a crashed evaluation runs again
                steps.append(Step(f"evaluate {tag}", cmd[0], cmd[1:], lambda i=info: i.is_file()))
            elif p.eval:
                argv = ["--policy-path", str(done), *_options(p.eval), "--out", str(res)]
                steps.append(Step(f"evaluate {tag}", "phrvla-eval", argv, lambda r=res: (r / "results.json").is_file()))
    plots = out / "plots"
    run_dirs = [str(out / "runs" / f"{r['name']}-s{seed}") for r in p.runs for seed in p.seeds]
    steps.append(Step("plot the store", "phrvla-inspect", [str(p.store), "--plot", str(plots / "store"),
                                                           "--html", str(out / "store-report.html")]))  # fmt: skip
    steps.append(Step("plot training", "phrvla-inspect", [*run_dirs, "--plot", str(plots / "training")]))
    for s in steps:
        where = f"pipeline config {p.path}, step '{s.name}'"
        if s.cli in EXTERNAL_EVALUATORS:
            continue  # not phrvla's: its options are its own (documented next to the config)
        if s.name.startswith("evaluate") and "command" in p.eval:
            raise PhrvlaError(f"{where}: [eval] command must start with one of {', '.join(EXTERNAL_EVALUATORS)}")
        _check_argv(s.cli, s.argv, where)
    return steps


def _store_done(p: Pipeline) -> bool:
    """The store exists, is complete and was computed from this config's dataset (else precompute runs)."""
    from phrvla.dataset import LeRobotSource
    from phrvla.store import TargetStore, is_store

    if not is_store(p.store):
        return False
    store = TargetStore.open(p.store)
    src = LeRobotSource(p.data["repo_id"], p.data["root"])
    return bool(store.complete().all()) and store.attrs["dataset"]["fingerprint"] == src.fingerprint()


def _build_tiny_models(p: Pipeline) -> None:
    from phrvla import tiny

    models = p.output_dir / "models"
    if p.precompute.get("encoder_path") == TINY:
        enc = p.precompute.get("encoder", "siglip")
        path = models / f"{enc}-tiny"
        if not (path / "config.json").is_file():
            log.warning("building a tiny %s with RANDOM weights at %s (no hub needed; the store says so)", enc, path)
            build = tiny.build_siglip if enc == "siglip" else tiny.build_vjepa2
            build(path, **(tiny.DEMO_SIGLIP if enc == "siglip" else {}))
    if p.train.get("vlm_path") == TINY and not (models / "smolvlm-tiny" / "config.json").is_file():
        log.warning("building a tiny SmolVLM with RANDOM weights at %s (no hub needed)", models / "smolvlm-tiny")
        tiny.build_smolvlm(models / "smolvlm-tiny")


def run(p: Pipeline, *, dry_run: bool = False) -> Path | None:
    """Runs every step not done yet (each in-process, through its CLI), then writes the results table."""
    from phrvla.errors import run_cli

    if not dry_run:
        _build_tiny_models(p)
    for s in p.steps:
        line = " ".join([s.cli, *s.argv])
        if s.skip():
            print(f"pipeline {p.name}: skip (done): {s.name}")
            continue
        print(f"pipeline {p.name}: {s.name}\n  $ {line}", flush=True)
        if dry_run:
            continue
        if s.cli in EXTERNAL_EVALUATORS:
            import subprocess

            rc = subprocess.run([s.cli, *s.argv]).returncode
        else:
            rc = run_cli(s.cli, _parser(s.cli).main, s.argv)
        if rc != 0:
            raise PhrvlaError(f"pipeline {p.name}: step '{s.name}' failed (exit {rc}); fix it and re-run to resume")
    if dry_run or not p.eval:
        return None
    return write_results(p)


def _untrained(p: Pipeline) -> list[str]:
    """Which of the run's models are random-weight ones (the store's encoder, the VLM)."""
    from phrvla import RANDOM_INIT_FLAG
    from phrvla.store import TargetStore, is_store

    out = []
    if is_store(p.store) and TargetStore.open(p.store).attrs["encoder"].get("random_init"):
        out.append("the target encoder is")
    vlm = p.train.get("vlm_path")
    config = (p.output_dir / "models" / "smolvlm-tiny" if vlm == TINY else Path(str(vlm))) / "config.json"
    if vlm and config.is_file() and json.loads(config.read_text()).get(RANDOM_INIT_FLAG):
        out.append("the VLM is")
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
    from phrvla.metaworld.evaluate import _pct

    pooled = ", ".join(f"{k} {_pct(r['average']['lerobot_overall']['success_rate'])}" for k, r in results.items())
    return [
        "Success rates from lerobot-eval's `eval_info.json`: a suite is its success over all its episodes "
        "(lerobot's `per_group` `pc_success`), the average the mean of the suites, as the paper averages them. "
        f"lerobot's own overall figure (all episodes pooled): {pooled}.",
        "",
    ]


def write_results(p: Pipeline) -> Path:
    """results.md / results.json: the runs side by side (one column per run and seed) plus mean ± std."""
    from phrvla.metaworld.evaluate import compare_tables

    read = _reader(p)
    results = {f"{r['name']}-s{s}": read(p.output_dir / "eval" / f"{r['name']}-s{s}") for r in p.runs for s in p.seeds}
    summary = {}
    for r in p.runs:
        avgs = [results[f"{r['name']}-s{s}"]["average"]["success_rate"] or 0.0 for s in p.seeds]
        summary[r["name"]] = {
            "mean": statistics.fmean(avgs),
            "std": statistics.stdev(avgs) if len(avgs) > 1 else 0.0,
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
        *(f"| {k} | {v['mean']:.3f} ± {v['std']:.3f} | {len(v['seeds'])} |" for k, v in summary.items()),
    ]
    (p.output_dir / "results.json").write_text(json.dumps({"runs": results, "summary": summary}, indent=2))
    out = p.output_dir / "results.md"
    out.write_text("\n".join(lines) + "\n")
    return out
