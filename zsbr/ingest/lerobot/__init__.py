"""Read LeRobot datasets (format v2.0 / v2.1 per-episode files, v3.0 chunked files), episode by episode.

- meta/info.json gives the version, fps, features and the data / video path templates;
- episodes rows come from the episode metadata (v2.x meta/episodes.jsonl, v3.0 meta/episodes/*.parquet)
  and the task texts (meta/tasks.jsonl or meta/tasks.parquet) that each step's task_index names;
- steps rows come from the data Parquet: `action`, every other numeric feature as obs_<name>
  (`observation.` dropped, dots -> underscores), next.reward / next.done as reward / done;
- frames rows only at the steps --frames selects: image features stored in the Parquet keep
  their bytes; video frames are decoded with PyAV at the step's timestamp (v3.0: plus the episode's
  from_timestamp in the shared MP4) and stored as PNG.
Statistics (stats.json, episodes_stats.jsonl, v3.0's stats/* columns) are not read.

metadata.py  info.json, the tasks and the episode metadata (`EpisodeMeta`)
video.py     `Video`: frames at given times, decoded with PyAV
source.py    `LeRobotSource`: episodes, their steps and frames
"""

from zsbr.ingest.lerobot.source import LeRobotSource

__all__ = ["LeRobotSource"]
