-- task_frame_curves: one row per (task, detector_key, clip_key, dataset, episode_id, step_index, camera).
-- A task's success curve: its verdict on every cached frame of an episode, in step order, as of
-- its last scoring (task_frame_scores), smoothed and thresholded by the task's curve settings.
-- position: 0 for the episode's first cached frame, 1 for the next, ...; count_positions: how many.
-- value: the frame's margin where it counts (is_counted), else NULL: an uncounted frame (the
-- object not detected, under the failure rule) adds no margin and success never holds there.
-- smoothed_margin: the mean value over the smooth_frames cached frames centred on this one
-- ((k - 1) / 2 before, k / 2 after, cut at the episode's ends); NULL where none of them counts.
-- holds: success holds here: the frame counts and its smoothed margin > 0 (with smooth_frames = 1,
-- the paper's decision on this one frame).
-- is_on: the state segments are cut from (hysteresis): it turns on at a counted frame whose
-- smoothed margin > enter_margin, off at an uncounted frame or one whose smoothed margin is below
-- exit_margin (or NULL), keeps its state in between, and is off before the first frame.
-- is_embed_missing: the frame counts but the embedding it needs is not cached (value is NULL).
CREATE OR REPLACE VIEW task_frame_curves AS
WITH framed AS (
    SELECT
        scores.task,
        scores.detector_key,
        scores.clip_key,
        scores.dataset,
        scores.episode_id,
        scores.step_index,
        scores.camera,
        scores.score,
        scores.is_detected,
        scores.is_counted,
        scores.is_counted AND NOT scores.is_embed_cached AS is_embed_missing,
        scores.margin,
        CASE WHEN scores.is_counted THEN scores.margin END AS value,
        settings.smooth_frames,
        settings.enter_margin,
        settings.exit_margin
    FROM task_frame_scores AS scores
    JOIN task_settings AS settings USING (task)
),

smoothed AS (
    SELECT
        framed.*,
        row_number() OVER episode - 1 AS position,
        count(*) OVER (PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera) AS count_positions,
        avg(value) OVER (
            episode ROWS BETWEEN (smooth_frames - 1) // 2 PRECEDING AND smooth_frames // 2 FOLLOWING
        ) AS smoothed_margin
    FROM framed
    WINDOW episode AS (PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera ORDER BY step_index)
),

events AS (
    SELECT
        smoothed.*,
        coalesce(is_counted AND smoothed_margin > 0, false) AS holds,
        CASE
            WHEN is_counted AND smoothed_margin > enter_margin THEN true
            WHEN NOT is_counted OR smoothed_margin IS NULL OR smoothed_margin < exit_margin THEN false
        END AS event
    FROM smoothed
)

SELECT
    task,
    detector_key,
    clip_key,
    dataset,
    episode_id,
    step_index,
    camera,
    position,
    count_positions,
    score,
    is_detected,
    is_counted,
    is_embed_missing,
    margin,
    value,
    smoothed_margin,
    holds,
    coalesce(
        last_value(event IGNORE NULLS) OVER (
            PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera
            ORDER BY step_index ROWS UNBOUNDED PRECEDING
        ),
        false
    ) AS is_on
FROM events;
