"""The training run's configuration: one dataclass per section, validated on construction.

Defaults are robomimic's BC-RNN-GMM for low-dimensional observations (`bc_config.py` with the
`bc_rnn` template): 2-layer LSTM of 400 units, no MLP after it, a 5-mode GMM head with softplus
scales floored at 1e-4 and low-noise evaluation, Adam at 1e-4, batches of 100 sequences of 10.
A config file (TOML or JSON) holds any of the sections; unknown keys are errors. Every run saves
the resolved config as config.json beside its outputs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from zsbr import config as config_files
from zsbr import resources
from zsbr.errors import ZsbrError
from zsbr.flags import option, spelling
from zsbr.storage.atomic import atomic_output
from zsbr.storage.warehouse import check_identifier
from zsbr.train.methods import METHODS, NAMES

DEFAULT_CONFIG_PATH = resources.train_config_path("bc_rnn_gmm")
NEEDED_BY: dict[str, tuple[str, ...]] = {}  # field -> the methods that need it
for _method in METHODS.values():
    if _method.needs:
        NEEDED_BY[_method.needs] = (*NEEDED_BY.get(_method.needs, ()), _method.name)


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ZsbrError(f"train config: {message}")


@dataclass(frozen=True)
class DataConfig:
    # robomimic's low-dim keys; each is a steps column obs_<key> and a robosuite observation <key>.
    # Other sources' keys are named at ingest: LeRobot's observation.state is "state", RLDS's
    # observation/present/xyz is "present_xyz"
    obs_keys: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
    # frames cameras fed to the policy as images (robosuite observation <camera>_image); each needs a
    # frame at every step (ingest obs/<camera>_image: zsbr generate --camera-obs or zsbr render --frames all)
    cameras: tuple[str, ...] = ()
    seq_length: int = 10  # steps per training sequence; ends padded by repeating the last step
    normalize_obs: bool = False  # robomimic's hdf5_normalize_obs; stats travel in the checkpoint
    loss_on_padding: bool = True  # robomimic trains on the repeated end steps too; false masks them out
    max_resident_steps: int = 1_000_000  # steps held in memory at once; more data is streamed in chunks

    def __post_init__(self):
        object.__setattr__(self, "obs_keys", tuple(self.obs_keys))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        _require(len(self.obs_keys) + len(self.cameras) > 0, "data.obs_keys and data.cameras are both empty")
        _require(len(set(self.obs_keys)) == len(self.obs_keys), f"data.obs_keys repeats a key: {self.obs_keys}")
        _require(len(set(self.cameras)) == len(self.cameras), f"data.cameras repeats a camera: {self.cameras}")
        _require(self.seq_length >= 1, f"data.seq_length must be >= 1, got {self.seq_length}")
        _require(self.max_resident_steps >= 1, "data.max_resident_steps must be >= 1")


@dataclass(frozen=True)
class PolicyConfig:
    rnn_type: str = "LSTM"  # LSTM | GRU
    rnn_layers: int = 2
    rnn_hidden: int = 400  # robomimic uses 1000 with image observations
    mlp_dims: tuple[int, ...] = ()  # layers between the RNN and the GMM head (robomimic: none)
    gmm_modes: int = 5
    min_std: float = 1e-4  # added to every mode's scale
    std_activation: str = "softplus"  # softplus | exp
    low_noise_eval: bool = True  # at evaluation every mode's scale is min_std-small (1e-4)
    # image encoder, one per camera (robomimic: ResNet18 conv -> spatial softmax(32) -> linear(64));
    # here a small conv stack, cheaper on a CPU: 3x3 convs of these widths, the first two of stride 2
    conv_channels: tuple[int, ...] = (32, 64, 64)
    keypoints: int = 32  # spatial-softmax keypoints (each an expected x, y)
    image_feature_dim: int = 64  # features per camera, concatenated with the low-dim observations

    def __post_init__(self):
        object.__setattr__(self, "mlp_dims", tuple(self.mlp_dims))
        object.__setattr__(self, "conv_channels", tuple(self.conv_channels))
        _require(
            len(self.conv_channels) > 0 and all(c >= 1 for c in self.conv_channels),
            f"policy.conv_channels must be positive widths: {self.conv_channels}",
        )
        _require(
            self.keypoints >= 1 and self.image_feature_dim >= 1, "policy.keypoints and image_feature_dim must be >= 1"
        )
        _require(self.rnn_type in ("LSTM", "GRU"), f"policy.rnn_type {self.rnn_type!r} is not LSTM or GRU")
        _require(self.rnn_layers >= 1 and self.rnn_hidden >= 1, "policy.rnn_layers and rnn_hidden must be >= 1")
        _require(all(d >= 1 for d in self.mlp_dims), f"policy.mlp_dims must be positive: {self.mlp_dims}")
        _require(self.gmm_modes >= 1, f"policy.gmm_modes must be >= 1, got {self.gmm_modes}")
        _require(self.min_std > 0, f"policy.min_std must be > 0, got {self.min_std}")
        _require(self.std_activation in ("softplus", "exp"), f"policy.std_activation {self.std_activation!r}")


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    weight_decay: float = 0.0  # robomimic's regularization.L2
    batch_size: int = 100
    max_grad_norm: float = 0.0  # 0: no clipping (robomimic's default)

    def __post_init__(self):
        _require(self.lr > 0, f"optim.lr must be > 0, got {self.lr}")
        _require(self.weight_decay >= 0 and self.max_grad_norm >= 0, "optim.weight_decay/max_grad_norm must be >= 0")
        _require(self.batch_size >= 1, f"optim.batch_size must be >= 1, got {self.batch_size}")


@dataclass(frozen=True)
class RunConfig:
    steps: int = 0  # gradient steps to run; 0: bounded by epochs only
    epochs: int = 0  # passes over every sequence start; 0: bounded by steps only
    seed: int = 0
    checkpoint_every_epochs: int = 50  # besides the last checkpoint, always written
    num_threads: int = 0  # torch intra-op threads; 0: torch's default
    device: str = "cpu"

    def __post_init__(self):
        _require(self.steps >= 0 and self.epochs >= 0, "run.steps and run.epochs must be >= 0")
        _require(self.steps > 0 or self.epochs > 0, "bound the run: set run.steps or run.epochs (--steps/--epochs)")
        _require(self.checkpoint_every_epochs >= 1, "run.checkpoint_every_epochs must be >= 1")
        _require(self.num_threads >= 0, "run.num_threads must be >= 0")


@dataclass(frozen=True)
class EvalConfig:
    horizon: int = 400  # environment steps per rollout
    rnn_reset_every: int = 0  # restart the RNN state every N steps (robomimic: rnn.horizon); 0: seq_length

    def __post_init__(self):
        _require(self.horizon >= 1, f"eval.horizon must be >= 1, got {self.horizon}")
        _require(self.rnn_reset_every >= 0, "eval.rnn_reset_every must be >= 0")


@dataclass(frozen=True)
class BehaviorRetrievalConfig:
    """Behavior Retrieval (Du et al. 2023). Defaults are the authors' (MaxDu17/BehaviorRetrieval):
    configs/embedder_VAE_lowdim.json for the VAE, run_weighted_BC.py for retrieval and mixing."""

    latent_dim: int = 14  # algo.vae.latent_dim
    encoder_dims: tuple[int, ...] = (300, 400)  # algo.vae.encoder_layer_dims (ReLU MLP)
    decoder_dims: tuple[int, ...] = (300, 400)  # algo.vae.decoder_layer_dims
    kl_weight: float = 1e-4  # algo.vae.kl_weight (their low-dim embedder, Embedder_VAE_square_lowdim_k0001)
    # gradient steps of the VAE. The authors ran 2000 epochs x 500 steps (1M; hours on a CPU); the
    # loss on a 40-episode can_pick prior has flattened long before this many (see the jobs toml)
    vae_steps: int = 10_000
    vae_batch_size: int = 100  # train.batch_size
    vae_lr: float = 1e-3  # algo.optim_params.VAE.learning_rate.initial (Adam, no decay)
    # a prior pair is retrieved when its similarity -min ||e - e_task|| over the task pairs,
    # min-max normalised over the prior, is >= threshold (run_weighted_BC.py --threshold; 0
    # retrieves everything). Their low-dim Square runs used 0.75 (threshold_075_*), image 0.85
    threshold: float = 0.75
    # share of each batch drawn from the task data, the rest from the retrieved pairs: the
    # authors weld one batch of each (1/2). Here optim.batch_size is the whole batch, so a step
    # sees as many sequences as in the other selections (theirs: twice train.batch_size)
    task_fraction: float = 0.5

    def __post_init__(self):
        object.__setattr__(self, "encoder_dims", tuple(self.encoder_dims))
        object.__setattr__(self, "decoder_dims", tuple(self.decoder_dims))
        _require(self.latent_dim >= 1, f"behavior_retrieval.latent_dim must be >= 1, got {self.latent_dim}")
        _require(
            len(self.encoder_dims) > 0
            and len(self.decoder_dims) > 0
            and all(d >= 1 for d in self.encoder_dims + self.decoder_dims),
            "behavior_retrieval.encoder_dims and decoder_dims must be non-empty lists of positive widths",
        )
        _require(self.kl_weight >= 0, f"behavior_retrieval.kl_weight must be >= 0, got {self.kl_weight}")
        _require(
            self.vae_steps >= 1 and self.vae_batch_size >= 1,
            "behavior_retrieval.vae_steps and vae_batch_size must be >= 1",
        )
        _require(self.vae_lr > 0, f"behavior_retrieval.vae_lr must be > 0, got {self.vae_lr}")
        _require(0 <= self.threshold <= 1, f"behavior_retrieval.threshold must be in [0, 1], got {self.threshold}")
        _require(
            0 < self.task_fraction < 1, f"behavior_retrieval.task_fraction must be in (0, 1), got {self.task_fraction}"
        )

    def task_sequences(self, batch_size: int) -> int:
        """Of a batch of `batch_size` sequences, how many come from the task data (at least one of each kind)."""
        _require(batch_size >= 2, "optim.batch_size must be >= 2 for behavior_retrieval (task and retrieved sequences)")
        return min(max(round(batch_size * self.task_fraction), 1), batch_size - 1)


@dataclass(frozen=True)
class TrainConfig:
    dataset: str = option(help="dataset name given at ingest")
    selection: str = option(choices=NAMES, help="which episodes to train on (zsbr.train.methods)")
    task: str | None = option(None, help="retrieval task (for --selection retrieved, segments, prefixes)")
    task_data: str | None = option(
        None,
        metavar="DATASET",
        help="dataset of expert task demos (for --selection behavior_retrieval; not part of --dataset)",
    )
    data: DataConfig = field(default_factory=DataConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=lambda: RunConfig(steps=200_000))  # robomimic: 2000 epochs x 100 steps
    eval: EvalConfig = field(default_factory=EvalConfig)
    behavior_retrieval: BehaviorRetrievalConfig = field(default_factory=BehaviorRetrievalConfig)

    def __post_init__(self):
        check_identifier(self.dataset, "dataset name")
        _require(self.selection in METHODS, f"selection {self.selection!r} is not one of {NAMES}")
        for name, owners in NEEDED_BY.items():  # what some methods need, the others must leave unset
            flag = spelling(name)
            if METHODS[self.selection].needs == name:
                _require(getattr(self, name) is not None, f"--selection {self.selection} needs {flag}")
            else:
                _require(
                    getattr(self, name) is None,
                    f"{flag} applies to --selection {' | '.join(owners)} only, not {self.selection}",
                )
        if self.task is not None:
            check_identifier(self.task, "task name")
        if self.task_data is not None:
            check_identifier(self.task_data, "task data name")
            _require(
                self.task_data != self.dataset,
                f"--task-data {self.task_data!r} is the prior dataset itself; "
                "the task demos must be a separate dataset",
            )

    @property
    def rnn_reset_every(self) -> int:
        return self.eval.rnn_reset_every or self.data.seq_length

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: Path) -> None:
        with atomic_output(path) as tmp:  # a reader never sees half a file
            tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, spec: dict, source: str = "config") -> TrainConfig:
        return config_files.build(cls, spec, source)

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        return cls.from_dict(config_files.read_file(path), str(path))


def build_config(
    dataset: str,
    selection: str,
    task: str | None = None,
    config_path: Path | None = DEFAULT_CONFIG_PATH,
    steps: int | None = None,
    epochs: int | None = None,
    task_data: str | None = None,
) -> TrainConfig:
    """The config file's sections with the command line's dataset, selection, task (or task data)
    and bounds on top.

    --steps or --epochs given alone replaces the file's bounds (the other becomes unbounded).
    """
    spec = config_files.read_file(config_path) if config_path else {}
    for key in ("dataset", "selection", "task", "task_data"):
        if spec.get(key) is not None:  # a run's saved config.json says null for the ones it lacks
            raise ZsbrError(f"config {config_path}: {key!r} comes from the command line, not the config file")
    spec = {**spec, "dataset": dataset, "selection": selection, "task": task, "task_data": task_data}
    spec = _with_bounds(spec, steps, epochs)
    return TrainConfig.from_dict(spec, str(config_path or "command line"))


OVERRIDABLE = ("data", "policy", "optim", "eval", "behavior_retrieval")  # what with_sections may set


def with_sections(config: TrainConfig, sections: dict, where: str) -> TrainConfig:
    """`config` with the fields `sections` names ({section: {field: value}}) replaced, checked as a
    config file's are; [run] is not among them (a run's bounds and seed come from elsewhere)."""
    unknown = sorted(set(sections) - set(OVERRIDABLE))
    if unknown:
        raise ZsbrError(f"{where}: cannot set {unknown} (sections it may set: {list(OVERRIDABLE)})")
    spec = config.to_dict()
    for name, fields in sections.items():
        if not isinstance(fields, dict):
            raise ZsbrError(f"{where}: [{name}] must be a table of fields, got {fields!r}")
        spec[name] = {**spec[name], **fields}
    return TrainConfig.from_dict(spec, where)


def with_bounds(config: TrainConfig, steps: int | None = None, epochs: int | None = None) -> TrainConfig:
    """`config` with --steps or --epochs in place of its bounds (unchanged when neither is given)."""
    return TrainConfig.from_dict(_with_bounds(config.to_dict(), steps, epochs), "command line")


def _with_bounds(spec: dict, steps: int | None, epochs: int | None) -> dict:
    if steps is None and epochs is None:
        return spec
    return {**spec, "run": {**spec.get("run", {}), "steps": steps or 0, "epochs": epochs or 0}}
