"""Resolve a model name to local files, hash its weights, and build its stable model_key.

A name is a local directory or a hub name. Hub names go through the Hugging Face cache; where
the hub cannot be reached and the cache lacks the model, the user is told how to pass a
directory instead. The model_key (family:name:weights-hash:dtype) is the same wherever the
files are loaded from, and differs whenever the weights or the dtype differ.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.models.tiny import TINY_MARKER


@dataclass(frozen=True)
class Dtype:
    """A dtype the models run in: its torch name, whether it is for GPUs only (embed refuses it on a
    CPU), and how far rounding in it may reorder a frame's candidate boxes, relative to the frame's
    largest score (embed's check of cached ranks)."""

    name: str
    torch_name: str
    gpu_only: bool
    rank_tolerance: float


DTYPES = {  # the one list of model dtypes: adding one is adding a line
    dtype.name: dtype
    for dtype in (
        Dtype("fp32", "float32", gpu_only=False, rank_tolerance=1e-4),
        Dtype("bf16", "bfloat16", gpu_only=False, rank_tolerance=5e-2),
        Dtype("fp16", "float16", gpu_only=True, rank_tolerance=1e-2),  # for GPUs without bf16
    )
}
AUTO = "auto"  # --dtype auto: see choose_dtype
DTYPE_CHOICES = (AUTO, *DTYPES)  # what --dtype takes (embed's; retrieve's adds "cache")
REFERENCE_DTYPE = "fp32"  # the paper's figures; what auto gives on every CPU
DEVICES = ("cpu", "cuda")
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of CPUs that run bf16 fast
_WEIGHT_PATTERNS = ("*.safetensors", "pytorch_model*.bin")
_HUB_PATTERNS = ["*.json", "*.txt", *_WEIGHT_PATTERNS]


@dataclass(frozen=True)
class ModelFiles:
    """A model's local directory and what identifies it."""

    name_or_path: str
    directory: Path
    weights_sha256: str
    is_tiny_random: bool

    def model_type(self, expected: tuple[str, ...]) -> str:
        return model_type(self.directory, self.name_or_path, expected)

    def model_key(self, family: str, dtype: str) -> str:
        name = Path(self.name_or_path.rstrip("/")).name
        return f"{family}:{name}:{self.weights_sha256[:12]}:{dtype}"


def model_type(directory: Path, name: str, expected: tuple[str, ...]) -> str:
    """The model_type (the family) of a model directory's config.json, checked against what the
    caller can load."""
    try:
        found = json.loads((directory / "config.json").read_text()).get("model_type")
    except (OSError, json.JSONDecodeError) as exc:
        raise ZsbrError(f"model {name!r}: unreadable config.json: {exc}") from exc
    if found not in expected:
        raise ZsbrError(f"model {name!r} is a {found!r} model; expected one of {expected}")
    return found


def check_dtype_device(dtype: str, device: str, auto: bool = False, here: bool = True) -> None:
    """`auto`: accept "auto" (not resolved yet); `here`: a cuda device must be visible in this process
    (not so for a driver whose GPUs are on its Ray workers)."""
    choices = DTYPE_CHOICES if auto else tuple(DTYPES)
    if dtype not in choices:
        raise ZsbrError(f"dtype {dtype!r}: expected one of {choices}")
    if device not in DEVICES:
        raise ZsbrError(f"device {device!r}: expected one of {DEVICES}")
    if device == "cuda" and here:
        import torch

        if not torch.cuda.is_available():
            raise ZsbrError("device 'cuda': torch sees no CUDA device here (use --device cpu)")


@dataclass(frozen=True)
class DtypeChoice:
    """A resolved dtype and why it was chosen (embed's summary prints both)."""

    dtype: str
    reason: str

    def __str__(self) -> str:
        return f"{self.dtype} ({self.reason})"


def choose_dtype(dtype: str, device: str) -> DtypeChoice:
    """The dtype to run in: `dtype` as asked, or for "auto" fp32 on every CPU and the GPU's fast
    dtype on a GPU, bf16 (fp16 on one without bf16).

    On a CPU auto never looks at the hardware: one command builds one cache (the same model keys,
    the same boxes) on every host, in fp32, the reference the paper's figures come from. bf16 runs
    2.5-6x faster on CPUs with AMX / AVX512-BF16 (and ~5x slower on others); it is `--dtype bf16`,
    a cache of its own (the dtype is part of the model key). On a GPU auto may differ by GPU: the
    keys still say which dtype each row was made in, so rows never mix.

    Resolve once, before the model key is computed (the key includes the dtype)."""
    check_dtype_device(dtype, device, auto=True, here=False)
    if dtype != AUTO:
        return DtypeChoice(dtype, "as asked")
    if device == "cuda":
        if _cuda_lacks_bf16():
            return DtypeChoice("fp16", "auto: this GPU has no bf16")
        return DtypeChoice("bf16", "auto: on a GPU")
    return DtypeChoice(REFERENCE_DTYPE, "auto: fp32 on every CPU, the reference")


def dtype_note(dtype: str, device: str) -> str:
    """One line on a cache made in `dtype` (a resolved one) on `device`, or "" where there is
    nothing to say: that reduced-precision rows are not the fp32 reference, or that on this CPU
    `--dtype bf16` would be faster (and another cache)."""
    if dtype != REFERENCE_DTYPE:
        return (
            f"{dtype} rows differ from the {REFERENCE_DTYPE} reference (the paper's figures): "
            "a separate model key, not comparable row for row"
        )
    flags = cpu_bf16_flags() if device == "cpu" else []
    if flags:
        return (
            f"this CPU has {' and '.join(flags)}: --dtype bf16 would run faster and builds a different cache "
            "(a separate model key, not comparable row for row)"
        )
    return ""


def cpu_bf16_flags() -> list[str]:
    """Which of CPU_BF16_FLAGS (the instructions that run bf16 fast) this CPU has."""
    flags = cpu_flags()
    return [flag for flag in CPU_BF16_FLAGS if flag in flags]


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        pass
    return set()


def _cuda_lacks_bf16() -> bool:
    """True only for a visible GPU known to lack bf16 (a driver that sees no GPU assumes bf16)."""
    import torch

    if not torch.cuda.is_available():
        return False
    try:
        return not torch.cuda.is_bf16_supported(including_emulation=False)
    except TypeError:  # older torch: no including_emulation
        return not torch.cuda.is_bf16_supported()


def torch_dtype(dtype: str):
    import torch

    return getattr(torch, DTYPES[dtype].torch_name)


def resolve(name_or_path: str) -> ModelFiles:
    """Find the model's files: a local directory as is, a hub name through the HF cache."""
    path = Path(name_or_path).expanduser()
    if path.is_dir():
        directory = path.resolve()
    elif path.exists() or name_or_path.startswith((".", "/", "~")):
        raise ZsbrError(f"model {name_or_path!r}: not a directory with a saved model (config.json, weights)")
    else:
        directory = _hub_snapshot(name_or_path)
    if not (directory / "config.json").is_file():
        raise ZsbrError(f"model {name_or_path!r}: {directory} has no config.json (write one with save_pretrained)")
    return ModelFiles(
        name_or_path=name_or_path,
        directory=directory,
        weights_sha256=_weights_sha256(directory, name_or_path),
        is_tiny_random=(directory / TINY_MARKER).is_file(),
    )


def _hub_snapshot(name: str) -> Path:
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HFValidationError, RepositoryNotFoundError

    try:
        return Path(snapshot_download(name, allow_patterns=_HUB_PATTERNS))
    except HFValidationError as exc:
        raise ZsbrError(f"model {name!r} is neither a local directory nor a valid hub name") from exc
    except RepositoryNotFoundError as exc:
        raise ZsbrError(
            f"model {name!r}: no such (public) model on the Hugging Face hub and no such directory"
        ) from exc
    except OSError as exc:  # connection errors and missing cache entries are both OSErrors here
        raise ZsbrError(
            f"model {name!r}: the Hugging Face hub is unreachable and the model is not in the local cache; "
            "download it where the hub is reachable (save_pretrained) and pass that directory instead, "
            "or run `zsbr models tiny --out DIR` for tiny random test models"
        ) from exc


def _weights_sha256(directory: Path, name: str) -> str:
    files = sorted({f for pattern in _WEIGHT_PATTERNS for f in directory.glob(pattern)})
    if not files:
        raise ZsbrError(f"model {name!r}: no weight files ({', '.join(_WEIGHT_PATTERNS)}) in {directory}")
    return _hash_files(tuple((str(f), *_stat_signature(f)) for f in files))


def _stat_signature(file: Path) -> tuple[int, int, int]:
    stat = file.stat()  # hub snapshots link to blobs: stat follows the link
    return stat.st_ino, stat.st_size, stat.st_mtime_ns


@functools.lru_cache(maxsize=64)
def _hash_files(files: tuple[tuple[str, int, int, int], ...]) -> str:
    """sha256 over the files' names and bytes, once per process for files whose inode, size and
    mtime are unchanged (hashing real weights takes seconds; every load resolves its name)."""
    digest = hashlib.sha256()
    for file, *_ in files:
        digest.update(Path(file).name.encode())
        with open(file, "rb") as handle:
            for chunk in iter(lambda: handle.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()
