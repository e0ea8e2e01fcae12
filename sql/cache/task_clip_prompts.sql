-- task_clip_prompts: one row per (task, clip_key).
-- The CLIP side of a task in one row: its success and failure query vectors (task_prompt_embeds)
-- and their difference, so a frame's margin sim(success) - sim(failure) is one inner product
-- (equal to the difference of the two up to float rounding).
-- The two roles are two reads of task_prompt_embeds, not one shared CTE: a filter on the task
-- then reaches both, and a retrieval reads its own task's prompts, not every task's.
CREATE OR REPLACE VIEW task_clip_prompts AS
SELECT
    success.task,
    success.model_key AS clip_key,
    success.embed AS success_embed,
    failure.embed AS failure_embed,
    CAST(
        list_transform(success.embed, lambda element, i: CAST(element AS DOUBLE) - failure.embed[i]) AS FLOAT[]
    ) AS margin_embed
FROM task_prompt_embeds AS success
JOIN task_prompt_embeds AS failure
    ON failure.task = success.task AND failure.model_key = success.model_key AND failure.role = 'failure'
WHERE success.role = 'success';
