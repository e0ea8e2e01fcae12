"""Read RLDS datasets (tfds directories of episodes with nested `steps`), episode by episode.

BC-Z (tfds `bc_z` 0.1.0) is the first-class case; any RLDS dataset with an action and images
ingests through the same generic mapping:
- image features under observation -> frames (the source's encoded bytes, not re-encoded);
- a text feature named *instruction* / *language* -> episodes.instruction;
- observation/episode_success (BC-Z) or a *success* field -> success_label (last step > 0.5);
- other numeric observation tensors -> obs_<path> step columns ('/' becomes '_');
- a dict action -> `action` = its leaves concatenated in sorted key order, plus action_<path>.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from zsbr.errors import ZsbrError
from zsbr.ingest.episode import Episode, FrameBlock

REQUIRED_FILES = ("features.json", "dataset_info.json")
SUCCESS_FIELDS = ("observation/episode_success", "episode_success", "success", "is_success")
STEP_FLAGS = ("is_first", "is_last", "is_terminal", "reward", "discount")


def resolve_version_dir(path: Path) -> Path:
    """Accept the version directory (bc_z/0.1.0) or a dataset directory with one version in it."""
    if all((path / f).is_file() for f in REQUIRED_FILES):
        return path
    versions = (
        [p for p in path.iterdir() if p.is_dir() and all((p / f).is_file() for f in REQUIRED_FILES)]
        if path.is_dir()
        else []
    )
    if len(versions) == 1:
        return versions[0]
    raise ZsbrError(
        f"{path}: not an RLDS/tfds dataset directory (needs {' and '.join(REQUIRED_FILES)}; "
        "pass the version directory, e.g. bc_z/0.1.0)"
    )


def _image_decoders(features) -> dict:
    """Decoders that keep every image's encoded bytes (SkipDecoding) inside steps/."""
    import tensorflow_datasets as tfds

    def walk(feature):
        if isinstance(feature, tfds.features.Image):
            return tfds.decode.SkipDecoding()
        if isinstance(feature, tfds.features.FeaturesDict):
            found = {k: walk(v) for k, v in feature.items()}
            return {k: v for k, v in found.items() if v is not None} or None
        return None

    steps = features["steps"].feature
    return {"steps": walk(steps) or {}}


def _flatten(tree: dict, prefix: str = "") -> dict[str, object]:
    out = {}
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, path + "/"))
        else:
            out[path] = value
    return out


def _column(path: str) -> str:
    return path.replace("/", "_")


def _image_format(data: bytes) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    raise ValueError("an image feature holds neither JPEG nor PNG bytes")


class RldsSource:
    """One split of an RLDS dataset directory."""

    format = "rlds"

    def __init__(self, path: Path, split: str = "train"):
        import tensorflow_datasets as tfds
        from google.protobuf.json_format import Error as JsonFormatError

        self.directory = resolve_version_dir(Path(path))
        try:
            self.builder = tfds.builder_from_directory(str(self.directory))
        # What tfds raises on broken metadata: ValueError (JSON, encoding, unknown feature
        # classes), JsonFormatError (dataset_info.json's protobuf), OSError (unreadable files).
        except (ValueError, OSError, JsonFormatError) as exc:
            raise ZsbrError(f"{self.directory}: cannot open as a tfds dataset ({exc})") from exc
        features = self.builder.info.features
        if "steps" not in features:
            raise ZsbrError(f"{self.directory}: no 'steps' feature: not an RLDS dataset")
        splits = self.builder.info.splits
        if split not in splits:
            raise ZsbrError(f"{self.directory}: no split {split!r} (has {sorted(splits)})")
        self.split = split
        self.num_episodes = splits[split].num_examples
        self.image_paths = self._image_paths(features["steps"].feature)
        self.text_paths = self._text_paths(features["steps"].feature)
        self.skipped: list[str] = []
        self._decoders = _image_decoders(features)

    @staticmethod
    def _image_paths(steps_feature) -> dict[str, tuple]:
        import tensorflow_datasets as tfds

        flat = _flatten(dict(_feature_tree(steps_feature)))
        return {p: f.shape for p, f in flat.items() if isinstance(f, tfds.features.Image)}

    @staticmethod
    def _text_paths(steps_feature) -> list[str]:
        import tensorflow_datasets as tfds

        flat = _flatten(dict(_feature_tree(steps_feature)))
        return [p for p, f in flat.items() if isinstance(f, tfds.features.Text) or getattr(f, "dtype", None) == object]  # noqa: E721 (numpy's dtype('O') equals object, is not it)

    def __len__(self) -> int:
        return self.num_episodes

    def close(self) -> None:
        pass

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes(0, self.num_episodes)

    def parts(self, count: int) -> list[tuple[int, int]]:
        """Ranges of episodes that can be read apart (the Ray engine): one per tfrecord shard."""
        lengths = list(self.builder.info.splits[self.split].shard_lengths) or [self.num_episodes]
        bounds = [0]
        for length in lengths:
            bounds.append(bounds[-1] + length)
        return [(a, b) for a, b in zip(bounds, bounds[1:]) if b > a]

    def episodes(self, start: int, stop: int) -> Iterator[Episode]:
        """Episodes start..stop-1 of the split, in its order (a slice reads only its shards)."""
        for index, episode in enumerate(self._read(start, stop), start):
            yield self._episode(index, episode)

    def _read(self, start: int, stop: int) -> Iterator[dict]:
        """The split's episodes start..stop-1 as numpy trees, tfds reading only: a damaged or
        missing shard is tensorflow's OpError (DataLossError, NotFoundError, ...)."""
        import tensorflow as tf
        import tensorflow_datasets as tfds

        split = self.split if (start, stop) == (0, self.num_episodes) else f"{self.split}[{start}:{stop}]"
        try:
            dataset = self.builder.as_dataset(split=split, decoders=self._decoders, shuffle_files=False)
            yield from tfds.as_numpy(dataset)
        except tf.errors.OpError as exc:
            raise ZsbrError(f"{self.directory}: cannot read split {self.split!r} ({exc})") from exc

    def _episode(self, index: int, episode: dict) -> Episode:
        steps = [_flatten(step) for step in episode["steps"]]
        name = f"{self.split}[{index}]"
        if not steps:
            raise ZsbrError(f"{self.directory}: episode {name} has no steps")
        paths = list(steps[0])
        columns: dict[str, np.ndarray] = {}
        frames: list[FrameBlock] = []
        instruction = None
        action_parts = sorted(p for p in paths if p == "action" or p.startswith("action/"))
        if not action_parts:
            raise ZsbrError(f"{self.directory}: episode {name} has no action")
        for path in paths:
            values = [step[path] for step in steps]
            if path in self.image_paths:
                camera = _column(path.removeprefix("observation/"))
                height, width = self.image_paths[path][:2]
                images = [bytes(v) for v in values]
                try:
                    formats = {_image_format(image) for image in images}
                except ValueError as exc:
                    raise ZsbrError(f"{self.directory}: episode {name}: {path}: {exc}") from exc
                if len(formats) != 1:
                    raise ZsbrError(f"{self.directory}: episode {name}: {path} mixes image formats {sorted(formats)}")
                frames.append(FrameBlock(camera, np.arange(len(images)), images, formats.pop(), height, width))
            elif path in self.text_paths:
                if any(word in path for word in ("instruction", "language")) and instruction is None:
                    instruction = _text(values[0])
                else:
                    self._skip(f"{path}: text field")
            elif path in ("reward", "is_terminal"):
                columns[path] = np.asarray(values)
            elif path in ("is_first", "is_last", "discount"):
                continue  # is_first/is_last are rebuilt from step order; discount is not kept
            elif path.startswith("action"):
                continue
            else:
                array = np.asarray(values)
                if array.dtype.kind not in "biuf":
                    self._skip(f"{path}: dtype {array.dtype}")
                    continue
                columns[f"obs_{_column(path.removeprefix('observation/'))}"] = array.astype(np.float32)
        leaves = [np.asarray([step[p] for step in steps], np.float32).reshape(len(steps), -1) for p in action_parts]
        columns["action"] = np.concatenate(leaves, axis=1)
        if action_parts != ["action"]:
            for path, leaf in zip(action_parts, leaves):
                columns[_column(path)] = leaf
        fields = {"instruction": instruction, "split": self.split, "task": instruction}
        fields.update(self._success(steps))
        if "episode_metadata" in episode:
            fields["meta_episode_metadata"] = json.dumps(_jsonable(episode["episode_metadata"]))
        episode_id = f"{re.sub(r'[^A-Za-z0-9_]+', '_', self.split).strip('_')}_{index:06d}"
        return Episode(source_episode=name, episode_id=episode_id, steps=columns, frames=frames, fields=fields)

    def _success(self, steps: list[dict]) -> dict:
        for path in SUCCESS_FIELDS:
            if path in steps[-1]:
                return {"success_label": bool(np.asarray(steps[-1][path]).item() > 0.5), "label_source": path}
        return {}

    def _skip(self, what: str) -> None:
        if what not in self.skipped:
            self.skipped.append(what)


def _feature_tree(feature):
    """FeaturesDict -> nested dict of leaf features."""
    import tensorflow_datasets as tfds

    for key, value in feature.items():
        yield key, dict(_feature_tree(value)) if isinstance(value, tfds.features.FeaturesDict) else value


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _jsonable(tree):
    if isinstance(tree, dict):
        return {k: _jsonable(v) for k, v in tree.items()}
    if isinstance(tree, bytes):
        return tree.decode(errors="replace")
    if isinstance(tree, np.ndarray):
        return tree.tolist()
    if isinstance(tree, np.generic):
        return tree.item()
    return tree
