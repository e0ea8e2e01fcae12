-- frames: one row per stored camera image (dataset, episode_id, step_index, camera).
-- image holds the encoded bytes (PNG from HDF5 sources, the source JPEG from RLDS), upright.
CREATE OR REPLACE VIEW frames AS
WITH source AS (
    SELECT * FROM src_frames
)
SELECT * FROM source;
