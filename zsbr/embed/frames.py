"""Which frames of a dataset the embed job caches: `--frames last|stride:N|all|steps:I,J,...`.

- last       the last frame of each episode (the paper scores the final frame)
- stride:N   every N-th step (0, N, 2N, ...) plus the last frame, so `last` rules still work
- all        every frame
- steps:I,.. these step indices; negative ones count from the end (-1 = last)
"""

from __future__ import annotations

from dataclasses import dataclass

from zsbr.errors import ZsbrError

RULES = ("last", "stride", "all", "steps")


@dataclass(frozen=True)
class FrameRule:
    kind: str
    stride: int = 0
    steps: tuple[int, ...] = ()

    @classmethod
    def parse(cls, text: str) -> "FrameRule":
        kind, _, arg = text.partition(":")
        if kind in ("last", "all") and not arg:
            return cls(kind)
        try:
            if kind == "stride":
                rule = cls(kind, stride=int(arg))
                if rule.stride >= 1:
                    return rule
            elif kind == "steps":
                return cls(kind, steps=tuple(dict.fromkeys(int(s) for s in arg.split(","))))
        except ValueError:
            pass
        raise ZsbrError(f"frame rule {text!r}: expected last, all, stride:N (N >= 1) or steps:I,J,... (integers)")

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
        """The steps of an episode of `num_steps` steps that `where()` selects, ascending (ingest
        uses it to decode only these frames)."""
        last = num_steps - 1
        if self.kind == "last":
            return [last]
        if self.kind == "all":
            return list(range(num_steps))
        if self.kind == "stride":
            return sorted({*range(0, num_steps, self.stride), last})
        return sorted({s if s >= 0 else num_steps + s for s in self.steps} & set(range(num_steps)))


def selected_frames_sql(rule: FrameRule) -> str:
    """Frame keys of dataset $dataset on camera $camera that the rule selects."""
    return f"""
        SELECT dataset, episode_id, step_index, camera
        FROM (
            SELECT dataset, episode_id, step_index, camera,
                   max(step_index) OVER (PARTITION BY dataset, episode_id, camera) AS last_step
            FROM frames
            WHERE dataset = $dataset AND camera = $camera
        )
        WHERE {rule.where()}
    """
