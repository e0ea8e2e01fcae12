-- retrievals: one row per (task, dataset, episode_id).
-- The decisions `zsbr retrieve` wrote: per episode, its margin, whether the object was detected,
-- whether it was retrieved, and the frame and box the decision shows (camera, step_index, rank,
-- score, is_whole_image; NULL in rows written before format 3), with the models that decided
-- (detector_key, clip_key) and when (computed_at). schemas/retrieval_rows.json and
-- schemas/retrieval_scopes.json say what each column means.
-- Stored as retrieval_rows (the episode and numbers only: a retrieval appends one row per
-- episode, and five key strings a row were most of its cost) under retrieval_scopes, one row per
-- retrieval written; a filter on task or dataset here selects the scope first, and the rows by
-- its retrieval_id.
CREATE OR REPLACE VIEW retrievals AS
SELECT
    scopes.task,
    scopes.dataset,
    decided.episode_id,
    decided.margin,
    decided.detected,
    decided.retrieved,
    scopes.detector_key,
    scopes.clip_key,
    scopes.camera,
    decided.step_index,
    decided.rank,
    decided.score,
    decided.is_whole_image,
    scopes.computed_at
FROM retrieval_rows AS decided
JOIN retrieval_scopes AS scopes ON scopes.retrieval_id = decided.retrieval_id;
