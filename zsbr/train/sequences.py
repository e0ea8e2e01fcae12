"""Training sequences over the selected episodes, batched and streamed in bounded memory.

As robomimic's SequenceDataset with pad_seq_length=True and no frame stacking: every step of an
episode starts one sequence of seq_length steps (or only the chosen steps, `starts`, as Behavior
Retrieval chooses them); a sequence running past the episode's end is padded by repeating the
last step's observation and action (and the pad mask says which steps are real).

With `spans` (episode -> its (first, last) steps, inclusive: retrieved segments, the oracle's
successful parts) only the steps of a span start sequences, and a span's last step is an end
like an episode's: a sequence never reads a step past it but is padded by repeating it, so a
span shorter than seq_length still trains (one sequence per step of it, the rest padding). The
observation statistics are then those of the spans' steps alone. Episodes are
loaded in chunks of at most max_resident_steps steps; each epoch shuffles the episodes across
chunks and the sequences within a chunk. When everything fits in one chunk it is read once and
kept.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from zsbr.errors import ZsbrError
from zsbr.train.normalize import Moments, ObsNormalizer
from zsbr.train.steps import EpisodeArrays, StepsReader


@dataclass
class Batch:
    obs: np.ndarray  # (B, S, D) float32: the obs keys concatenated in config order
    actions: np.ndarray  # (B, S, A) float32
    mask: np.ndarray  # (B, S) bool: False on padding
    images: dict[str, np.ndarray]  # camera -> (B, S, H, W, 3) uint8


Span = tuple[int, int]  # an episode's steps first..last, inclusive


def check_spans(spans: dict[str, list[Span]], num_steps: dict[str, int]) -> dict[str, list[Span]]:
    """Each selected episode's spans as sorted (first, last) int pairs inside it, none overlapping."""
    checked = {}
    for episode_id, n in num_steps.items():
        found = sorted((int(s), int(e)) for s, e in spans.get(episode_id, ()))
        if not found:
            raise ZsbrError(f"episode {episode_id!r} is selected but has no span to train on")
        for (s, e), (next_s, _) in zip(found, found[1:] + [(n, n)]):
            if not 0 <= s <= e < n or e >= next_s:
                raise ZsbrError(
                    f"episode {episode_id!r}: span {s}..{e} is not inside its {n} steps, or overlaps the next "
                    f"(spans {found})"
                )
        checked[episode_id] = found
    return checked


class Chunk:
    """Episodes laid end to end; `starts` are the rows that start a sequence (every row by default,
    or the chosen steps, or every step of `spans`); `last_row` is the last row a sequence started at
    each row may read (its episode's last, or its span's), beyond which it is padded."""

    def __init__(
        self,
        episodes: list[EpisodeArrays],
        obs_keys: tuple[str, ...],
        normalizer: ObsNormalizer,
        starts: dict[str, np.ndarray] | None = None,
        spans: dict[str, list[Span]] | None = None,
    ):
        self.actions = np.concatenate([e.actions for e in episodes]).astype(np.float32)
        self.obs = np.concatenate(
            [
                np.concatenate([normalizer(k, e.obs[k]) for k in obs_keys] or [e.actions[:, :0]], axis=1)
                for e in episodes
            ]
        ).astype(np.float32)
        self.images = {c: np.concatenate([e.images[c] for e in episodes]) for c in episodes[0].images}
        lengths = np.array([e.num_steps for e in episodes])
        offsets = np.cumsum(lengths) - lengths
        # the last row of each row's episode (or span), for padding
        self.last_row = np.repeat(np.cumsum(lengths) - 1, lengths)
        if spans is not None:
            rows = []
            for o, e in zip(offsets, episodes):
                for first, last in spans[e.episode_id]:
                    rows.append(np.arange(o + first, o + last + 1))
                    self.last_row[o + first : o + last + 1] = o + last
            self.starts = np.concatenate(rows).astype(np.int64)
        elif starts is None:
            self.starts = np.arange(len(self.actions))
        else:
            self.starts = np.concatenate([o + starts[e.episode_id] for o, e in zip(offsets, episodes)]).astype(np.int64)

    def __len__(self) -> int:
        return len(self.actions)

    def batch(self, starts: np.ndarray, seq_length: int) -> Batch:
        wanted = starts[:, None] + np.arange(seq_length)[None, :]
        last = self.last_row[starts][:, None]
        rows = np.minimum(wanted, last)
        return Batch(self.obs[rows], self.actions[rows], wanted <= last, {c: v[rows] for c, v in self.images.items()})


class SequenceDataset:
    """The selected episodes of one dataset as shuffled batches of padded sequences; `starts`
    (episode -> sorted step indices) restricts where sequences start, `spans` (episode -> its
    (first, last) steps) where they start and end."""

    def __init__(
        self,
        reader: StepsReader,
        num_steps: dict[str, int],
        seq_length: int,
        batch_size: int,
        max_resident_steps: int,
        starts: dict[str, list[int]] | None = None,
        spans: dict[str, list[Span]] | None = None,
    ):
        if starts is not None and spans is not None:
            raise ZsbrError("a selection gives sequence starts or spans, not both")
        self.reader = reader
        self.num_steps = dict(num_steps)
        self.starts = None if starts is None else {e: np.asarray(starts[e], dtype=np.int64) for e in self.num_steps}
        self.spans = None if spans is None else check_spans(spans, self.num_steps)
        self.seq_length = seq_length
        self.batch_size = batch_size
        self.max_resident_steps = max_resident_steps
        self.normalizer = ObsNormalizer()
        self._resident: Chunk | None = None
        if reader.cameras:
            reader.check_frames(self.num_steps)
        first = reader.read([next(iter(self.num_steps))], self.num_steps)[0]
        self.obs_dims = {k: first.obs[k].shape[1] for k in reader.obs_keys}
        self.image_shapes = {c: tuple(first.images[c].shape[1:]) for c in reader.cameras}
        self.action_dim = first.actions.shape[1]

    def __repr__(self) -> str:
        return (
            f"SequenceDataset({len(self.num_steps)} episodes, {self.num_samples} sequences of "
            f"{self.seq_length}, batch {self.batch_size}, obs {self.obs_dims}, images {self.image_shapes}, "
            f"action {self.action_dim})"
        )

    def _starts_in(self, episode_id: str) -> int:
        if self.spans is not None:
            return sum(last - first + 1 for first, last in self.spans[episode_id])
        return self.num_steps[episode_id] if self.starts is None else len(self.starts[episode_id])

    @property
    def num_samples(self) -> int:
        return sum(self._starts_in(e) for e in self.num_steps)

    @property
    def batches_per_epoch(self) -> int:
        return sum(-(-sum(self._starts_in(e) for e in c) // self.batch_size) for c in self._plan(list(self.num_steps)))

    def _plan(self, order: list[str]) -> list[list[str]]:
        """Consecutive episodes of `order` grouped into chunks of at most max_resident_steps steps."""
        chunks, current, size = [], [], 0
        for episode_id in order:
            n = self.num_steps[episode_id]
            if current and size + n > self.max_resident_steps:
                chunks.append(current)
                current, size = [], 0
            current.append(episode_id)
            size += n
        return chunks + [current] if current else chunks

    def _chunks(self, order: list[str]) -> Iterator[Chunk]:
        plan = self._plan(order)
        if len(plan) == 1:
            if self._resident is None:
                self._resident = self._load(sorted(plan[0]))
            yield self._resident
            return
        for episode_ids in plan:
            yield self._load(episode_ids)

    def _load(self, episode_ids: list[str]) -> Chunk:
        episodes = self.reader.read(episode_ids, self.num_steps)
        for episode in episodes:
            for camera, shape in self.image_shapes.items():
                if episode.images[camera].shape[1:] != shape:
                    raise ZsbrError(
                        f"{self.reader.dataset}/{episode.episode_id}: camera {camera!r} frames are "
                        f"{episode.images[camera].shape[1:]}, other episodes' {shape}; one image size per camera"
                    )
        return Chunk(episodes, self.reader.obs_keys, self.normalizer, self.starts, self.spans)

    def moments(self) -> dict[str, Moments]:
        """Per obs key, the moments over every selected step (one streamed pass): the steps of the
        selected episodes, or of their spans."""
        merged: dict[str, Moments] = {}
        for episode_ids in self._plan(sorted(self.num_steps)):
            for episode in self.reader.read(episode_ids, self.num_steps, images=False):
                rows = slice(None)
                if self.spans is not None:
                    rows = np.concatenate([np.arange(s, e + 1) for s, e in self.spans[episode.episode_id]])
                for key, values in episode.obs.items():
                    m = Moments.of(values[rows])
                    merged[key] = merged[key].merge(m) if key in merged else m
        return merged

    def fit_normalizer(self, moments: dict[str, Moments] | None = None) -> ObsNormalizer:
        """Normalise observations from here on by the statistics of the selected steps (or `moments`)."""
        self.normalizer = ObsNormalizer.from_moments(moments or self.moments())
        self._resident = None
        return self.normalizer

    def epoch(self, rng: np.random.Generator) -> Iterator[Batch]:
        """One pass over every sequence start, in random order."""
        order = list(self.num_steps)
        rng.shuffle(order)
        for chunk in self._chunks(order):
            starts = chunk.starts[rng.permutation(len(chunk.starts))]
            for i in range(0, len(starts), self.batch_size):
                yield chunk.batch(starts[i : i + self.batch_size], self.seq_length)

    def sample(self, rng: np.random.Generator, count: int) -> Batch:
        """`count` sequences drawn uniformly, with replacement, among every sequence start; the
        data must fit in memory at once (max_resident_steps)."""
        plan = self._plan(sorted(self.num_steps))
        if len(plan) > 1:
            raise ZsbrError(
                f"{self.reader.dataset}: {sum(self.num_steps.values())} steps do not fit in "
                f"data.max_resident_steps ({self.max_resident_steps}) for sampling"
            )
        chunk = next(self._chunks(plan[0]))
        return chunk.batch(chunk.starts[rng.integers(len(chunk.starts), size=count)], self.seq_length)
