-- task_episode_curves: one row per (task, detector_key, clip_key, dataset, episode_id, camera).
-- A summary of each episode's success curve (task_frame_curves), as of the task's last scoring:
-- count_frames cached frames from first_step_index to last_step_index; count_holding of them
-- where success holds and fraction_holding = count_holding / count_frames (of time, for
-- evenly strided frames); first_success_step / last_success_step: the first and last frame
-- where it holds (NULL: never); holds_at_end: it holds at the last cached frame;
-- peak_step, peak_margin: where the smoothed margin is highest (the earliest such frame);
-- trend: Spearman's rank correlation of the counted frames' margins (value) with time, the
-- value-order correlation of GVL and TOPReward (+1: success grows steadily; NULL with fewer than
-- two counted frames or a constant margin); is_complete: no counted frame lacks its embedding.
CREATE OR REPLACE VIEW task_episode_curves AS
WITH ranked AS (
    SELECT
        curves.*,
        max(smoothed_margin) OVER episode AS peak_margin,
        -- ranks among the counted frames, ties sharing their mean rank (Spearman's convention)
        CASE WHEN value IS NOT NULL THEN
            rank() OVER (PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera, value IS NULL ORDER BY value)
            + (count(*) OVER (PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera, value) - 1) / 2.0
        END AS value_rank,
        CASE WHEN value IS NOT NULL THEN
            row_number() OVER (
                PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera, value IS NULL ORDER BY step_index
            )
        END AS time_rank
    FROM task_frame_curves AS curves
    WINDOW episode AS (PARTITION BY task, detector_key, clip_key, dataset, episode_id, camera)
),

episodes AS (
    SELECT
        task, detector_key, clip_key, dataset, episode_id, camera,
        count(*) AS count_frames,
        min(step_index) AS first_step_index,
        max(step_index) AS last_step_index,
        count(*) FILTER (WHERE holds) AS count_holding,
        min(step_index) FILTER (WHERE holds) AS first_success_step,
        max(step_index) FILTER (WHERE holds) AS last_success_step,
        arg_max(holds, step_index) AS holds_at_end,
        min(step_index) FILTER (WHERE smoothed_margin = peak_margin) AS peak_step,
        max(peak_margin) AS peak_margin,
        count(value) AS count_counted_frames,
        corr(value_rank, time_rank) AS rank_correlation,
        NOT bool_or(is_embed_missing) AS is_complete
    FROM ranked
    GROUP BY task, detector_key, clip_key, dataset, episode_id, camera
)

SELECT
    task,
    detector_key,
    clip_key,
    dataset,
    episode_id,
    camera,
    count_frames,
    first_step_index,
    last_step_index,
    count_counted_frames,
    count_holding,
    count_holding / count_frames AS fraction_holding,
    first_success_step,
    last_success_step,
    holds_at_end,
    peak_step,
    peak_margin,
    CASE WHEN count_counted_frames >= 2 AND NOT isnan(rank_correlation) THEN rank_correlation END AS trend,
    is_complete
FROM episodes;
