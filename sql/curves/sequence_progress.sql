-- sequence_progress: one row per (sequence, dataset, episode_id, camera, detector_key, clip_key).
-- How far each episode got through a sub-goal sequence (zsbr.retrieve.sequences wrote its
-- subgoal_spans): count_reached = the sub-goals reached in order before the first one that was
-- not (partial success), progress = count_reached / count_subgoals, is_complete = all reached;
-- last_reached: the name of the last sub-goal reached in order (NULL: none), and its end_step.
CREATE OR REPLACE VIEW sequence_progress AS
WITH episodes AS (
    SELECT
        sequence, dataset, episode_id, camera, detector_key, clip_key,
        count(*) AS count_subgoals,
        coalesce(min(position) FILTER (WHERE NOT reached) - 1, count(*)) AS count_reached,
        any_value(computed_at) AS computed_at
    FROM subgoal_spans
    GROUP BY sequence, dataset, episode_id, camera, detector_key, clip_key
)

SELECT
    episodes.sequence,
    episodes.dataset,
    episodes.episode_id,
    episodes.camera,
    episodes.detector_key,
    episodes.clip_key,
    episodes.count_subgoals,
    episodes.count_reached,
    episodes.count_reached / episodes.count_subgoals AS progress,
    episodes.count_reached = episodes.count_subgoals AS is_complete,
    spans.subgoal AS last_reached,
    spans.end_step AS last_reached_end_step,
    episodes.computed_at
FROM episodes
LEFT JOIN subgoal_spans AS spans
    ON spans.sequence = episodes.sequence AND spans.dataset = episodes.dataset
    AND spans.episode_id = episodes.episode_id AND spans.camera = episodes.camera
    AND spans.detector_key = episodes.detector_key AND spans.clip_key = episodes.clip_key
    AND spans.position = episodes.count_reached;
