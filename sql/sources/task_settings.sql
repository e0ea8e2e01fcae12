-- task_settings: one row per task (task).
-- Staging view over the tasks table (written by zsbr.retrieve.tasks): the prompts and the
-- decision settings every later view reads, each named once. The score aggregation comes parsed
-- (zsbr.frames): aggregate = mean | max over the episode's window of cached frames, last_n = the
-- window's size in latest frames (NULL = all). The unit and curve settings (sql/curves/) say how
-- a task's success curve is cut into segments.
CREATE OR REPLACE VIEW task_settings AS
WITH source AS (
    SELECT * FROM tasks
)

SELECT
    name AS task,
    detect_prompts,
    success_prompts,
    failure_prompts,
    threshold,
    camera AS task_camera,
    crop,
    no_detection_rule,
    aggregate,
    last_n,
    unit,
    smooth_frames,
    enter_margin,
    exit_margin,
    min_frames
FROM source;
