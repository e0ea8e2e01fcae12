-- frame_scores: one row per (task, detector_key, clip_key, frame_id).
-- A task's scores of one cached frame, as of its last scoring (zsbr.retrieve.scoring): the best
-- candidate box for the detection query (rank, its OWL logit, count_candidates boxes cached for
-- the frame) and the CLIP similarities of that box's crop and of the whole frame to the success
-- and failure prompts, with their margins (NULL where not cached, or for the whole frame where the
-- task never scores it). recency: 0 for the latest of the scope's scored frames of its episode,
-- 1 for the one before, ... (computed as the scores are written). scope_id: the scoring's
-- frame_score_scopes row (one integer for its task, models, dataset and camera).
-- Stored as frame_score_rows (numbers and integer keys only: a scoring appends one row per frame,
-- and five key strings a row were most of its cost) under frame_score_scopes, one row per
-- (task, detector_key, clip_key, dataset, camera) scored; a filter on those keys here selects the
-- scope first, and the rows by its scope_id.
CREATE OR REPLACE VIEW frame_scores AS
SELECT
    scopes.task,
    scopes.detector_key,
    scopes.clip_key,
    scopes.dataset,
    scopes.camera,
    score_rows.frame_id,
    score_rows.rank,
    score_rows.logit,
    score_rows.count_candidates,
    score_rows.crop_sim_success,
    score_rows.crop_sim_failure,
    score_rows.crop_margin,
    score_rows.frame_sim_success,
    score_rows.frame_sim_failure,
    score_rows.frame_margin,
    score_rows.recency,
    scopes.computed_at,
    scopes.scope_id
FROM frame_score_rows AS score_rows
JOIN frame_score_scopes AS scopes ON scopes.scope_id = score_rows.scope_id;
