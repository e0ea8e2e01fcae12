-- task_frame_scores: one row per (task, detector_key, clip_key, dataset, episode_id, step_index, camera).
-- CLIP's verdict on a frame: the image embedding it scores (the chosen box's crop, or the whole
-- frame for crop = 'whole' and for undetected frames under no_detection_rule = 'whole_image')
-- against the task's success and failure prompt embeddings; margin = sim_success - sim_failure.
-- is_counted: the frame's margin decides (it was detected, or the task lets the whole image
-- stand in); an uncounted frame is a failure whatever its margin (the paper's rule).
-- is_embed_cached is false where the embedding needed is not in the cache: its margin is NULL.
-- is_in_window: the frame belongs to the task's frame rule (last: the latest cached frame;
-- mean_last:N: the N latest; max: all).
-- Rows exist for every detector x CLIP key pair the task has prompt embeddings for; a pair whose
-- crops were never cached together shows is_crop_cached = false. Filter on both keys.
CREATE OR REPLACE VIEW task_frame_scores AS
WITH detections AS (
    SELECT * FROM task_frame_detections
),

task_settings AS (
    SELECT
        name AS task,
        crop,
        no_detection_rule,
        CASE
            WHEN frame_rule = 'last' THEN 1
            WHEN frame_rule LIKE 'mean_last:%' THEN CAST(split_part(frame_rule, ':', 2) AS INTEGER)
        END AS count_window_frames
    FROM tasks
),

clip_keys AS (
    SELECT task, clip_key FROM task_clip_prompts
),

frames_to_score AS (
    SELECT
        detections.*,
        clip_keys.clip_key,
        task_settings.crop = 'whole' OR detections.is_detected
            OR task_settings.no_detection_rule = 'whole_image' AS is_counted,
        task_settings.crop = 'whole'
            OR (NOT detections.is_detected AND task_settings.no_detection_rule = 'whole_image') AS is_whole_image,
        task_settings.count_window_frames IS NULL
            OR detections.recency < task_settings.count_window_frames AS is_in_window
    FROM detections
    JOIN clip_keys ON clip_keys.task = detections.task
    JOIN task_settings ON task_settings.task = detections.task
),

-- Only the frames that score the whole image look up frame_embeds.
whole_frames AS (
    SELECT
        frames_to_score.task, frames_to_score.detector_key, frames_to_score.clip_key,
        frames_to_score.dataset, frames_to_score.episode_id, frames_to_score.step_index,
        frames_to_score.camera, frame_embeds.image_embed
    FROM frames_to_score
    JOIN frame_embeds
        ON frame_embeds.dataset = frames_to_score.dataset
        AND frame_embeds.episode_id = frames_to_score.episode_id
        AND frame_embeds.step_index = frames_to_score.step_index
        AND frame_embeds.camera = frames_to_score.camera
        AND frame_embeds.clip_key = frames_to_score.clip_key
    WHERE frames_to_score.is_whole_image
),

embeds AS (
    SELECT
        frames_to_score.*,
        crops.image_embed IS NOT NULL AS is_crop_cached,
        CASE WHEN frames_to_score.is_whole_image THEN whole_frames.image_embed ELSE crops.image_embed END
            AS image_embed
    FROM frames_to_score
    LEFT JOIN crops
        ON crops.dataset = frames_to_score.dataset
        AND crops.episode_id = frames_to_score.episode_id
        AND crops.step_index = frames_to_score.step_index
        AND crops.camera = frames_to_score.camera
        AND crops.detector_key = frames_to_score.detector_key
        AND crops.rank = frames_to_score.rank
        AND crops.clip_key = frames_to_score.clip_key
    LEFT JOIN whole_frames
        ON whole_frames.task = frames_to_score.task
        AND whole_frames.detector_key = frames_to_score.detector_key
        AND whole_frames.clip_key = frames_to_score.clip_key
        AND whole_frames.dataset = frames_to_score.dataset
        AND whole_frames.episode_id = frames_to_score.episode_id
        AND whole_frames.step_index = frames_to_score.step_index
        AND whole_frames.camera = frames_to_score.camera
)

SELECT
    embeds.task,
    embeds.detector_key,
    embeds.clip_key,
    embeds.dataset,
    embeds.episode_id,
    embeds.step_index,
    embeds.camera,
    embeds.rank,
    embeds.logit,
    embeds.score,
    embeds.is_detected,
    embeds.is_counted,
    embeds.is_whole_image,
    embeds.is_crop_cached,
    embeds.image_embed IS NOT NULL AS is_embed_cached,
    embeds.is_in_window,
    embeds.recency,
    list_inner_product(embeds.image_embed, task_clip_prompts.success_embed) AS sim_success,
    list_inner_product(embeds.image_embed, task_clip_prompts.failure_embed) AS sim_failure,
    list_inner_product(embeds.image_embed, task_clip_prompts.margin_embed) AS margin
FROM embeds
-- Keys compared as "each starts with the other" (= equal): a cross product keeps the prompt
-- vectors constant per task instead of copying them into every row (see task_frame_detections).
CROSS JOIN task_clip_prompts
WHERE task_clip_prompts.task ^@ embeds.task AND embeds.task ^@ task_clip_prompts.task
    AND task_clip_prompts.clip_key ^@ embeds.clip_key AND embeds.clip_key ^@ task_clip_prompts.clip_key;
