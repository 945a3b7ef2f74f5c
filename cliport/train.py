"""Training: ``cliport train`` and :func:`train`.

Iteration-based training with Adam (lr 1e-4, the paper's; ``--lr`` sets another) over the
policy's trainable parameters, the paper's checkpoint steps, exact resume, TensorBoard +
``metrics.jsonl`` logging, optional bf16/fp16 autocast, and data-parallel training over
``torchrun`` processes.

Data sampling is a pure function of ``(seed, step, sample index)``: sample ``j`` of the global
batch at step ``t`` is the dataset's drawn sample ``j`` of pass ``t``
(``cliport.data.sample_rng(seed, t, j)``, the datasets' own rule). Resuming therefore
needs only the step counter, and with ``W`` processes rank ``r`` draws samples
``j = r*B .. r*B+B-1`` of the global batch of ``W*B``, so ``W`` processes at batch ``B`` see
exactly the samples of one process at batch ``W*B``.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Sequence

import torch

from cliport import checkpoint as ckpt
from cliport import memory

# torch.optim imports torch._dynamo (and with it triton) on the first optimizer. Importing triton
# after PyBullet's EGL renderer plugin is loaded crashes the process (a segfault in `import triton`,
# still so with torch 2.14.1 / triton 3.8.0 / pybullet 3.2.7), which happens when demos are
# generated or episodes played before training in one process (ablate, quickstart, tests).
# Importing it here, before any simulator, avoids that.
try:
    import torch._dynamo  # noqa: F401
except Exception:  # pragma: no cover - builds without dynamo
    pass

__all__ = ["SAVE_STEPS", "save_steps_for", "train", "main", "TrainConfig", "TrainResult", "sample_indices"]

#: The original's checkpoint steps (REFERENCE D.2); truncated to the run's length.
SAVE_STEPS = (1000, 2000, 3000, 4000, 5000, 7000, 10000, 20000, 40000, 80000, 120000, 160000,
              200000, 300000, 400000, 500000, 600000, 800000, 1000000, 1200000)
LR = 1e-4


def save_steps_for(steps: int, given: Sequence[int] | None = None) -> list[int]:
    """Checkpoint steps of a run of ``steps`` iterations: the given list (or the paper's),
    truncated to ``steps``, plus ``steps`` itself so the final weights are always saved.
    (A step 0 in ``given``, the untrained policy, is saved by :func:`train` before training.)"""
    base = SAVE_STEPS if given is None else given
    out = sorted({int(s) for s in base if 0 < int(s) <= steps} | {int(steps)})
    return out


def sample_indices(global_batch: int, rank: int = 0, world: int = 1) -> range:
    """This rank's positions in every step's global batch: sample ``j`` of step ``s`` is the
    dataset's drawn sample ``j`` of pass ``s`` (``TrainSampler.step_batch``), so the ranks'
    batches together are the one-process batch of ``global_batch``."""
    per_rank = global_batch // world
    return range(rank * per_rank, (rank + 1) * per_rank)


# ----------------------------------------------------------------------------- distributed


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialized_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device: str | None) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    here = False
    if not dist.is_initialized():
        use_cuda = torch.cuda.is_available() and (device is None or str(device).startswith("cuda"))
        backend = "nccl" if use_cuda else "gloo"
        if use_cuda:
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend, init_method="env://")
        here = True
    return _Dist(rank=rank, world=dist.get_world_size(), local_rank=local_rank, initialized_here=here)


def _allreduce_mean(values: torch.Tensor, world: int) -> torch.Tensor:
    import torch.distributed as dist

    values = values.clone()
    dist.all_reduce(values)
    return values / world


# ----------------------------------------------------------------------------- data


def open_training_data(task: str, n_demos: int, data_dir: str | os.PathLike, seed: int, goal: str):
    """The training sampler of ``cliport.data`` for ``task`` (a task or a multi-task group),
    with the goal kind the policy is conditioned on (``language``, ``image`` or ``none``), after
    every episode it will draw from has been read in full (an ``EpisodeError`` names each damaged one)."""
    from cliport import data

    sampler = data.TrainSampler(task, n_demos=n_demos, root=data_dir, seed=seed, goal=goal)
    # Damaged episodes stop training before step 0, not hours in when one is first drawn.
    sampler.check_episodes()
    return sampler


def check_task(task: str, data_dir: str | os.PathLike) -> None:
    """Raise ``ValueError`` with the close matches unless ``task`` is a multi-task group, a
    simulated task, or has a training dataset under ``data_dir`` (a task of another simulator)."""
    import difflib

    from cliport.data import GROUPS, is_group
    from cliport.data.demos import check_task_name, dataset_dir

    if is_group(task):
        if task not in GROUPS:
            close = difflib.get_close_matches(task, list(GROUPS), n=3)
            hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else f"; known: {sorted(GROUPS)}"
            raise ValueError(f"--task: unknown multi-task group {task!r}{hint}")
        return
    if dataset_dir(data_dir, task, "train").is_dir():
        return
    try:
        check_task_name(task)
    except ValueError as e:
        raise ValueError(f"--task: {e}") from None


def available_memory() -> int | None:
    """Bytes this process can still allocate: ``MemAvailable`` of ``/proc/meminfo``, lowered
    to the room left under a cgroup (container) limit; None where neither can be read."""
    found = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = Path(limit_file).read_text().strip()
            if limit != "max" and int(limit) < 1 << 60:
                found.append(max(0, int(limit) - int(Path(usage_file).read_text().strip())))
            break
        except (OSError, ValueError):
            continue
    return min(found) if found else None


def check_memory(params: Sequence[torch.nn.Parameter], available: int | None = None) -> None:
    """Refuse to start when the gradients and the two Adam moments (three more copies of the
    trainable weights, allocated on the first steps) cannot fit in the available memory; the
    kernel would otherwise kill the process mid-run without a message. Activations come on
    top, so passing this check is necessary, not sufficient (README: Requirements)."""
    need = 3 * sum(p.numel() * p.element_size() for p in params)
    have = available_memory() if available is None else available
    if have is None or have >= need:
        return
    n = sum(p.numel() for p in params)
    raise MemoryError(
        f"not enough memory to train: {n / 1e6:.0f} M trainable parameters need {need / 2**30:.1f} GiB more "
        f"for their gradients and Adam state, and only {have / 2**30:.1f} GiB is available (activations "
        "come on top; see Requirements in README.md). Free memory, use a smaller model, or pass "
        "--no-memory-check to try anyway")


class _Batches:
    """Yields the collated batch of each step, optionally with worker processes."""

    def __init__(self, sampler, global_batch: int, dist_info: _Dist, workers: int):
        self.sampler = sampler
        self.global_batch = global_batch
        self.dist = dist_info
        self.workers = workers

    def get(self, step: int) -> dict:
        return self.sampler.step_batch(step, sample_indices(self.global_batch, self.dist.rank, self.dist.world))

    def iterate(self, first_step: int, last_step: int):
        if self.workers <= 0:
            for step in range(first_step, last_step + 1):
                yield step, self.get(step)
            return
        loader = torch.utils.data.DataLoader(
            _StepDataset(self, first_step, last_step), batch_size=None, shuffle=False,
            num_workers=self.workers, persistent_workers=False, prefetch_factor=2)
        for step, batch in zip(range(first_step, last_step + 1), loader):
            yield step, batch


class _StepDataset(torch.utils.data.Dataset):
    def __init__(self, batches: _Batches, first: int, last: int):
        self.batches, self.first, self.last = batches, first, last

    def __len__(self):
        return self.last - self.first + 1

    def __getitem__(self, i):
        return self.batches.get(self.first + i)


# ----------------------------------------------------------------------------- logging


class _Logger:
    def __init__(self, out: Path, resume_step: int, enabled: bool, tensorboard: bool = True):
        self.enabled = enabled
        self.path = out / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        # Keep only the lines up to the resumed step, so a resumed run has no duplicates.
        kept = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a torn last line from an interrupted run
                if isinstance(rec, dict) and int(rec.get("step", 0)) <= resume_step:
                    kept.append(line)
        ckpt.atomic_write_bytes(self.path, ("".join(k + "\n" for k in kept)).encode())
        self.file = open(self.path, "a")
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # pragma: no cover - tensorboard is an optional extra
                SummaryWriter = None
            if SummaryWriter is not None:
                self.writer = SummaryWriter(str(out / "tensorboard"), purge_step=resume_step + 1)

    def log(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps({"step": step, **values}) + "\n")
        self.file.flush()
        if self.writer is not None:
            for k, v in values.items():
                self.writer.add_scalar(f"train/{k}", v, step)

    def close(self) -> None:
        if not self.enabled:
            return
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        if self.writer is not None:
            self.writer.close()


# ----------------------------------------------------------------------------- training


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    resumed_from: int
    checkpoints: list[int]
    losses: list[dict] = field(default_factory=list)  # the steps run in this call


def _autocast(amp: str | None, device: torch.device):
    """``amp`` as TrainConfig leaves it: None, ``bf16`` or ``fp16``."""
    if amp is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[amp])


def build_policy(spec: dict, seed: int):
    """Create the policy with its initial weights drawn from a generator seeded by ``seed``."""
    import cliport

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cliport.create_policy(spec)


def _resolve_spec(preset: str | dict, overrides: dict | Sequence[str] | None):
    import cliport

    if isinstance(preset, dict):
        return cliport.load_spec(preset, overrides) if overrides else preset
    return cliport.load_spec(preset, overrides)


def _check_run_args(run_dir: Path, args: dict) -> None:
    path = run_dir / "run.json"
    if not path.exists():
        return
    old = ckpt.read_json(path)
    keys = ("task", "n_demos", "batch_size", "seed", "spec", "lr")
    old.setdefault("lr", LR)  # runs recorded before the learning rate could be set used the paper's
    diff = [k for k in keys if old.get(k) != args.get(k)]
    if diff:
        raise ValueError(
            f"{path}: this run folder was started with different settings ({', '.join(diff)}); "
            "use a new --out folder or the same settings to resume")


@dataclass
class TrainConfig:
    """Everything one training run is given; checked when it is made.

    ``batch_size`` is per process; with ``torchrun`` the global batch is ``world * batch_size``.
    ``data_dir`` defaults to the run folder's parent's ``data/``; ``save_steps`` to the paper's
    checkpoint steps truncated to ``steps`` (a 0 among them saves the untrained policy first).
    ``amp``: ``bf16``, ``fp16`` or None (``"none"`` reads as None).
    ``resume_every`` writes a rolling resume checkpoint (``RUN/resume/``, not evaluated) every
    that many steps, so an interrupted run loses at most that much work (None or 0: off).
    ``stop_after`` stops (after checkpointing) at that step, to simulate an interruption.
    ``channels_last`` keeps the convolution weights in channels-last memory format (see
    ``bench/README.md`` for where it is faster); checkpoints are written contiguous either way.
    ``keep_optimizer``: ``last`` keeps the optimizer state (twice the weights' size) only in the
    newest checkpoint, the one a resume starts from; ``all`` keeps it in every checkpoint.
    ``lr`` is Adam's learning rate (the paper's 1e-4 by default); a resume must use the run's own.
    ``memory_check`` refuses to start (``MemoryError``) when the available memory cannot hold
    the gradients and Adam moments on top of the weights.
    ``activation_checkpointing`` (``streams``, ``blocks`` or ``nested``, :mod:`cliport.memory`)
    recomputes the streams' activations in the backward pass instead of keeping them: less
    memory, the same losses and gradients, about a forward pass more time. ``adam_impl`` picks
    Adam's implementation (``for-loop``, ``foreach``, ``fused``; default
    :data:`cliport.memory.DEFAULT_ADAM_IMPL`); ``optimizer_in_backward`` applies Adam to each
    parameter as soon as its gradient is ready and frees that gradient (not with ``amp="fp16"``
    or data-parallel training). All three keep the checkpoint files unchanged.

    The field names are ``cliport train``'s option names (:meth:`from_args`).
    """

    preset: str | dict
    task: str
    demos: int
    steps: int
    out: Path
    batch_size: int = 1
    overrides: dict | Sequence[str] | None = None
    data_dir: Path | None = None
    seed: int = 0
    save_steps: Sequence[int] | None = None
    amp: str | None = None
    workers: int = 0
    device: str | None = None
    progress: bool = True
    log_every: int = 1
    resume_every: int | None = 1000
    stop_after: int | None = None
    channels_last: bool = False
    keep_optimizer: str = "last"
    memory_check: bool = True
    activation_checkpointing: str | None = None
    adam_impl: str | None = None
    optimizer_in_backward: bool = False
    lr: float = LR

    def __post_init__(self):
        self.out = Path(self.out)
        self.data_dir = Path(self.data_dir) if self.data_dir is not None else self.out.parent / "data"
        self.demos, self.steps, self.batch_size, self.seed = int(self.demos), int(self.steps), int(self.batch_size), int(self.seed)
        if self.steps < 1:
            raise ValueError(f"steps must be at least 1, got {self.steps}")
        if self.batch_size < 1:
            raise ValueError(f"batch size must be at least 1, got {self.batch_size}")
        self.lr = float(self.lr)
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr: expected a positive learning rate, got {self.lr!r}")
        if self.amp in ("", "none", "fp32"):
            self.amp = None
        if self.amp not in (None, "bf16", "fp16"):
            raise ValueError(f"amp: expected bf16, fp16 or none, got {self.amp!r}")
        self.resume_every = self.resume_every or None
        self.adam_impl = memory.DEFAULT_ADAM_IMPL if self.adam_impl is None else self.adam_impl
        if self.adam_impl not in memory.ADAM_IMPLS:
            raise ValueError(f"adam_impl: expected one of {', '.join(memory.ADAM_IMPLS)}, got {self.adam_impl!r}")
        if self.activation_checkpointing is not None and self.activation_checkpointing not in memory.CHECKPOINT_LEVELS:
            raise ValueError(f"activation_checkpointing: expected one of {', '.join(memory.CHECKPOINT_LEVELS)} "
                             f"or None, got {self.activation_checkpointing!r}")
        if self.keep_optimizer not in ("last", "all"):
            raise ValueError(f"keep_optimizer: expected 'last' or 'all', got {self.keep_optimizer!r}")

    @classmethod
    def from_args(cls, args) -> TrainConfig:
        """The config of parsed ``cliport train`` options (an ``argparse.Namespace`` whose
        destinations are the field names; others are ignored)."""
        given = vars(args)
        return cls(**{f.name: given[f.name] for f in fields(cls) if f.name in given})

    @property
    def checkpoint_steps(self) -> list[int]:
        return save_steps_for(self.steps, self.save_steps)

    def run_record(self, spec: dict, world: int) -> dict:
        """What ``run.json`` records (a resume must match its task, demos, batch, seed and spec)."""
        return {"preset": self.preset if isinstance(self.preset, str) else None, "task": self.task,
                "n_demos": self.demos, "batch_size": self.batch_size * world, "seed": self.seed, "spec": spec,
                "steps": self.steps, "data_dir": str(self.data_dir.resolve()), "amp": self.amp, "world_size": world,
                "channels_last": bool(self.channels_last), "activation_checkpointing": self.activation_checkpointing,
                "adam_impl": self.adam_impl, "optimizer_in_backward": bool(self.optimizer_in_backward), "lr": self.lr}


@dataclass
class _Trainee:
    """The model a run trains and the state it resumes: what :func:`_build_or_restore` returns."""

    policy: torch.nn.Module
    model: torch.nn.Module  # the policy, or its DistributedDataParallel wrapper
    optimizer: object
    scaler: torch.amp.GradScaler
    resume_step: int


def train(config: TrainConfig | str | dict, *args, sampler=None, **kwargs) -> TrainResult:
    """Train as ``config`` (a :class:`TrainConfig`) says; or ``train(preset, task, demos, steps,
    out, **settings)``, which makes the config of those arguments.

    The run resumes from ``out/checkpoints/last`` if present. ``sampler`` replaces the
    ``cliport.data`` sampler (an object with ``step_batch(step, indices) -> batch dict``, see
    :class:`cliport.data.TrainSampler`). The task, the data and the spec are checked before any
    weight is built or any file written.
    """
    if isinstance(config, TrainConfig):
        if args or kwargs:
            raise TypeError("train(config): the settings belong in the TrainConfig, not beside it")
    else:
        config = TrainConfig(config, *args, **kwargs)
    import cliport

    run_dir, steps = config.out, config.steps
    dist_info = _init_distributed(config.device)
    dev = torch.device(config.device if config.device is not None else
                       f"cuda:{dist_info.local_rank}" if torch.cuda.is_available() else "cpu")
    spec = _resolve_spec(config.preset, config.overrides)
    if config.optimizer_in_backward:
        memory.check_in_backward(amp=config.amp, world=dist_info.world)
    run_args = config.run_record(spec, dist_info.world)
    _check_run_args(run_dir, run_args)

    # Bad input fails here, before any weight exists and before the run folder is written.
    from cliport.specs import naming_source

    with naming_source(config.preset):
        goal_kind = cliport.validate(spec).get("goal", "language")
    latest = ckpt.latest_for_resume(run_dir)
    if sampler is None and (latest is None or latest[0] < steps):  # the data of the steps still to run
        check_task(config.task, config.data_dir)
        sampler = open_training_data(config.task, config.demos, config.data_dir, config.seed, goal_kind)

    existing = ckpt.list_checkpoints(run_dir)
    trainee = _build_or_restore(config, spec, latest, dev, dist_info)
    if dist_info.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        ckpt.atomic_write_json(run_dir / "run.json", run_args)
    result = TrainResult(run_dir=run_dir, steps=steps, resumed_from=trainee.resume_step,
                         checkpoints=[s for s, _ in existing])

    def save(step: int, kind: str = "checkpoints"):
        _save(run_dir, step, trainee.policy, trainee.optimizer, trainee.scaler, dev, dist_info, config.amp, kind=kind,
              keep_optimizer=config.keep_optimizer)

    if 0 in (config.save_steps or ()) and latest is None:
        # Step 0 asked for: the untrained policy, saved before any update (a learning curve's floor).
        save(0)
        result.checkpoints.append(0)
    if trainee.resume_step >= steps:
        return result

    checkpoint_steps = config.checkpoint_steps
    batches = _Batches(sampler, config.batch_size * dist_info.world, dist_info, config.workers)
    logger = _Logger(run_dir, trainee.resume_step, enabled=dist_info.main)
    last_step = steps if config.stop_after is None else min(steps, config.stop_after)
    bar = None
    if config.progress and dist_info.main:
        from tqdm import tqdm

        bar = tqdm(total=steps, initial=trainee.resume_step, desc=f"train {config.task}", unit="it", dynamic_ncols=True)
    try:
        for step, batch in batches.iterate(trainee.resume_step + 1, last_step):
            record = _train_step(trainee, batch, step, config, dev, dist_info)
            result.losses.append({"step": step, **record})
            if step % config.log_every == 0 or step in checkpoint_steps:
                logger.log(step, {**record, "lr": config.lr})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(pick=f"{record['pick']:.4g}", place=f"{record['place']:.4g}")  # mean losses are ~1e-4
            if step in checkpoint_steps:
                save(step)
                result.checkpoints.append(step)
            elif (config.resume_every and step % config.resume_every == 0) or (config.stop_after is not None
                                                                               and step == last_step):
                save(step, kind="resume")
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        if dist_info.initialized_here:
            import torch.distributed as dist

            dist.barrier()
            dist.destroy_process_group()
    return result


def _build_or_restore(config: TrainConfig, spec: dict, latest, dev: torch.device, dist_info: _Dist) -> _Trainee:
    """The policy (new, from ``config.seed``, or the newest checkpoint's), on ``dev`` in training
    mode, its optimizer and gradient scaler, and the torch generator as the run left it."""
    import cliport

    state = None
    if latest is not None:
        resume_step, folder = latest
        loaded = ckpt.load_training_state(folder)
        policy = cliport.load(folder)
        state = loaded["state"]
    else:
        resume_step = 0
        policy = build_policy(spec, config.seed)
    policy.to(dev)
    if dev.type == "cpu":
        # Denormal floats (below 1.2e-38) make CPU arithmetic up to ~100x slower. Once the
        # heatmaps sharpen, the softmax over 1.8M place logits underflows into them and the
        # backward passes slowed from 3.7 to 23 s per step; flushing them to zero changes nothing
        # a float32 or bf16 loss can show. (Process-wide, like torch.set_num_threads.)
        torch.set_flush_denormal(True)
    if config.channels_last:
        policy.to(memory_format=torch.channels_last)
    policy.train()
    if config.activation_checkpointing is not None:
        memory.apply_activation_checkpointing(policy, config.activation_checkpointing)
    params = list(policy.trainable_parameters())
    model = policy
    if dist_info.enabled:
        from torch.nn.parallel import DistributedDataParallel

        # Gradients are averaged over ranks by DDP's reducer (the policy's forward is its loss).
        # Frozen encoders hold no trainable parameter, and every trainable one gets a gradient
        # in each step, so the default static reduction applies.
        model = DistributedDataParallel(policy, device_ids=[dev.index] if dev.type == "cuda" else None)
    if config.memory_check and dev.type == "cpu":
        check_memory(params)
    # The original keeps one Adam for the attention (pick) parameters and one for the transport
    # (place) parameters. Adam is per-parameter, and the two sets are disjoint, so a single Adam
    # over both equals the pair exactly.
    if config.optimizer_in_backward:
        optimizer = memory.OptimizerInBackward(params, config.lr, config.adam_impl)
    else:
        optimizer = memory.make_adam(params, config.lr, config.adam_impl)
    if state is not None:
        try:
            if config.optimizer_in_backward:
                optimizer.load_state_dict(loaded["optimizer"])
            else:  # the saved flags (foreach, fused) give way to this run's choice
                memory.load_adam_state(optimizer, loaded["optimizer"], config.adam_impl)
        except (ValueError, KeyError, RuntimeError) as e:
            raise ckpt.CheckpointError(f"{folder / 'optimizer.json'}: does not match the policy ({e})") from None
        torch.set_rng_state(ckpt.torch_rng_from_json(state["rng"]["torch"]))
        if torch.cuda.is_available() and state["rng"].get("cuda") is not None and dev.type == "cuda":
            torch.cuda.set_rng_state(ckpt.torch_rng_from_json(state["rng"]["cuda"]), dev)
    else:
        torch.manual_seed(config.seed + 1_000_003 * dist_info.rank)
    scaler = torch.amp.GradScaler(dev.type, enabled=(config.amp == "fp16"))
    if state is not None and state.get("grad_scaler") and config.amp == "fp16":
        scaler.load_state_dict(state["grad_scaler"])
    return _Trainee(policy, model, optimizer, scaler, resume_step)


def _train_step(trainee: _Trainee, batch: dict, step: int, config: TrainConfig, dev: torch.device,
                dist_info: _Dist) -> dict[str, float]:
    """One update on ``batch``; returns the step's losses (averaged over ranks)."""
    with _autocast(config.amp, dev):
        losses = trainee.model(batch)
    total = losses["total"]
    if not torch.isfinite(total.detach()):
        raise FloatingPointError(f"step {step}: the loss is {total.item()} (pick "
                                 f"{losses['pick'].item()}, place {losses['place'].item()})")
    trainee.scaler.scale(total.float()).backward()  # with optimizer_in_backward, this also steps
    if not config.optimizer_in_backward:
        trainee.scaler.step(trainee.optimizer)
        trainee.scaler.update()
    # Free the gradients as soon as they are applied, not at the next backward: the next forward
    # pass then runs without a weights-sized block of stale gradients.
    trainee.optimizer.zero_grad(set_to_none=True)
    values = torch.stack([losses["pick"].detach().float(), losses["place"].detach().float(), total.detach().float()])
    if dist_info.enabled:
        values = _allreduce_mean(values, dist_info.world)
    return {"pick": float(values[0]), "place": float(values[1]), "total": float(values[2])}


def _save(run_dir, step, policy, optimizer, scaler, dev, dist_info, amp, kind="checkpoints", keep_optimizer="last"):
    if dist_info.enabled:
        import torch.distributed as dist

        dist.barrier()
    if dist_info.main:
        rng = {"torch": ckpt.torch_rng_to_json(torch.get_rng_state()),
               "cuda": ckpt.torch_rng_to_json(torch.cuda.get_rng_state(dev)) if dev.type == "cuda" else None,
               "sampler": {"kind": "stateless", "rule": "numpy.random.default_rng([seed, step, index])",
                           "next_step": step + 1}}
        state = {"rng": rng, "grad_scaler": scaler.state_dict() if amp == "fp16" else None}
        ckpt.save_checkpoint(run_dir, step, policy, optimizer, state, kind=kind, keep_optimizer=keep_optimizer)
    if dist_info.enabled:
        import torch.distributed as dist

        dist.barrier()


# ----------------------------------------------------------------------------- command line


# The parser lives in a module without torch, so `cliport train --help` answers at once.
from cliport.train_args import build_parser  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.low_memory:
        from cliport.allocator import return_freed_memory

        return_freed_memory()
        args.activation_checkpointing = args.activation_checkpointing or "nested"
        args.optimizer_in_backward = True
    from cliport.data.episode import EpisodeError
    from cliport.registry import SpecError

    try:
        res = train(TrainConfig.from_args(args))
    except (SpecError, EpisodeError, ckpt.CheckpointError, FileNotFoundError, ValueError, FloatingPointError) as e:
        print(f"cliport train: error: {e}", file=sys.stderr)
        return 1
    except (MemoryError, torch.OutOfMemoryError) as e:
        detail = str(e) or "an allocation failed"
        print(f"cliport train: error: out of memory ({detail}); see Requirements in README.md for the "
              "memory each preset needs", file=sys.stderr)
        return 1
    except RuntimeError as e:
        if "can't allocate memory" not in str(e) and "not enough memory" not in str(e):
            raise
        print(f"cliport train: error: out of memory ({str(e).splitlines()[0]}); see Requirements in "
              "README.md for the memory each preset needs", file=sys.stderr)
        return 1
    if int(os.environ.get("RANK", "0")) == 0:
        if res.resumed_from >= res.steps:
            print(f"{res.run_dir}: already trained for {res.steps} steps")
        else:
            last = res.losses[-1] if res.losses else {}
            print(json.dumps({"run": str(res.run_dir), "steps": res.steps, "resumed_from": res.resumed_from,
                              "checkpoints": res.checkpoints, "last_losses": last}))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
