"""`zsbr experiment`: the paper's study (its tables, their rows, several seeds) as one resumable run;
`make demo` is its file jobs/experiments/demo.toml at preset `demo`.

config.py   the experiment file and its presets, validated whole before anything runs
plan.py     the file expanded into datasets, retrievals and training runs (cells x seeds)
stages.py   each stage over the existing library functions, idempotent: generate, render, ingest,
            embed, retrieve, report (the retrieval's page), train (resumed from last.pt), evaluate
collect.py  what the stages left (retrievals, run directories) as dataclasses, accuracy as
            view task_retrieval_metrics counts it
results.py  results.json / .md / .html rendered from them: our figures with their intervals beside the paper's
"""
