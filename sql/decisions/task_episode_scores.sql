-- task_episode_scores: one row per (task, detector_key, clip_key, dataset, episode_id, camera).
-- The decision per episode by the task's score aggregation over its window of cached frames:
-- margin = the mean (aggregate = mean; last_n = 1 is the paper's last frame) or the max
-- (aggregate = max) of the counted frames' margins (all window frames' when none counts, for
-- inspection only); retrieved = some frame counts, no needed embedding is missing, and margin > 0;
-- detected = the object was found in some window frame (both named as in schemas/retrieval_rows.json).
-- is_complete is false where a needed embedding is missing (see task_missing_crops); margin is
-- then NULL: the decision is not guessed.
-- step_index, rank, score, is_whole_image: the episode's latest cached frame (its window's last)
-- and that frame's chosen box, as retrievals records them for `zsbr report`.
CREATE OR REPLACE VIEW task_episode_scores AS
WITH window_frames AS (
    SELECT * FROM task_frame_scores WHERE is_in_window
),

-- Grouped by the scoring's integer scope_id (one per task, models, dataset and camera) and the
-- episode; the scope's key strings join back after: grouping by the strings themselves cost a
-- retrieval as much as the rest of its SQL. A filter on a key still reaches the scan: DuckDB
-- passes the scopes it selects down through the grouping as a filter on scope_id.
episode_frames AS (
    SELECT
        scope_id,
        episode_id,
        count(*) AS count_frames,
        count(*) FILTER (WHERE is_counted) AS count_counted_frames,
        count(*) FILTER (WHERE is_counted AND NOT is_embed_cached) AS count_missing_embeds,
        count(*) FILTER (WHERE is_crop_cached) AS count_frames_crop_cached,
        bool_or(is_detected) AS is_detected,
        min(step_index) AS first_step_index,
        max(step_index) AS last_step_index,
        arg_max(rank, step_index) AS last_rank,
        arg_max(score, step_index) AS last_score,
        arg_max(is_whole_image, step_index) AS last_is_whole_image,
        avg(margin) FILTER (WHERE is_counted) AS mean_counted_margin,
        max(margin) FILTER (WHERE is_counted) AS max_counted_margin,
        avg(margin) AS mean_margin,
        max(margin) AS max_margin
    FROM window_frames
    GROUP BY scope_id, episode_id
),

margins AS (
    SELECT
        scopes.* EXCLUDE (scope_id, computed_at),  -- the scope's keys: task, detector_key, clip_key, dataset, camera
        episode_frames.*,
        task_settings.aggregate,
        task_settings.last_n,
        CASE
            WHEN count_missing_embeds > 0 THEN NULL
            WHEN task_settings.aggregate = 'max' THEN coalesce(max_counted_margin, max_margin)
            ELSE coalesce(mean_counted_margin, mean_margin)
        END AS margin
    FROM episode_frames
    JOIN frame_score_scopes AS scopes USING (scope_id)
    JOIN task_settings USING (task)
)

SELECT
    task,
    detector_key,
    clip_key,
    dataset,
    episode_id,
    camera,
    aggregate,
    last_n,
    count_frames,
    count_counted_frames,
    count_missing_embeds,
    count_frames_crop_cached,
    first_step_index,
    last_step_index,
    is_detected AS detected,
    count_missing_embeds = 0 AS is_complete,
    margin,
    coalesce(count_counted_frames > 0 AND count_missing_embeds = 0 AND margin > 0, false) AS retrieved,
    last_step_index AS step_index,
    last_rank AS rank,
    last_score AS score,
    last_is_whole_image AS is_whole_image
FROM margins;
