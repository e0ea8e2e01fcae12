-- task_retrieval_metrics: one row per (task, dataset) that `zsbr retrieve` has written.
-- The written decisions (retrievals) against the ground truth (episodes.success_label), over
-- the labelled episodes: confusion counts, accuracy, precision, recall and F1 (NULL where a
-- ratio has no denominator). A task's rows for a dataset come from one detector and one CLIP
-- model (retrieve replaces them whole), so the model keys are carried along, not grouped over.
-- count_correct_by_episode_task is the label of a mixed dataset (the paper's Table 3: CanPick
-- retrieved from NutAssembly + CanPick + Office): per task that the labelled episodes name
-- (episodes.task), the decisions correct when only that task's successful episodes count as
-- successes; a dataset of one task maps it to count_correct.
CREATE OR REPLACE VIEW task_retrieval_metrics AS
WITH decisions AS (
    SELECT task, dataset, episode_id, retrieved AS is_retrieved, detector_key, clip_key FROM retrievals
),

labels AS (
    SELECT dataset, episode_id, success_label, task AS episode_task FROM episodes
),

labelled AS (
    SELECT decisions.*, labels.success_label, labels.episode_task
    FROM decisions
    LEFT JOIN labels USING (dataset, episode_id)
),

confusion AS (
    SELECT
        task,
        dataset,
        any_value(detector_key) AS detector_key,
        any_value(clip_key) AS clip_key,
        count(*) AS count_episodes,
        count(success_label) AS count_labelled,
        count(*) FILTER (WHERE is_retrieved) AS count_retrieved,
        count(*) FILTER (WHERE success_label) AS count_successes,
        count(*) FILTER (WHERE is_retrieved AND success_label) AS count_true_positives,
        count(*) FILTER (WHERE is_retrieved AND NOT success_label) AS count_false_positives,
        count(*) FILTER (WHERE NOT is_retrieved AND success_label) AS count_false_negatives,
        count(*) FILTER (WHERE NOT is_retrieved AND NOT success_label) AS count_true_negatives
    FROM labelled
    GROUP BY task, dataset
),

own_task AS (
    SELECT
        task,
        dataset,
        episode_task,
        count(*) FILTER (WHERE is_retrieved AND success_label) AS count_true_positives,
        count(*) FILTER (WHERE NOT is_retrieved AND success_label) AS count_false_negatives
    FROM labelled
    WHERE success_label IS NOT NULL AND episode_task IS NOT NULL
    GROUP BY task, dataset, episode_task
),

-- labelled as only episode_task's successes: its true positives, and every unretrieved episode
-- but its own missed successes
as_episode_task AS (
    SELECT
        own_task.task,
        own_task.dataset,
        map(
            list(own_task.episode_task ORDER BY own_task.episode_task),
            list(
                own_task.count_true_positives + confusion.count_true_negatives + confusion.count_false_negatives
                - own_task.count_false_negatives
                ORDER BY own_task.episode_task
            )
        ) AS count_correct_by_episode_task
    FROM own_task
    INNER JOIN confusion USING (task, dataset)
    GROUP BY own_task.task, own_task.dataset
)

SELECT
    confusion.*,
    count_true_positives + count_true_negatives AS count_correct,
    coalesce(as_episode_task.count_correct_by_episode_task, map()) AS count_correct_by_episode_task,
    (count_true_positives + count_true_negatives) / nullif(count_labelled, 0) AS accuracy,
    count_true_positives / nullif(count_true_positives + count_false_positives, 0) AS precision,
    count_true_positives / nullif(count_true_positives + count_false_negatives, 0) AS recall,
    2 * count_true_positives
        / nullif(2 * count_true_positives + count_false_positives + count_false_negatives, 0) AS f1
FROM confusion
LEFT JOIN as_episode_task USING (task, dataset);
