-- task_frame_scores: one row per (task, detector_key, clip_key, dataset, episode_id, step_index, camera).
-- A task's verdict on each cached frame, as of its last scoring (`zsbr retrieve` scores the task
-- over the dataset first: zsbr.retrieve.scoring writes frame_scores, the inner products of the
-- task's prompts with the cached vectors; this view only decides over those scalars).
-- rank, logit, score: the best candidate box for the detection query; score = sigmoid(logit);
-- is_detected = score >= the task's threshold. CLIP's margin = sim_success - sim_failure of the
-- image it scores: the chosen box's crop, or the whole frame for crop = 'whole' and for
-- undetected frames under no_detection_rule = 'whole_image'.
-- is_counted: the frame's margin decides (it was detected, or the task lets the whole image
-- stand in); an uncounted frame is a failure whatever its margin (the paper's rule).
-- is_embed_cached is false where the embedding needed is not in the cache: its margin is NULL.
-- is_in_window: the frame is one of the task's last_n latest cached frames (all where last_n is
-- NULL), whose margins its score aggregation combines; recency = 0 for the latest (frame_scores
-- carries it: ranking each episode's frames here, by the keys' strings, was a retrieval's costliest
-- step).
-- computed_at: when the scores were computed (a later embed or fill shows after the next scoring);
-- scope_id: that scoring's frame_score_scopes row, which stands for the first four keys and camera.
CREATE OR REPLACE VIEW task_frame_scores AS
WITH scored AS (
    SELECT
        frame_scores.*,
        frame_keys.episode_id,
        frame_keys.step_index,
        1.0 / (1.0 + exp(-frame_scores.logit)) AS score
    FROM frame_scores
    JOIN frame_keys ON frame_keys.frame_id = frame_scores.frame_id
),

decided AS (
    SELECT
        scored.*,
        task_settings.last_n,
        scored.score >= task_settings.threshold AS is_detected,
        task_settings.crop = 'whole' OR scored.score >= task_settings.threshold
            OR task_settings.no_detection_rule = 'whole_image' AS is_counted,
        task_settings.crop = 'whole'
            OR (NOT scored.score >= task_settings.threshold AND task_settings.no_detection_rule = 'whole_image')
            AS is_whole_image
    FROM scored
    JOIN task_settings USING (task)
)

SELECT
    task,
    detector_key,
    clip_key,
    dataset,
    episode_id,
    step_index,
    camera,
    rank,
    logit,
    score,
    is_detected,
    count_candidates,
    is_counted,
    is_whole_image,
    crop_margin IS NOT NULL AS is_crop_cached,
    (CASE WHEN is_whole_image THEN frame_margin ELSE crop_margin END) IS NOT NULL AS is_embed_cached,
    last_n IS NULL OR recency < last_n AS is_in_window,
    recency,
    CASE WHEN is_whole_image THEN frame_sim_success ELSE crop_sim_success END AS sim_success,
    CASE WHEN is_whole_image THEN frame_sim_failure ELSE crop_sim_failure END AS sim_failure,
    CASE WHEN is_whole_image THEN frame_margin ELSE crop_margin END AS margin,
    computed_at,
    scope_id
FROM decided;
