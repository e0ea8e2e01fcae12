"""Retrieval: tasks (three prompts and rules), their text embeddings, and the SQL decisions.

tasks.py     the task catalog and user tasks (`tasks` table)
prompts.py   text embeddings of a task's prompts, once per (model_key, text) (`prompts` table)
retrieve.py  one task over one dataset: the sql/ views' decisions into `retrievals`
decisions.py a written retrieval read back, with its one model pair (train, export)
metrics.py   coverage and accuracy / precision / recall / F1 of a written retrieval
report.py    a self-contained HTML page to inspect a retrieval
cli.py       `zsbr task`, `zsbr retrieve`, `zsbr report`
"""
