"""The two frame grammars, parsed here once; everything else reads the parsed value.

A frame *selection* says which steps of an episode get a frame: the frames `embed` caches
(`--frames`), `render` draws and `ingest lerobot` decodes.
- last       the last step of each episode (the paper scores the final frame)
- stride:N   every N-th step (0, N, 2N, ...) plus the last, so an aggregation over the latest
             frames still ends on the final one
- all        every step
- steps:I,.. these step indices; negative ones count from the end (-1 = last)

A score *aggregation* says how a task turns the margins of an episode's cached frames into the
episode's one margin (a task's `frame_rule`); it is stored parsed, as the tasks columns
`aggregate` and `last_n`, which the sql/ views read.
- last         the latest cached frame's margin (mean over the latest 1)
- mean_last:N  the mean over the N latest cached frames
- max          the max over all cached frames
"""

from __future__ import annotations

from dataclasses import dataclass

from zsbr.errors import ZsbrError

SELECTIONS = "last, all, stride:N (N >= 1) or steps:I,J,... (integers)"
AGGREGATIONS = "last, max or mean_last:N (N >= 1)"


@dataclass(frozen=True)
class FrameSelection:
    kind: str  # last | stride | all | steps
    stride: int = 0
    steps: tuple[int, ...] = ()

    @classmethod
    def parse(cls, text: str, what: str = "frame selection") -> FrameSelection:
        """`what` names the option in the error (e.g. "--frames")."""
        kind, _, arg = str(text).partition(":")
        if kind in ("last", "all") and not arg:
            return cls(kind)
        try:
            if kind == "stride" and int(arg) >= 1:
                return cls(kind, stride=int(arg))
            if kind == "steps":
                return cls(kind, steps=tuple(dict.fromkeys(int(s) for s in arg.split(","))))
        except ValueError:
            pass
        raise ZsbrError(f"{what} {text!r}: expected a frame selection: {SELECTIONS}")

    def __str__(self) -> str:
        if self.kind == "stride":
            return f"stride:{self.stride}"
        if self.kind == "steps":
            return "steps:" + ",".join(map(str, self.steps))
        return self.kind

    def where(self) -> str:
        """A SQL condition on `step_index` and `last_step` (the episode's last frame on that camera)."""
        if self.kind == "last":
            return "step_index = last_step"
        if self.kind == "all":
            return "true"
        if self.kind == "stride":
            return f"(step_index % {self.stride} = 0 OR step_index = last_step)"
        wanted = ", ".join(str(s) if s >= 0 else f"last_step + 1 - {-s}" for s in self.steps)
        return f"step_index IN ({wanted})"

    def select(self, num_steps: int) -> list[int]:
        """The steps of an episode of `num_steps` steps that `where()` selects, ascending."""
        last = num_steps - 1
        if self.kind == "last":
            return [last]
        if self.kind == "all":
            return list(range(num_steps))
        if self.kind == "stride":
            return sorted({*range(0, num_steps, self.stride), last})
        return sorted({s if s >= 0 else num_steps + s for s in self.steps} & set(range(num_steps)))


@dataclass(frozen=True)
class ScoreAggregation:
    aggregate: str  # mean | max, over the window's margins
    last_n: int | None  # the window: the N latest cached frames; None = all of them

    @classmethod
    def parse(cls, text: str, what: str = "frame rule") -> ScoreAggregation:
        kind, _, arg = str(text).partition(":")
        if kind == "last" and not arg:
            return cls("mean", 1)
        if kind == "max" and not arg:
            return cls("max", None)
        if kind == "mean_last" and arg.isdigit() and int(arg) >= 1:
            return cls("mean", int(arg))
        raise ZsbrError(f"{what} {text!r}: expected a score aggregation: {AGGREGATIONS}")

    def __str__(self) -> str:
        if self.aggregate == "max":
            return "max"
        return "last" if self.last_n == 1 else f"mean_last:{self.last_n}"

    def columns(self) -> dict:
        """The tasks columns the sql/ views read."""
        return {"aggregate": self.aggregate, "last_n": self.last_n}
