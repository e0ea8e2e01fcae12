-- steps: one row per step (dataset, episode_id, step_index).
-- Low-dimensional observations are obs_<key> columns, action parts action_<key>; datasets that
-- lack a column read it as NULL (the sources are unioned by name).
CREATE OR REPLACE VIEW steps AS
WITH source AS (
    SELECT * FROM src_steps
)
SELECT * FROM source;
