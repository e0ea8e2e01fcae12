-- task_segments: one row per (task, detector_key, clip_key, dataset, episode_id, camera, unit, segment_index).
-- The parts of each complete episode (task_episode_curves.is_complete) that a task's success
-- curve marks, as of its last scoring, in two units:
-- unit = 'segment': each maximal run of cached frames where is_on (task_frame_curves: success
-- holds, with the task's smoothing and hysteresis) that spans at least min_frames frames;
-- unit = 'prefix': the episode from its first cached frame to the start of its first segment
-- (the behaviour up to the first success), none for an episode without a segment.
-- start_step, end_step: the steps of the first and last cached frame (inclusive); score: the mean
-- margin of the segment's counted frames (a prefix: of the segment it ends at); rule: the unit
-- and the curve settings that cut it (zsbr.retrieve.tasks.Task.curve_rule spells it the same).
-- `zsbr retrieve TASK --unit segment|prefix` writes these rows to the segments table.
CREATE OR REPLACE VIEW task_segments AS
WITH framed AS (
    SELECT
        curves.*,
        lag(curves.is_on) OVER (
            PARTITION BY curves.task, curves.detector_key, curves.clip_key, curves.dataset, curves.episode_id,
                curves.camera
            ORDER BY curves.step_index
        ) AS was_on,
        -- task_episode_curves.is_complete, without the ranks that view computes for its trend
        bool_or(curves.is_embed_missing) OVER (
            PARTITION BY curves.task, curves.detector_key, curves.clip_key, curves.dataset, curves.episode_id,
                curves.camera
        ) AS is_incomplete
    FROM task_frame_curves AS curves
),

complete AS (
    SELECT * FROM framed WHERE NOT is_incomplete
),

runs AS (
    SELECT
        complete.*,
        sum(CASE WHEN is_on AND NOT coalesce(was_on, false) THEN 1 ELSE 0 END) OVER (
            PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera
            ORDER BY step_index ROWS UNBOUNDED PRECEDING
        ) AS run
    FROM complete
),

segments AS (
    SELECT
        runs.task, runs.detector_key, runs.clip_key, runs.dataset, runs.episode_id, runs.camera,
        min(runs.step_index) AS start_step,
        max(runs.step_index) AS end_step,
        min(runs.position) AS start_position,
        count(*) AS count_frames,
        avg(runs.value) AS score,
        any_value(settings.min_frames) AS min_frames,
        any_value(
            format(
                'smooth_frames={} enter_margin={} exit_margin={} min_frames={}',
                settings.smooth_frames, settings.enter_margin, settings.exit_margin, settings.min_frames
            )
        ) AS curve_rule
    FROM runs
    JOIN task_settings AS settings USING (task)
    WHERE runs.is_on
    GROUP BY runs.task, runs.detector_key, runs.clip_key, runs.dataset, runs.episode_id, runs.camera, runs.run
),

kept AS (
    SELECT
        segments.*,
        row_number() OVER (
            PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera ORDER BY start_step
        ) - 1 AS segment_index
    FROM segments
    WHERE count_frames >= min_frames
),

episode_starts AS (
    SELECT task, detector_key, clip_key, dataset, episode_id, camera, min(step_index) AS first_step
    FROM complete
    GROUP BY task, detector_key, clip_key, dataset, episode_id, camera
)

SELECT
    task, detector_key, clip_key, dataset, episode_id, camera,
    'segment' AS unit,
    segment_index::INTEGER AS segment_index,
    start_step,
    end_step,
    count_frames::INTEGER AS count_frames,
    score,
    'segment ' || curve_rule AS rule
FROM kept

UNION ALL

SELECT
    kept.task, kept.detector_key, kept.clip_key, kept.dataset, kept.episode_id, kept.camera,
    'prefix' AS unit,
    0 AS segment_index,
    episode_starts.first_step AS start_step,
    kept.start_step AS end_step,
    (kept.start_position + 1)::INTEGER AS count_frames,
    kept.score,
    'prefix ' || kept.curve_rule AS rule
FROM kept
JOIN episode_starts USING (task, detector_key, clip_key, dataset, episode_id, camera)
WHERE kept.segment_index = 0;
