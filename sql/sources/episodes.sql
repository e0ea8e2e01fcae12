-- episodes: one row per episode (dataset, episode_id).
-- Staging view over every ingested source (src_episodes is made by zsbr.storage.db from the Parquet
-- files under warehouse/sources). Columns follow schemas/episodes.json.
CREATE OR REPLACE VIEW episodes AS
WITH source AS (
    SELECT * FROM src_episodes
)
SELECT * FROM source;
