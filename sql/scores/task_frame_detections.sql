-- task_frame_detections: one row per (task, detector_key, dataset, episode_id, step_index, camera).
-- The detection side of task_frame_scores: the task's best candidate box of each cached frame
-- (the OWL logit (class_embed . q + shift) * scale, exactly as the detector computes it),
-- score = sigmoid(logit), is_detected = score >= the task's threshold, and recency = 0 for the
-- episode's latest cached frame, 1 for the one before, ... As of the task's last scoring.
CREATE OR REPLACE VIEW task_frame_detections AS
SELECT DISTINCT
    task,
    dataset,
    episode_id,
    step_index,
    camera,
    detector_key,
    rank,
    logit,
    score,
    is_detected,
    count_candidates,
    recency
FROM task_frame_scores;
