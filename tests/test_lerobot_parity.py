"""phrvla's trainer at lambda = 0 against lerobot's own SmolVLA training code path, step by step, on CPU.

lerobot's side makes `lerobot_train.train`'s own calls: `TrainPipelineConfig.validate` (the policy's AdamW and
cosine presets), its `Accelerator`, `set_seed`, `make_dataset`, `make_policy`, `make_pre_post_processors`
(normalisation from the dataset's stats), `make_optimizer_and_scheduler`, `accelerator.prepare` and
`update_policy` (clipping at the config's grad clip norm). Both runs see the same batches (phrvla's (seed, step)
batches of indices, read through lerobot's own dataset and default collate) and the same flow-matching noise and
time: lerobot's SmolVLA draws them from the global RNG (`sample_noise` / `sample_time`), phrvla from (seed, step)
(`step_noise`); those two methods are all that is patched, so that lerobot's run draws phrvla's. Compared per
step: the loss, the grad norm (before clipping) and the learning rate; then the weights after the last step.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest
import torch
from conftest import REPO_ID, TINY_POLICY
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.factory import make_dataset
from lerobot.optim.factory import make_optimizer_and_scheduler
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.scripts.lerobot_train import update_policy
from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
from lerobot.utils.random_utils import set_seed

from phrvla.policy import PHRVLAConfig, PHRVLAPolicy
from phrvla.policy.modeling_phrvla import without_vlm_weights
from phrvla.train import TrainConfig, prepare, step_noise, train_step

STEPS, BATCH, SEED, CLIP = 4, 3, 7, 0.5
SMOLVLA_FIELDS = [f.name for f in fields(SmolVLAConfig) if f.init]
METRICS = ("loss", "grad_norm", "lr")


def _overrides(clip: float) -> tuple:
    """The tiny SmolVLA with a clip norm below its gradient norms (0.5 against 4 to 7) and a schedule as long as
    the run (warm-up, then cosine decay): clipping and each step's learning rate show in the losses."""
    return (*TINY_POLICY, ("optimizer_grad_clip_norm", clip), ("scheduler_decay_steps", STEPS))


def _phrvla(store, out, vlm_dir, clip: float = CLIP, policy_path=None):
    """phrvla's run around the VLM (`--vlm-path`), or from a pretrained SmolVLA (`--policy-path`, its own settings)."""
    start = {"vlm_path": str(vlm_dir), "policy_overrides": _overrides(clip)}
    if policy_path is not None:
        start = {"vlm_path": None, "policy_path": str(policy_path)}
    cfg = TrainConfig(
        targets=store, output_dir=out, lambda_align=0.0, steps=STEPS, batch_size=BATCH, num_workers=0, seed=SEED,
        holdout_episodes=0, progress=False, **start,
    )  # fmt: skip
    run = prepare(cfg)
    batches = list(run.loader.batch_sampler)  # StepBatches: the dataset indices of each step's batch
    history = [train_step(run, batch, step) for step, batch in enumerate(run.loader, start=1)]
    return run.policy, batches, [{k: m[k] for k in METRICS} for m in history]


def _drawn(value: torch.Tensor):
    """A `sample_noise` / `sample_time` that returns `value`, checking it was asked for its shape."""

    def sample(shape, device):
        assert tuple(value.shape) == (tuple(shape) if isinstance(shape, tuple | torch.Size) else (shape,))
        return value.to(device)

    return sample


def _smolvla_config(vlm_dir, clip: float = CLIP) -> SmolVLAConfig:
    # what `lerobot-train --policy.type=smolvla --policy.vlm_model_name=DIR --policy.load_vlm_weights=true
    # --policy.push_to_hub=false ...` builds: lerobot's documented flag to train from the VLM's weights (phrvla's
    # --vlm-path always loads them); push_to_hub, a hub upload, is left out of the comparison
    return SmolVLAConfig(
        vlm_model_name=str(vlm_dir), load_vlm_weights=True, device="cpu", push_to_hub=False,
        **{k: v for k, v in _overrides(clip) if k in SMOLVLA_FIELDS},
    )  # fmt: skip


def _lerobot(dataset_root, vlm_dir, out, batches, fused: bool, clip: float = CLIP, policy_path=None):
    """lerobot_train.train's setup and loop over `batches` of indices; `fused`: AdamW's fused CPU kernel.
    `policy_path`: `lerobot-train --policy.path=DIR` (its config, weights and processors; the dataset's stats)."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    policy_cfg = _smolvla_config(vlm_dir, clip)
    if policy_path is not None:  # as TrainPipelineConfig.validate loads a --policy.path
        policy_cfg = PreTrainedConfig.from_pretrained(policy_path)
        policy_cfg.pretrained_path = Path(policy_path)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=REPO_ID, root=str(dataset_root)), policy=policy_cfg, output_dir=out,
        seed=SEED, batch_size=BATCH, steps=STEPS, num_workers=0,
    )  # fmt: skip
    cfg.validate()
    accelerator = Accelerator(
        step_scheduler_with_optimizer=False,
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        cpu=cfg.policy.device == "cpu",
    )
    set_seed(cfg.seed, accelerator=accelerator)
    dataset = make_dataset(cfg)
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta, rename_map=cfg.rename_map)
    overrides = {}
    if policy_path is not None:  # lerobot_train's: the checkpoint's pipeline, normalised with the dataset's stats
        norm = {"stats": dataset.meta.stats, "norm_map": policy.config.normalization_mapping}
        features = {**policy.config.input_features, **policy.config.output_features}
        overrides["preprocessor_overrides"] = {
            "device_processor": {"device": "cpu"}, "normalizer_processor": {**norm, "features": features},
            "rename_observations_processor": {"rename_map": cfg.rename_map},
        }  # fmt: skip
    preprocessor, _ = make_pre_post_processors(
        policy_cfg=cfg.policy, pretrained_path=cfg.policy.pretrained_path, dataset_stats=dataset.meta.stats,
        **overrides,
    )  # fmt: skip
    optimizer, lr_scheduler = make_optimizer_and_scheduler(cfg, policy)
    if fused:
        for group in optimizer.param_groups:
            group["fused"] = True
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=batches, num_workers=cfg.num_workers)
    policy, optimizer, loader, lr_scheduler = accelerator.prepare(policy, optimizer, loader, lr_scheduler)
    meters = {k: AverageMeter(k) for k in ("loss", "grad_norm", "lr", "update_s", "dataloading_s")}
    tracker = MetricsTracker(cfg.batch_size, dataset.num_frames, dataset.num_episodes, meters, accelerator=accelerator)
    flow = accelerator.unwrap_model(policy).model  # VLAFlowMatching, whose forward draws the noise and time
    history = []
    for step, batch in enumerate(loader, start=1):
        noise, time = step_noise(cfg.seed, step, cfg.batch_size, cfg.policy.chunk_size, cfg.policy.max_action_dim)
        flow.sample_noise, flow.sample_time = _drawn(noise), _drawn(time)
        batch = preprocessor(batch)
        tracker, _ = update_policy(
            tracker, policy, batch, optimizer, cfg.optimizer.grad_clip_norm, accelerator, lr_scheduler=lr_scheduler
        )
        history.append({k: tracker.metrics[k].val for k in METRICS})
    return accelerator.unwrap_model(policy), history


@pytest.fixture(scope="module")
def phrvla_run(tmp_path_factory, siglip_store, vlm_dir):
    torch.backends.cudnn.benchmark = torch.backends.cuda.matmul.allow_tf32 = False
    run = _phrvla(siglip_store, tmp_path_factory.mktemp("phrvla"), vlm_dir)
    # lerobot_train's CUDA settings (cuDNN autotuning, TF32 matmuls), set by phrvla's trainer too
    assert torch.backends.cudnn.benchmark and torch.backends.cuda.matmul.allow_tf32
    return run


def test_lambda_zero_trains_bit_identically_to_lerobots_trainer(tmp_path, phrvla_run, dataset_root, vlm_dir):
    ours, batches, history = phrvla_run
    # with the AdamW kernel phrvla runs on CPU (`build_optimizer`): the same floats, step after step
    theirs, want = _lerobot(dataset_root, vlm_dir, tmp_path / "lerobot", batches, fused=True)
    config = lambda c: {k: getattr(c, k) for k in SMOLVLA_FIELDS if k != "push_to_hub"}  # noqa: E731
    assert config(ours.config) == config(theirs.config)  # features and normalisation modes included
    assert history == want
    state = theirs.state_dict()
    assert ours.state_dict().keys() == state.keys()
    assert all(torch.equal(v, state[k]) for k, v in ours.state_dict().items())
    # what the comparison covers: the loss moved, clipping engaged at every step, the learning rate changed
    assert len({m["loss"] for m in history}) == STEPS
    assert all(m["grad_norm"] > CLIP for m in history)
    assert len({m["lr"] for m in history}) == STEPS


def test_lerobots_own_cpu_adamw_differs_by_float_rounding_only(tmp_path, phrvla_run, dataset_root, vlm_dir):
    # lerobot's unmodified optimizer: AdamW's for-loop kernel on CPU, where phrvla runs the fused one. The first
    # step (no update yet) and every learning rate are identical; an update differs by at most a few float32 ulps
    # (2, measured), which the following steps amplify (4e-5 relative in the loss after 3 updates, measured)
    _, batches, history = phrvla_run
    _, want = _lerobot(dataset_root, vlm_dir, tmp_path / "lerobot", batches, fused=False)
    assert history[0] == want[0]
    assert [m["lr"] for m in history] == [m["lr"] for m in want]
    for k in ("loss", "grad_norm"):
        assert [m[k] for m in history] == pytest.approx([m[k] for m in want], rel=1e-3)


def test_a_grad_clip_norm_of_zero_means_no_clipping_as_in_lerobot(tmp_path, siglip_store, dataset_root, vlm_dir):
    # lerobot's update_policy: a norm > 0 clips, 0 only measures (before session 8, phrvla passed 0 on to
    # clip_grad_norm_, which scaled every gradient to 0: the run did not learn)
    _, batches, history = _phrvla(siglip_store, tmp_path / "phrvla", vlm_dir, clip=0.0)
    _, want = _lerobot(dataset_root, vlm_dir, tmp_path / "lerobot", batches, fused=True, clip=0.0)
    assert history == want


def _dtypes(policy) -> dict:
    return {n: t.dtype for n, t in [*policy.named_parameters(), *policy.named_buffers()]}


@pytest.mark.parametrize("load", [True, False])
@pytest.mark.parametrize("text_dtype", [None, "bfloat16"])
def test_a_policy_built_without_the_vlm_weights_has_lerobots_dtypes(tmp_path, dataset_root, vlm_dir, load, text_dtype):
    import json
    import shutil

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    if text_dtype is not None:  # as SmolVLM2-500M's config.json declares its text model's dtype (the expert's too)
        vlm_dir = shutil.copytree(vlm_dir, tmp_path / "vlm")
        config = json.loads((vlm_dir / "config.json").read_text())
        config["text_config"]["dtype"] = text_dtype
        (vlm_dir / "config.json").write_text(json.dumps(config))
    features = dataset_to_policy_features(LeRobotDatasetMetadata(REPO_ID, root=dataset_root).features)
    io = {"input_features": {k: f for k, f in features.items() if k != "action"}}
    io["output_features"] = {"action": features["action"]}
    smol = SmolVLAConfig(**{**vars(_smolvla_config(vlm_dir)), **io, "load_vlm_weights": load})
    theirs = _dtypes(SmolVLAPolicy(smol))  # lerobot's build, which loads the VLM's weights when `load`
    assert (torch.bfloat16 in theirs.values()) == (load or text_dtype is not None)
    ours = without_vlm_weights(SmolVLAPolicy, smol)
    assert _dtypes(ours) == theirs and ours.config.load_vlm_weights == load
    phr = PHRVLAConfig(**{f.name: getattr(smol, f.name) for f in fields(SmolVLAConfig) if f.init}, lambda_align=0.0)
    assert _dtypes(without_vlm_weights(PHRVLAPolicy, phr)) == theirs


def test_lambda_zero_from_a_pretrained_policy_trains_bit_identically_to_lerobots_trainer(
    tmp_path, siglip_store, dataset_root, vlm_dir
):
    """`phrvla-train --policy-path DIR --lambda 0` against `lerobot-train --policy.path=DIR` (was: phrvla trained
    float32 weights where lerobot's fine-tune of a checkpoint with load_vlm_weights holds bfloat16 ones)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    meta = LeRobotDatasetMetadata(REPO_ID, root=dataset_root)
    features = dataset_to_policy_features(meta.features)
    io = {"input_features": {k: f for k, f in features.items() if k != "action"}}
    io["output_features"] = {"action": features["action"]}
    torch.manual_seed(3)
    # a pretrained SmolVLA as lerobot saves one (smolvla_base's config says load_vlm_weights: true), with the
    # clip norm and schedule of this comparison, and its processors
    base = SmolVLAPolicy(SmolVLAConfig(**{**vars(_smolvla_config(vlm_dir)), **io}))
    base.save_pretrained(tmp_path / "base")
    for processor in make_smolvla_pre_post_processors(base.config, dataset_stats=meta.stats):
        processor.save_pretrained(tmp_path / "base")
    torch.backends.cudnn.benchmark = torch.backends.cuda.matmul.allow_tf32 = False
    ours, batches, history = _phrvla(siglip_store, tmp_path / "phrvla", vlm_dir, policy_path=tmp_path / "base")
    theirs, want = _lerobot(
        dataset_root, vlm_dir, tmp_path / "lerobot", batches, fused=True, policy_path=tmp_path / "base"
    )
    assert _dtypes(ours) == _dtypes(theirs) and torch.bfloat16 in _dtypes(ours).values()
    assert history == want
    state = theirs.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in ours.state_dict().items())
    assert len({m["loss"] for m in history}) == STEPS and all(m["grad_norm"] > CLIP for m in history)


def test_step_noise_draws_from_smolvlas_own_distributions_and_differs_by_step_and_seed():
    """The parity test patches SmolVLA's draws with `step_noise`'s, so it cannot see them differ in distribution:
    compared here with SmolVLA's own `sample_time` and `sample_noise` (100k draws each)."""
    from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

    n = 100_000
    noise, time = step_noise(0, 1, n, 1, 1)
    torch.manual_seed(0)
    theirs_time = VLAFlowMatching.sample_time(None, n, "cpu")
    theirs_noise = VLAFlowMatching.sample_noise(None, (n,), "cpu")
    q = torch.linspace(0.05, 0.95, 19)
    # quantiles of n draws scatter by about 0.003 at these sizes; a Beta(1, 1.5) time would be 0.1-0.2 off
    assert torch.allclose(time.quantile(q), theirs_time.quantile(q), atol=0.01)
    assert torch.allclose(noise.flatten().quantile(q), theirs_noise.quantile(q), atol=0.03)
    assert 0.001 <= time.min() and time.max() <= 1.0
    a, b, c = (step_noise(seed, step, 4, 10, 8) for seed, step in ((0, 1), (0, 2), (1, 1)))
    assert all(not torch.equal(a[k], other[k]) for other in (b, c) for k in (0, 1))  # fresh draws every step
    assert all(torch.equal(x, y) for x, y in zip(a, step_noise(0, 1, 4, 10, 8), strict=True))  # from (seed, step)
